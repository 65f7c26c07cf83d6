"""Scoring of segment events as they arrive: what the live evaluator computes, free of Zenoh and asyncio.

Per rig, the evaluator sees three keys: labels (before a demonstration),
frames (for the figure's hand trajectory, ended by the replayer's
end-of-stream marker) and segments (events, ended by the segmenter's
end-of-stream marker once every change point of that stream is out). A
demonstration is scored when its segments end arrives, with the paper
protocol of :mod:`vmci_stream.evaluation.scoring`.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np

from vmci_stream.evaluation.label_scores import (
    accuracy_of,
    confusion,
    macro_f1_of,
    overlapped_class,
    pooled_confusion,
)
from vmci_stream.evaluation.report import PAPER_TOLERANCE_S, summary
from vmci_stream.evaluation.scoring import (
    DECISION_DEADLINES_S,
    LABEL_DEADLINES_S,
    deadline_key,
    f1_at_deadline,
    f1_at_delay,
    ground_truth_indices,
    inner,
    label_delays_s,
    score_detections,
)
from vmci_stream.io.labels import LabelSegment
from vmci_stream.labelling.classifier import NearestNeighbour
from vmci_stream.labelling.examples import LabelledDemo, LabelledSpan, labelled_spans
from vmci_stream.labelling.gallery import UNKNOWN
from vmci_stream.service.percentiles import percentiles
from vmci_stream.stream.signal import Downsampler, decimation_factor
from vmci_stream.wire.frames import FRAME_MAGIC, MarkerDecoder
from vmci_stream.wire.messages import (
    DeadlineScore,
    DemoScore,
    EndOfStream,
    EvaluationReport,
    Labels,
    NameScores,
    SegmentEvent,
    decode_message,
)
from vmci_stream.wire.rejections import PayloadError

PLOT_RATE_HZ = 100.0
MAX_OPEN_STREAMS = 16
"""Per rig, the streams (and their labels, trajectories, ends) kept while they wait for their end or their
scoring: a sender that never ends a stream, labels demonstrations it never streams or sends ends out of order
costs this many at most, the oldest going first (each dropped one is counted in ``RigEvaluation.dropped``)."""
MAX_TRAJECTORY_POINTS = 1 << 16
"""Points of the figure's hand trajectory kept per stream (11 minutes at ``PLOT_RATE_HZ``); beyond, every other
one, so a stream that never ends costs bounded memory and still draws whole."""
MAX_SEGMENTATION_SAMPLES = 1 << 16
"""Filtered samples kept per stream to name its labelled segments (55 minutes at 20 Hz); a longer stream's
later segments go unnamed."""
SOURCE_END_GRACE_S = 5.0
"""How long a segmenter's end of stream waits for the source's (which only completes the figure) before the
stream is scored without it: the source's end can be lost on its own path, and the demonstration must not
wait for it for ever."""


@dataclass
class Trajectory:
    """The hand marker of one demonstration as the frames key carried it, at most ``PLOT_RATE_HZ``.

    Enough for the figure (the segmentation itself runs at 20 Hz), and a
    stream that never ends costs 100 points per second, not 500.
    """

    demo: str | None = None
    time_s: list[float] = field(default_factory=list)
    position_mm: list[tuple[float, float, float]] = field(default_factory=list)
    frames: int = 0
    segmentation_rate_hz: float | None = None
    """With a rate: also keep every frame's hand through the stream's anti-aliasing filter at that rate
    (``samples_mm``), to name the labelled segments as ``vmci evaluate --gallery`` does."""
    samples_mm: list[list[float]] = field(default_factory=list)
    _downsampler: Downsampler | None = None
    _last_seen: tuple[float, float, float] | None = None

    _stride: int = 1

    def add(self, time_s: float, position_mm: tuple[float, float, float], rate_hz: float | None) -> None:
        step = max(1, int((rate_hz or PLOT_RATE_HZ) // PLOT_RATE_HZ)) * self._stride
        if self.frames % step == 0:
            self.time_s.append(time_s)
            self.position_mm.append(position_mm)
            if len(self.time_s) > MAX_TRAJECTORY_POINTS:
                del self.time_s[1::2], self.position_mm[1::2]
                self._stride *= 2
        self.frames += 1
        if self.segmentation_rate_hz is not None and rate_hz:
            if self._downsampler is None:
                self._downsampler = Downsampler(rate_hz, self.segmentation_rate_hz)
            if position_mm[0] == position_mm[0]:
                self._last_seen = position_mm
            # An occluded frame holds the last position seen: live, the frames after the gap are not there yet.
            if (self._last_seen is not None and (sample := self._downsampler.push(self._last_seen)) is not None
                    and len(self.samples_mm) < MAX_SEGMENTATION_SAMPLES):
                self.samples_mm.append(sample.tolist())


@dataclass(frozen=True)
class LiveDemoResult:
    """One demonstration scored from the events that arrived for it (files: :class:`~vmci_stream.evaluation.demos.DemoResult`)."""

    report: EvaluationReport
    trajectory: Trajectory
    true_boundaries_s: list[float]
    detected_boundaries_s: list[float]
    latencies_ms: list[float]
    """Processing latency of each final event (frame arrival to publication, as the segmenter measured it)."""
    decided_at_s: list[float]
    """Stream time at which each detected boundary was decided."""
    named_segments_s: list[tuple[float, float, str]] = field(default_factory=list)
    """Each final segment (start, end in stream seconds) and the name its event gave it."""


class RigEvaluation:
    """Collects one rig's labels, hand trajectory and events; scores each stream at its end."""

    def __init__(self, rig: str, *, hand_marker: str, sample_rate_hz: float,
                 tolerance_s: float = PAPER_TOLERANCE_S, classifier: NearestNeighbour | None = None) -> None:
        self.rig = rig
        self.classifier = classifier
        """With a gallery's classifier, the labelled segments are named too (``accuracy_true_segments``)."""
        self.hand_marker = hand_marker
        self._decoder = MarkerDecoder(hand_marker)
        self.sample_rate_hz = sample_rate_hz
        self.tolerance_s = tolerance_s
        self.labels: dict[str | None, Labels] = {}
        self.undecodable = 0
        self.dropped = 0
        """Streams, labels or ends given up beyond ``MAX_OPEN_STREAMS`` (a sender that never ends what it starts)."""
        self._trajectory = self._new_trajectory()
        self._ended: deque[Trajectory] = deque()
        # The segmenter's end of a stream can overtake the replayer's (another path through Zenoh):
        # it then waits here (with its monotonic arrival) for the trajectory, so that the report's figure has it.
        self._waiting: deque[tuple[EndOfStream, float]] = deque()
        self.last_seen = time.monotonic()
        """When this rig last sent anything (an evaluator forgets rigs silent long enough with nothing pending)."""
        self._frames_seen = False
        # By (run_id, epoch): a restarted segmenter counts its epochs and sequence numbers from 0 again.
        self._events: dict[tuple[int, int], list[SegmentEvent]] = {}
        self._run_id: int | None = None
        self._last_sequence: int | None = None
        self._missing: dict[tuple[int, int], int] = {}

    def _new_trajectory(self) -> Trajectory:
        return Trajectory(segmentation_rate_hz=self.sample_rate_hz if self.classifier is not None else None)

    def on_labels(self, payload: bytes) -> None:
        try:
            message = decode_message(payload)
        except PayloadError:
            self.undecodable += 1
            return
        if isinstance(message, Labels):
            self.labels.pop(message.demo, None)  # a repeat counts as the newest
            self.labels[message.demo] = message
            self._bound(self.labels)

    def on_frame(self, payload: bytes) -> LiveDemoResult | None:
        """A frame (its hand position kept) or the source's end of a stream (scored if the segmenter's came first)."""
        self._frames_seen = True
        try:
            if payload[:4] == FRAME_MAGIC:
                for sample in self._decoder.decode_all(payload):
                    self._trajectory.add(sample.time_ns / 1e9, sample.position_mm, sample.rate_hz)
                return None
            message = decode_message(payload)
        except PayloadError:
            self.undecodable += 1
            return None
        if isinstance(message, EndOfStream):
            self._trajectory.demo = message.demo
            self._ended.append(self._trajectory)
            self._bound(self._ended)
            self._trajectory = self._new_trajectory()
            if self._waiting:
                return self._score(self._waiting.popleft()[0])
        return None

    def on_segments(self, payload: bytes) -> LiveDemoResult | None:
        """An event (kept) or the segmenter's end of a stream (scored: the result)."""
        try:
            message = decode_message(payload)
        except PayloadError:
            self.undecodable += 1
            return None
        if isinstance(message, SegmentEvent):
            stream = (message.run_id, message.epoch)
            if message.run_id != self._run_id:
                self._run_id, self._last_sequence = message.run_id, None
            if self._last_sequence is not None and message.sequence > self._last_sequence + 1:
                self._missing[stream] = self._missing.get(stream, 0) + message.sequence - self._last_sequence - 1
            self._last_sequence = max(message.sequence, self._last_sequence or 0)
            if stream not in self._events:
                self._events[stream] = []
                self._bound(self._events)
                self._missing = {key: count for key, count in self._missing.items() if key in self._events}
            self._events[stream].append(message)
            return None
        if isinstance(message, EndOfStream):
            if self._frames_seen and not self._ended:
                self._waiting.append((message, time.monotonic()))
                self._bound(self._waiting)
                return None
            return self._score(message)
        return None

    def overdue(self, grace_s: float = SOURCE_END_GRACE_S) -> LiveDemoResult | None:
        """The oldest stream whose segmenter's end has waited ``grace_s`` for the source's, scored with the
        trajectory seen so far; None if there is none."""
        if not self._waiting or time.monotonic() - self._waiting[0][1] < grace_s:
            return None
        self._ended.append(self._trajectory)
        self._trajectory = Trajectory()
        return self._score(self._waiting.popleft()[0])

    def _bound(self, pending: dict[Any, Any] | deque[Any]) -> None:
        """Drop the oldest of ``pending`` beyond ``MAX_OPEN_STREAMS``, counted."""
        while len(pending) > MAX_OPEN_STREAMS:
            if isinstance(pending, dict):
                del pending[next(iter(pending))]
            else:
                pending.popleft()
            self.dropped += 1

    @property
    def pending(self) -> bool:
        """Whether anything of this rig waits to be scored (a stream in progress, labels, an end)."""
        return bool(self._waiting or self._events or self._trajectory.frames or self._ended or self.labels)

    def awaiting(self) -> str | None:
        """What this rig's evaluation still waits for, in words (for a timeout's message); None if nothing."""
        if self._waiting:
            end = self._waiting[0][0]
            return (f"rig {self.rig}: the source's end of stream on its frames key (the segmenter's end of epoch "
                    f"{end.epoch} came, {self._trajectory.frames} frames seen)")
        if self._events or self._trajectory.frames:
            events = sum(len(events) for events in self._events.values())
            return (f"rig {self.rig}: the segmenter's end of stream on its segments key ({events} events and "
                    f"{self._trajectory.frames} frames of the open stream seen, {len(self._ended)} source end(s))")
        return None

    def _score(self, end: EndOfStream) -> LiveDemoResult:
        events = [e for e in self._events.pop((end.run_id, end.epoch), []) if e.status == "final"]
        trajectory = self._ended.popleft() if self._ended else Trajectory(demo=end.demo)
        demo = end.demo if end.demo is not None else trajectory.demo
        rate = events[0].sample_rate_hz if events else self.sample_rate_hz
        tolerance = int(round(self.tolerance_s * rate))
        detected = sorted(e.sample_index for e in events)
        labels = self.labels.pop(demo, None)
        truth: list[int] = []
        score = None
        deadline_scores: list[DeadlineScore] = []
        label_deadline_scores: list[DeadlineScore] = []
        after_labels: list[float] = []
        true_times: list[float] = []
        if labels is not None:
            segments = [LabelSegment(s.start_frame, s.end_frame, s.label) for s in labels.segments]
            truth = inner(ground_truth_indices(segments, labels.first_frame, decimation_factor(labels.rate_hz, rate)))
            result = score_detections(detected, truth, tolerance)
            score = msgspec.convert(result, DemoScore, from_attributes=True)
            decisions = [(e.sample_index, e.detection_delay_s) for e in events]
            at_delay = f1_at_delay(decisions, truth, tolerance, [d for d in DECISION_DEADLINES_S if math.isfinite(d)])
            deadline_scores = [DeadlineScore(deadline_s=float(key), f1=f1) for key, f1 in at_delay.items()]
            at_deadline = f1_at_deadline(decisions, truth, tolerance, rate,
                                         [d for d in LABEL_DEADLINES_S if math.isfinite(d)])
            label_deadline_scores = [DeadlineScore(deadline_s=float(key), f1=f1) for key, f1 in at_deadline.items()]
            after_labels = label_delays_s(decisions, truth, tolerance, rate)
            start = trajectory.time_s[0] if trajectory.time_s else 0.0
            true_times = sorted({start + (frame - labels.first_frame) / labels.rate_hz
                                 for s in labels.segments for frame in (s.start_frame, s.end_frame)})
        names = named_segments(events)
        name_scores = None
        if labels is not None and names:
            spans = labelled_spans(segments, labels.first_frame, decimation_factor(labels.rate_hz, rate))
            overlapped = [(overlapped_class(start, end, spans), label) for start, end, label in names]
            pairs = [(labelled, label) for labelled, label in overlapped if labelled is not None]
            table = confusion(pairs)
            true_pairs = self._name_true_segments(trajectory, spans)
            name_scores = NameScores(segments_scored=len(pairs), accuracy_detected_segments=accuracy_of(table) or 0.0,
                                     macro_f1=macro_f1_of(table), confusion=NameScores.cells(table),
                                     true_segments=len(true_pairs),
                                     true_segments_named_right=sum(t == p for t, p in true_pairs))
        report = EvaluationReport(
            rig=self.rig, demo=demo, epoch=end.epoch, tolerance_samples=tolerance, sample_rate_hz=rate,
            truth=truth, detected=detected, score=score, events=len(events),
            missing_sequences=self._missing.pop((end.run_id, end.epoch), 0),
            processing_latency_ms=percentiles([e.processing_latency_ms for e in events]),
            detection_delay_s=percentiles([e.detection_delay_s for e in events]), f1_at_delay=deadline_scores,
            f1_at_deadline=label_deadline_scores, label_delays_s=after_labels, labels=name_scores,
        )
        by_index = {e.sample_index: e.time_s for e in events}
        return LiveDemoResult(report, trajectory, true_times, [e.time_s for e in events],
                              [e.processing_latency_ms for e in events], [e.emitted_at_s for e in events],
                              [(by_index.get(start, events[0].segment_start_s), by_index[end], label)
                               for start, end, label in names])


    def _name_true_segments(self, trajectory: Trajectory, spans: list[LabelledSpan]) -> list[tuple[str, str]]:
        """The labelled building blocks named from the trajectory's filtered samples ([] without a gallery)."""
        if self.classifier is None:
            return []
        demo = LabelledDemo(trajectory.demo or "", np.array(trajectory.samples_mm).reshape(-1, 3), spans)
        return [(span.label, self.classifier.classify(demo.positions(span)).label) for span in demo.building_blocks()]


