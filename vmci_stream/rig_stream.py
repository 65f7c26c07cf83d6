"""One rig's stream inside the segmenter service: payloads in, segment events and metrics out.

Everything ``vmci serve`` computes lives here, free of Zenoh and asyncio, so
that the service only moves bytes: it hands each payload of
``vmci/<rig>/frames`` with its arrival time to :meth:`RigStream.handle` and
publishes what comes back.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from vmci_stream.errors import InputError
from vmci_stream.events import ChangePoint
from vmci_stream.messages import (
    FRAME_MAGIC, EndOfStream, Metrics, PayloadError, Percentiles, SegmentEvent, decode_marker, decode_message,
)
from vmci_stream.pipeline import SegmenterParams, StreamSegmenter


def percentiles(values: list[float] | np.ndarray) -> Percentiles:
    if len(values) == 0:
        return Percentiles(count=0)
    p50, p99 = np.percentile(values, [50, 99])
    return Percentiles(count=len(values), p50=float(p50), p99=float(p99), max=float(np.max(values)))


class LatencyWindow:
    """The values of one metrics interval (bounded: beyond ``limit`` only every other value is kept)."""

    def __init__(self, limit: int = 1 << 16) -> None:
        self._values: list[float] = []
        self._limit = limit
        self._stride = 1
        self._seen = 0

    def add(self, value: float) -> None:
        self._seen += 1
        if self._seen % self._stride == 0:
            self._values.append(value)
            if len(self._values) >= self._limit:
                self._values = self._values[::2]
                self._stride *= 2

    def summary(self) -> Percentiles:
        return percentiles(self._values)

    def values(self) -> list[float]:
        return list(self._values)

    def take(self) -> Percentiles:
        """Percentiles of the interval; starts the next one."""
        summary = percentiles(self._values)
        self._values, self._stride, self._seen = [], 1, 0
        return summary


@dataclass
class Outcome:
    """What one payload produced: events to publish in order, then possibly the stream's end marker."""

    events: list[SegmentEvent] = field(default_factory=list)
    end: EndOfStream | None = None
    rejected: PayloadError | None = None
    first_of_kind: bool = False


