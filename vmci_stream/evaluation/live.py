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
from array import array
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import msgspec
import numpy as np

from vmci_stream.errors import InputError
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
    EvaluatorDrops,
    Labels,
    NameScores,
    SegmentEvent,
    decode_message,
)
from vmci_stream.wire.rejections import PayloadError

PLOT_RATE_HZ = 100.0
"""Points per second of stream time the figure's hand trajectory keeps at most, whatever rate the frames claim."""
MAX_OPEN_STREAMS = 16
"""Per rig, the streams (and their labels, trajectories, ends) kept while they wait for their end or their
scoring: a sender that never ends a stream, labels demonstrations it never streams or sends ends out of order
costs this many at most, the oldest going first (each dropped one is counted in ``RigEvaluation.dropped``)."""
MAX_TRAJECTORY_POINTS = 1 << 16
"""Points of the figure's hand trajectory kept per stream (11 minutes at ``PLOT_RATE_HZ``); beyond, every other
one, so a stream that never ends costs bounded memory and still draws whole."""
MIN_THINNED_POINTS = 1 << 10
"""Points a trajectory keeps however the evaluator's budget thins it (:meth:`RigEvaluation.shed`)."""
MAX_SEGMENTATION_SAMPLES = 1 << 16
"""Filtered samples kept per stream to name its labelled segments (55 minutes at 20 Hz); a longer stream's
later segments go unnamed."""
MAX_EVENTS_PER_STREAM = 1 << 13
"""Final events kept per stream (one segmenter run and epoch): a change point every half second for an hour
fits; beyond, an event is dropped and counted in its report (``dropped.events``)."""
SOURCE_END_GRACE_S = 5.0
"""How long a segmenter's end of stream waits for the source's (which only completes the figure) before the
stream is scored without it: the source's end can be lost on its own path, and the demonstration must not
wait for it for ever."""
POINT_BYTES = 32
"""What a kept trajectory point costs: its time and three coordinates as float64 in arrays."""
SAMPLE_BYTES = 24
EVENT_BYTES = 600
"""What a kept final event costs (a decoded :class:`SegmentEvent`: 550 bytes measured with tracemalloc)."""
LABEL_SEGMENT_BYTES = 200
"""What a labelled segment costs (a decoded :class:`LabelSegmentModel`: 175 bytes measured)."""
RIG_BYTES = 8192
"""What a rig's evaluation costs with nothing kept (its decoder, queues and counters)."""