def named_segments(finals: Sequence[SegmentEvent]) -> list[tuple[int, int, str]]:
    """Each final segment (from the previous final change point, or the stream's start) and its name,
    ``unknown`` where its event carried none; [] when no event carried a name (no gallery)."""
    if not any(e.label is not None for e in finals):
        return []
    named, start = [], 0
    for event in sorted(finals, key=lambda e: e.sample_index):
        named.append((start, event.sample_index, event.label or UNKNOWN))
        start = event.sample_index
    return named


def pooled_names(named: Sequence[NameScores]) -> dict[str, object]:
    """The names of several demonstrations scored together, as ``vmci evaluate --gallery`` reports them."""
    table = pooled_confusion([n.confusion_table() for n in named])
    true_segments = sum(n.true_segments for n in named)
    right = sum(n.true_segments_named_right for n in named)
    return {
        "accuracy_true_segments": right / true_segments if true_segments else None,
        "accuracy_detected_segments": accuracy_of(table), "macro_f1": macro_f1_of(table), "confusion": table,
        "true_segments": true_segments, "detected_segments_scored": sum(n.segments_scored for n in named),
    }


def summarise(reports: Sequence[EvaluationReport], latencies_ms: Sequence[float]) -> dict[str, object]:
    """Mean (per demonstration, the paper's figure) and pooled scores, F1 at each decision deadline
    (as ``vmci evaluate`` reports it), and the latency over all events."""
    scored = [(r, r.score) for r in reports if r.score is not None]
    # Each report has the finite deadlines; at no deadline, F1 is the score's own.
    at_delay = [{**{deadline_key(x.deadline_s): x.f1 for x in r.f1_at_delay}, "inf": score.f1} for r, score in scored]
    at_deadline = [{**{deadline_key(x.deadline_s): x.f1 for x in r.f1_at_deadline}, "inf": score.f1}
                   for r, score in scored]
    named = [r.labels for r in reports if r.labels is not None]
    return {
        **({"labels": pooled_names(named)} if named else {}),
        "demonstrations": len(reports),
        "scored": len(scored),
        **summary([score for _, score in scored], at_delay, at_deadline,
                  [d for r, _ in scored for d in r.label_delays_s]),
        "events": sum(r.events for r in reports),
        "missing_sequences": sum(r.missing_sequences for r in reports),
        "processing_latency_ms": msgspec.to_builtins(percentiles(list(latencies_ms))),
    }
