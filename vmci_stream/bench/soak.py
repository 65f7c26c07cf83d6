"""The soak run's stream, its offline reference and its verdict, free of Zenoh (``vmci soak`` moves the bytes).

The stream is one long simulated demonstration (:mod:`vmci_stream.sim.simulate`),
generated chunk by chunk so that hours of it never sit in memory, encoded as
the ``VMF1`` frames a rig would send. Every frame also goes through an
in-process :class:`~vmci_stream.stream.pipeline.StreamSegmenter`, exactly as the
service decodes it (float64 coordinates, ``time_ns / 1e9`` seconds): the
events that come back over Zenoh must equal that offline path's, field by
field.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import msgspec
import numpy as np
from msgspec import Meta

from vmci_stream.events import ChangePoint
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.params import SegmenterParams
from vmci_stream.sim.simulate import SimulationParams, iter_demonstration_chunks
from vmci_stream.stream.pipeline import StreamSegmenter
from vmci_stream.wire.frames import encode_frame_values
from vmci_stream.wire.messages import SegmentEvent

SOAK_RIG = "soak"
DEFAULT_HOURS = 8.0
DEFAULT_RATE_HZ = 60.0
"""QTM's rate in the shared pick-and-place recordings."""
OCCLUSION_PROBABILITY = 0.02
"""Some movements lose the hand marker for 0.05-0.5 s: the soak exercises gap bridging and restarts too."""
CHUNK_S = 60.0
RSS_TOLERANCE = 0.10
"""Acceptance: the segmenter's RSS at the end within 10 % of the RSS after the first stream-hour."""

_NAMES = (HAND_MARKER,)
# What the service publishes about a change point; sequence numbers, latencies and the trigger frame
# are properties of the transport, checked elsewhere (EventSequence) or not reproducible.
_COMPARED = frozenset({
    "status", "sample_index", "time_s", "segment_start_index", "segment_start_s", "segment_end_index",
    "segment_end_s", "centre", "posterior", "forced", "emitted_at_s", "detection_delay_s", "sample_rate_hz",
})


def soak_simulation(hours: float, rate_hz: float) -> SimulationParams:
    return SimulationParams(rate_hz=rate_hz, duration_s=hours * 3600.0, occlusion_prob=OCCLUSION_PROBABILITY)


@dataclass(frozen=True, slots=True)
class SoakChunk:
    payloads: list[bytes]
    """``VMF1`` frames, in order."""
    time_ns: list[int]
    positions_mm: list[list[float]]
    """Hand marker per frame, NaN where occluded: what the segmenter decodes from ``payloads``."""


def soak_chunks(simulation: SimulationParams, seed: int, rig: str = SOAK_RIG) -> Iterator[SoakChunk]:
    """The soak stream, ``CHUNK_S`` seconds at a time."""
    for time_s, hand_mm, frame_numbers in iter_demonstration_chunks(simulation, seed, CHUNK_S):
        time_ns = np.round(time_s * 1e9).astype(np.int64).tolist()
        positions = hand_mm.tolist()
        payloads = [encode_frame_values(rig, number, ns, simulation.rate_hz, _NAMES, position)
                    for number, ns, position in zip(frame_numbers.tolist(), time_ns, positions)]
        yield SoakChunk(payloads, time_ns, positions)


class OfflineReference:
    """The same frames through one in-process StreamSegmenter: what the service must publish."""

    def __init__(self, params: SegmenterParams, rate_hz: float) -> None:
        self._segmenter = StreamSegmenter(params, source_rate_hz=rate_hz)
        self.change_points: list[ChangePoint] = []

    def push(self, chunk: SoakChunk) -> None:
        push = self._segmenter.push
        for ns, position in zip(chunk.time_ns, chunk.positions_mm):
            points = push(ns / 1e9, position)
            if points:
                self.change_points += points

    def finish(self) -> list[ChangePoint]:
        self.change_points += self._segmenter.finish()
        return self.change_points


@dataclass(frozen=True, slots=True)
class EventComparison:
    live: int
    offline: int
    first_difference: int | None
    """Index of the first event that differs (or is missing on one side); None when all are equal."""
    detail: str

    @property
    def match(self) -> bool:
        return self.first_difference is None


def _compared(event: SegmentEvent) -> dict[str, Any]:
    return {name: getattr(event, name) for name in _COMPARED}


def compare_events(live: Sequence[SegmentEvent], offline: Sequence[ChangePoint],
                   sample_rate_hz: float) -> EventComparison:
    """Do the published events carry exactly the offline change points, in order?"""
    for index in range(max(len(live), len(offline))):
        if index >= len(live) or index >= len(offline):
            side = "offline" if index >= len(live) else "live"
            return EventComparison(len(live), len(offline), index, f"event {index}: only the {side} path has it "
                                                                   f"({len(live)} live, {len(offline)} offline)")
        want = _compared(SegmentEvent.from_change_point(offline[index], rig=live[index].rig, sequence=0, epoch=0,
                                                        sample_rate_hz=sample_rate_hz, trigger_frame_number=0,
                                                        processing_latency_ms=0.0))
        got = _compared(live[index])
        if got != want:
            fields = sorted(name for name in _COMPARED if got[name] != want[name])
            return EventComparison(len(live), len(offline), index, f"event {index} differs in {fields}: "
                                   f"live {[got[f] for f in fields]}, offline {[want[f] for f in fields]}")
    return EventComparison(len(live), len(offline), None, f"all {len(live)} events equal")


def rss_bytes(pid: int) -> int:
    """Resident set size of process ``pid`` now (Linux: ``/proc/PID/status``)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise ValueError(f"process {pid} reports no VmRSS")


class SoakReport(msgspec.Struct, frozen=True, kw_only=True):
    """What ``vmci soak --json`` writes (:meth:`as_json`)."""

    stream_hours: float
    rate_hz: Annotated[float, Meta(description="source frame rate of the stream")]
    segmentation_rate_hz: float
    source: str
    frames: Annotated[int, Meta(description="frames published")]
    frames_segmented: Annotated[int, Meta(description="frames the segmenter accepted")]
    events: Annotated[int, Meta(description="events recorded (MCAP written by the recorder)")]
    events_published: Annotated[int, Meta(description="events the segmenter says it published")]
    events_offline: int
    events_lost: Annotated[int, Meta(description=(
        "gaps in the recorded sequence numbers plus published but not recorded"))]
    dropped: Annotated[int, Meta(description="frames the segmenter's queue dropped")]
    rejected: dict[str, int]
    checkpoint_hours: Annotated[float, Meta(description=(
        "stream time of the first measurement (1 h, or half a shorter stream)"))]
    rss_bytes_first_hour: int
    rss_bytes_end: int
    rss_growth: Annotated[float, Meta(description="rss_bytes_end / rss_bytes_first_hour - 1")]
    state_bytes_first_hour: int
    state_bytes_end: int
    events_match_offline: bool
    comparison: str
    wall_s: float
    stream_speedup: Annotated[float, Meta(description="stream seconds per wall second")]

    @property
    def passed(self) -> bool:
        """No frame dropped or rejected, every frame segmented, no event lost, events equal to the offline
        path's, RSS at the end within ``RSS_TOLERANCE`` of the checkpoint's."""
        return (self.dropped == 0 and self.events_lost == 0 and not self.rejected and self.events_match_offline
                and self.frames_segmented == self.frames and abs(self.rss_growth) <= RSS_TOLERANCE)

    def as_json(self) -> dict[str, Any]:
        """The report's fields and the verdict, as JSON values."""
        return {**msgspec.to_builtins(self), "passed": self.passed}