class RigStream:
    """The state of one rig: its segmenter, its counters, its sequence numbers."""

    def __init__(self, rig: str, params: SegmenterParams, hand_marker: str, default_rate_hz: float | None) -> None:
        self.rig = rig
        self.params = params
        self.hand_marker = hand_marker
        self.default_rate_hz = default_rate_hz
        self.epoch = 0
        self.frames_in = 0
        self.frames_accepted = 0
        self.occluded_frames = 0
        self.events_published = 0
        self.rejected: Counter[str] = Counter()
        self.processing_us = LatencyWindow()
        self.frame_latency_ms = LatencyWindow()
        self.latency_ms = LatencyWindow()
        # Whole-run counterparts of the interval windows, for summaries at the end (demo, bench).
        self.run_processing_us = LatencyWindow()
        self.run_frame_latency_ms = LatencyWindow()
        self.run_latency_ms = LatencyWindow()
        self._segmenter: StreamSegmenter | None = None
        self._epoch_frames = 0
        self._last_time_ns: int | None = None
        self._last_frame_number = 0
        self._sequence = 0
        self._metrics_sequence = 0
        self._gaps_before = 0

    # ------------------------------------------------------------ payloads
    def handle(self, payload: bytes, arrival_ns: int) -> Outcome:
        """One payload of the rig's frames key, ``arrival_ns`` its ``perf_counter_ns`` arrival stamp."""
        started = time.perf_counter_ns()
        self.frames_in += 1
        try:
            if payload[:1] == b"{":
                outcome = self._end_of_stream(payload, arrival_ns)
            else:
                outcome = self._frame(payload, arrival_ns)
        except PayloadError as error:
            first = error.kind not in self.rejected
            self.rejected[error.kind] += 1
            outcome = Outcome(rejected=error, first_of_kind=first)
        done = time.perf_counter_ns()
        self.processing_us.add((done - started) / 1e3)
        self.run_processing_us.add((done - started) / 1e3)
        self.frame_latency_ms.add((done - arrival_ns) / 1e6)
        self.run_frame_latency_ms.add((done - arrival_ns) / 1e6)
        return outcome

    def _frame(self, payload: bytes, arrival_ns: int) -> Outcome:
        if payload[:4] != FRAME_MAGIC:
            raise PayloadError("wrong_type", f"not a VMF1 frame nor JSON (starts with {bytes(payload[:8])!r})")
        sample = decode_marker(payload, self.hand_marker)
        if sample.rig != self.rig:
            raise PayloadError("rig_mismatch", f"frame of rig {sample.rig!r} on the key of rig {self.rig!r}")
        if self._last_time_ns is not None and sample.time_ns <= self._last_time_ns:
            raise PayloadError("time_backwards", f"frame {sample.frame_number} at {sample.time_ns} ns, "
                                                 f"not after the previous frame's {self._last_time_ns} ns")
        segmenter = self._segmenter_for(sample.rate_hz or self.default_rate_hz)
        position = np.array(sample.position_mm)
        try:
            points = segmenter.push(sample.time_ns / 1e9, position)
        except InputError as error:
            raise PayloadError("rejected_by_engine", str(error)) from None
        self._last_time_ns = sample.time_ns
        self._last_frame_number = sample.frame_number
        self.frames_accepted += 1
        self._epoch_frames += 1
        if np.isnan(position).any():
            self.occluded_frames += 1
        return Outcome(events=self._events(points, arrival_ns))

    def _segmenter_for(self, rate_hz: float | None) -> StreamSegmenter:
        if rate_hz is None:
            raise PayloadError("malformed", "the frame carries no rate_hz and the configuration no source_rate_hz")
        if self._segmenter is None:
            try:
                self._segmenter = StreamSegmenter(self.params, source_rate_hz=rate_hz)
            except InputError as error:
                raise PayloadError("rejected_by_engine", str(error)) from None
        elif rate_hz != self._segmenter.source_rate_hz:
            raise PayloadError("malformed", f"source rate changed from {self._segmenter.source_rate_hz:g} to "
                                            f"{rate_hz:g} Hz mid-stream: send an end of stream first")
        return self._segmenter

    def _end_of_stream(self, payload: bytes, arrival_ns: int) -> Outcome:
        message = decode_message(payload)
        if not isinstance(message, EndOfStream):
            raise PayloadError("wrong_type", f"a {message.kind} message on the frames key")
        if message.rig != self.rig:
            raise PayloadError("rig_mismatch", f"end of stream of rig {message.rig!r} on the key of rig {self.rig!r}")
        points: list[ChangePoint] = []
        if self._segmenter is not None:
            points = self._segmenter.finish()
            self._gaps_before += self._segmenter_gaps()
        events = self._events(points, arrival_ns)
        end = EndOfStream(rig=self.rig, demo=message.demo, frames=self._epoch_frames, epoch=self.epoch)
        self._segmenter, self._last_time_ns, self._epoch_frames = None, None, 0
        self.epoch += 1
        return Outcome(events=events, end=end)

    def _events(self, points: list[ChangePoint], arrival_ns: int) -> list[SegmentEvent]:
        events = []
        for point in points:
            events.append(SegmentEvent.from_change_point(
                point, rig=self.rig, sequence=self._sequence, epoch=self.epoch, sample_rate_hz=self.params.rate_hz,
                trigger_frame_number=self._last_frame_number,
                processing_latency_ms=(time.perf_counter_ns() - arrival_ns) / 1e6,
            ))
            self._sequence += 1
        return events

    # ------------------------------------------------------------ after publication, metrics
    def published(self, arrival_ns: int, events: int) -> None:
        """``events`` events triggered by the payload that arrived at ``arrival_ns`` are out now."""
        latency = (time.perf_counter_ns() - arrival_ns) / 1e6
        for _ in range(events):
            self.latency_ms.add(latency)
            self.run_latency_ms.add(latency)
        self.events_published += events

    def abandon(self) -> None:
        """Drop the segmenter after it failed unexpectedly: the next frame starts a new stream."""
        self._gaps_before += self._segmenter_gaps()
        self._segmenter, self._last_time_ns, self._epoch_frames = None, None, 0
        self.epoch += 1

    def _segmenter_gaps(self) -> int:
        segmenter = self._segmenter
        return 0 if segmenter is None else segmenter.gaps_bridged + segmenter.restarts

    def metrics(self, *, interval_s: float, queue_depth: int, queue_capacity: int, dropped: int) -> Metrics:
        """The rig's metrics now; starts the next percentile interval."""
        segmenter = self._segmenter
        message = Metrics(
            rig=self.rig, sequence=self._metrics_sequence, wall_time_ns=time.time_ns(), interval_s=interval_s,
            epoch=self.epoch, frames_in=self.frames_in, frames_accepted=self.frames_accepted, dropped=dropped,
            occluded_frames=self.occluded_frames, gaps=self._gaps_before + self._segmenter_gaps(),
            rejected=dict(self.rejected), queue_depth=queue_depth, queue_capacity=queue_capacity,
            events_published=self.events_published, processing_us=self.processing_us.take(),
            frame_latency_ms=self.frame_latency_ms.take(), latency_ms=self.latency_ms.take(),
            alive_particles=0 if segmenter is None else segmenter.alive_particles,
            state_bytes=0 if segmenter is None else segmenter.state_bytes,
        )
        self._metrics_sequence += 1
        return message