class Trajectory:
    """The hand marker of one demonstration as the frames key carried it, at most ``PLOT_RATE_HZ`` points per
    second of stream time and ``MAX_TRAJECTORY_POINTS`` in all.

    Enough for the figure (the segmentation itself runs at 20 Hz): a point is kept only in a time bin of
    1 / ``PLOT_RATE_HZ`` that holds none yet, so a stream that never ends costs 100 points per second, not 500,
    and frames claiming no rate, an absurd one, or one time over and over cost no more. Beyond
    ``MAX_TRAJECTORY_POINTS`` every other point goes and the bins double: the figure still spans the stream.
    The points are float64 arrays (``time_s``; ``position_mm`` flat, x y z per point).

    Examples
    --------
    >>> trajectory = Trajectory()
    >>> for k in range(1000):  # 2 s of 500 Hz frames that claim no rate
    ...     trajectory.add(k * 2_000_000, (float(k), 0.0, 0.0), None)
    >>> len(trajectory.time_s), trajectory.frames, trajectory.points_decimated
    (200, 1000, 800)
    """

    def __init__(self, demo: str | None = None, segmentation_rate_hz: float | None = None) -> None:
        self.demo = demo
        self.time_s = array("d")
        self.position_mm = array("d")
        self.frames = 0
        """Frames seen, kept or not."""
        self.thinned = 0
        """Points dropped by thinning (beyond ``MAX_TRAJECTORY_POINTS``, or for the evaluator's budget)."""
        self.segmentation_rate_hz = segmentation_rate_hz
        """With a rate: also keep every frame's hand through the stream's anti-aliasing filter at that rate
        (``samples_mm``, flat), to name the labelled segments as ``vmci evaluate --gallery`` does."""
        self.samples_mm = array("d")
        self.unnamed_frames = 0
        """With a rate: frames whose own rate could not be filtered to it (none, or not a multiple of it)."""
        self._downsampler: Downsampler | None = None
        self._last_seen: tuple[float, float, float] | None = None
        self._bin_ns = round(1e9 / PLOT_RATE_HZ)
        self._last_bin: int | None = None

    @property
    def points_decimated(self) -> int:
        """Frames of the stream that are no point of the figure (the rate rule, and thinning)."""
        return self.frames - len(self.time_s)

    @property
    def held_bytes(self) -> int:
        return len(self.time_s) * POINT_BYTES + len(self.samples_mm) // 3 * SAMPLE_BYTES

    def add(self, time_ns: int, position_mm: tuple[float, float, float], rate_hz: float | None) -> None:
        self.frames += 1
        time_bin = time_ns // self._bin_ns
        if self._last_bin is None or time_bin > self._last_bin:
            self._last_bin = time_bin
            self.time_s.append(time_ns / 1e9)
            self.position_mm.extend(position_mm)
            if len(self.time_s) > MAX_TRAJECTORY_POINTS:
                self.thin()
        if self.segmentation_rate_hz is not None:
            self._filter(position_mm, rate_hz)

    def thin(self) -> bool:
        """Drop every other point and double the time bins; False (nothing dropped) at ``MIN_THINNED_POINTS``."""
        if len(self.time_s) <= MIN_THINNED_POINTS:
            return False
        before = len(self.time_s)
        del self.time_s[1::2]
        kept = array("d")
        kept.frombytes(np.frombuffer(self.position_mm, dtype=np.float64).reshape(-1, 3)[::2].tobytes())
        self.position_mm = kept
        self.thinned += before - len(self.time_s)
        self._bin_ns *= 2
        if self._last_bin is not None:
            self._last_bin //= 2
        return True

    def clear(self) -> None:
        """Drop every point and sample (counted as thinned): the stream is still scored, with an empty figure."""
        self.thinned += len(self.time_s)
        self.time_s, self.position_mm, self.samples_mm = array("d"), array("d"), array("d")

    def _filter(self, position_mm: tuple[float, float, float], rate_hz: float | None) -> None:
        if self._downsampler is None:
            try:
                self._downsampler = Downsampler(rate_hz or 0.0, self.segmentation_rate_hz or 0.0)
            except InputError:  # no rate, or one the filter cannot take to the segmentation rate
                self.unnamed_frames += 1
                return
        if position_mm[0] == position_mm[0]:
            self._last_seen = position_mm
        # An occluded frame holds the last position seen: live, the frames after the gap are not there yet.
        if (self._last_seen is not None and (sample := self._downsampler.push(self._last_seen)) is not None
                and len(self.samples_mm) < 3 * MAX_SEGMENTATION_SAMPLES):
            self.samples_mm.extend(sample.tolist())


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
    """Collects one rig's labels, hand trajectory and events; scores each stream at its end.

    What it keeps is bounded per stream (``MAX_TRAJECTORY_POINTS``, ``MAX_EVENTS_PER_STREAM``) and in the number
    of streams waiting (``MAX_OPEN_STREAMS``); :attr:`held_bytes` says what it holds, and :meth:`shed` gives some
    of it up when the evaluator's budget for all rigs is spent. Whatever is given up is counted, and each report
    says so (``EvaluationReport.dropped``).
    """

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
        self.streams_dropped = 0
        """Streams given up: their events (beyond ``MAX_OPEN_STREAMS`` open, or for the budget), or a segmenter's
        end that waited for the source's beyond ``MAX_OPEN_STREAMS`` (that stream is never scored)."""
        self.trajectories_dropped = 0
        """Trajectories of streams the source ended, given up before their scoring (their figure is empty)."""
        self.labels_dropped = 0
        self._trajectory = self._new_trajectory()
        self._ended: deque[Trajectory] = deque()
        # The segmenter's end of a stream can overtake the replayer's (another path through Zenoh):
        # it then waits here (with its monotonic arrival) for the trajectory, so that the report's figure has it.
        self._waiting: deque[tuple[EndOfStream, float]] = deque()
        self.last_seen = time.monotonic()
        """When this rig last sent anything (an evaluator forgets rigs silent long enough)."""
        self._frames_seen = False
        # By (run_id, epoch): a restarted segmenter counts its epochs and sequence numbers from 0 again.
        self._events: dict[tuple[int, int], list[SegmentEvent]] = {}
        self._events_kept = 0
        self._run_id: int | None = None
        self._last_sequence: int | None = None
        self._missing: dict[tuple[int, int], int] = {}
        self._events_dropped: dict[tuple[int, int], int] = {}
        """Final events not kept, by stream: beyond ``MAX_EVENTS_PER_STREAM``, or the whole stream given up (for
        its report, when its end comes; at most ``2 * MAX_OPEN_STREAMS`` streams remembered)."""
        self._label_segments = 0

    @property
    def dropped(self) -> int:
        """Streams, trajectories and labels given up (a sender that never ends what it starts, or the budget)."""
        return self.streams_dropped + self.trajectories_dropped + self.labels_dropped

    @property
    def held_bytes(self) -> int:
        """About what this rig's evaluation holds (``POINT_BYTES`` a point, ``EVENT_BYTES`` an event, ...)."""
        return (RIG_BYTES + self._trajectory.held_bytes + sum(t.held_bytes for t in self._ended)
                + self._events_kept * EVENT_BYTES + self._label_segments * LABEL_SEGMENT_BYTES)

    def _new_trajectory(self) -> Trajectory:
        return Trajectory(segmentation_rate_hz=self.sample_rate_hz if self.classifier is not None else None)

    def on_labels(self, payload: bytes) -> None:
        try:
            message = decode_message(payload)
        except PayloadError:
            self.undecodable += 1
            return
        if isinstance(message, Labels):
            self._drop_labels(message.demo)  # a repeat counts as the newest
            self.labels[message.demo] = message
            self._label_segments += len(message.segments)
            while len(self.labels) > MAX_OPEN_STREAMS:
                self._drop_labels(next(iter(self.labels)))
                self.labels_dropped += 1

    def _drop_labels(self, demo: str | None) -> None:
        labels = self.labels.pop(demo, None)
        if labels is not None:
            self._label_segments -= len(labels.segments)

    def on_frame(self, payload: bytes) -> LiveDemoResult | None:
        """A frame (its hand position kept) or the source's end of a stream (scored if the segmenter's came first)."""
        self._frames_seen = True
        try:
            if payload[:4] == FRAME_MAGIC:
                for sample in self._decoder.decode_all(payload):
                    self._trajectory.add(sample.time_ns, sample.position_mm, sample.rate_hz)
                return None
            message = decode_message(payload)
        except PayloadError:
            self.undecodable += 1
            return None
        if isinstance(message, EndOfStream):
            self._trajectory.demo = message.demo
            self._ended.append(self._trajectory)
            while len(self._ended) > MAX_OPEN_STREAMS:
                self._ended.popleft()
                self.trajectories_dropped += 1
            self._trajectory = self._new_trajectory()
            if self._waiting:
                return self._score(self._waiting.popleft()[0])
        return None

    def on_segments(self, payload: bytes) -> LiveDemoResult | None:
        """An event (a final one kept) or the segmenter's end of a stream (scored: the result)."""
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
                self._missing[stream] = self._missing.pop(stream, 0) + message.sequence - self._last_sequence - 1
                while len(self._missing) > 2 * MAX_OPEN_STREAMS:  # streams of gaps, ended or not: the newest
                    del self._missing[next(iter(self._missing))]
            self._last_sequence = max(message.sequence, self._last_sequence or 0)
            if message.status != "final":  # only final events are scored
                return None
            events = self._events.get(stream)
            if events is None:
                events = self._events[stream] = []
                while len(self._events) > MAX_OPEN_STREAMS:
                    self._drop_stream(next(iter(self._events)))
            if len(events) < MAX_EVENTS_PER_STREAM:
                events.append(message)
                self._events_kept += 1
            else:
                self._count_dropped_events(stream, 1)
            return None
        if isinstance(message, EndOfStream):
            if self._frames_seen and not self._ended:
                self._waiting.append((message, time.monotonic()))
                while len(self._waiting) > MAX_OPEN_STREAMS:
                    self._waiting.popleft()
                    self.streams_dropped += 1
                return None
            return self._score(message)
        return None

    def _drop_stream(self, stream: tuple[int, int]) -> None:
        """Give up the events of ``stream`` (counted; its report, if its end comes, says how many)."""
        events = self._events.pop(stream)
        self._events_kept -= len(events)
        self._count_dropped_events(stream, len(events))
        self.streams_dropped += 1

    def _count_dropped_events(self, stream: tuple[int, int], count: int) -> None:
        self._events_dropped[stream] = self._events_dropped.pop(stream, 0) + count
        while len(self._events_dropped) > 2 * MAX_OPEN_STREAMS:
            del self._events_dropped[next(iter(self._events_dropped))]

    def shed(self) -> bool:
        """Give up part of what this rig holds, for the evaluator's budget of all rigs together; False when only
        the least is left. First the trajectories thin (the figures lose resolution, never a stream), then the
        oldest trajectory the source ended is emptied (its figure), then the oldest stream's events go, then the
        oldest labels; each counted."""
        largest = max((self._trajectory, *self._ended), key=lambda t: len(t.time_s))
        if largest.thin():
            return True
        emptied = next((t for t in self._ended if t.time_s or t.samples_mm), None)
        if emptied is not None:  # emptied, not removed: each end of the segmenter takes the next one in order
            emptied.clear()
            self.trajectories_dropped += 1
            return True
        if self._events:
            self._drop_stream(next(iter(self._events)))
            return True
        if self.labels:
            self._drop_labels(next(iter(self.labels)))
            self.labels_dropped += 1
            return True
        return False

    def overdue(self, grace_s: float = SOURCE_END_GRACE_S) -> LiveDemoResult | None:
        """The oldest stream whose segmenter's end has waited ``grace_s`` for the source's, scored with the
        trajectory seen so far; None if there is none."""
        if not self._waiting or time.monotonic() - self._waiting[0][1] < grace_s:
            return None
        self._ended.append(self._trajectory)
        self._trajectory = self._new_trajectory()
        return self._score(self._waiting.popleft()[0])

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
            return (f"rig {self.rig}: the segmenter's end of stream on its segments key ({self._events_kept} events "
                    f"and {self._trajectory.frames} frames of the open stream seen, {len(self._ended)} source end(s))")
        return None

    def _score(self, end: EndOfStream) -> LiveDemoResult:
        stream = (end.run_id, end.epoch)
        events = self._events.pop(stream, [])
        self._events_kept -= len(events)
        trajectory = self._ended.popleft() if self._ended else Trajectory(demo=end.demo)
        demo = end.demo if end.demo is not None else trajectory.demo
        rate = events[0].sample_rate_hz if events else self.sample_rate_hz
        tolerance = int(round(self.tolerance_s * rate))
        detected = sorted(e.sample_index for e in events)
        labels = self.labels.get(demo)
        self._drop_labels(demo)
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
            missing_sequences=self._missing.pop(stream, 0),
            processing_latency_ms=percentiles([e.processing_latency_ms for e in events]),
            detection_delay_s=percentiles([e.detection_delay_s for e in events]), f1_at_delay=deadline_scores,
            f1_at_deadline=label_deadline_scores, label_delays_s=after_labels, labels=name_scores,
            dropped=EvaluatorDrops(events=self._events_dropped.pop(stream, 0),
                                   points_decimated=trajectory.points_decimated, streams=self.streams_dropped,
                                   trajectories=self.trajectories_dropped, labels=self.labels_dropped,
                                   undecodable=self.undecodable),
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
