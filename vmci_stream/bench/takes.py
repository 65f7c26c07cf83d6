"""The takes soak's plan, streams, offline reference and verdict, free of Zenoh (``vmci soak --takes`` moves the bytes).

A lab day is many short takes, not one long stream: a capture of a few seconds to a minute on one or
several rigs, then its end, then the next take. :func:`plan_takes` draws them (seeded): which rigs (a few
lab rigs that come back take after take, now and then a guest rig that appears once and goes), how long,
at what rate, and how the take ends:

- ``end_of_stream``: the source says so (an end-of-stream marker on the frames key, as QTM's measurement
  ending makes ``vmci qualisys`` send);
- ``silence``: the source stops without a word; the service ends the stream after ``idle_end_s`` and
  forgets the rig after ``evict_after_s``;
- ``restart``: the source restarts mid-take (frame numbers and clock from the start again, no end of
  stream), and the take then ends with an end-of-stream marker: the service refuses the restarted clock
  until ``clock_change_frames`` frames agree, then starts a new stream on it.

Each take's frames are a simulated demonstration (:mod:`vmci_stream.sim.simulate`) on a clock of its own,
``TAKE_CLOCK_S`` apart from the previous take's, so that every message of the recording and every event
can be told to its take by its time. The offline path is one :class:`StreamSegmenter` per stream the
service must see, fed exactly the frames it must accept.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import msgspec
import numpy as np
from msgspec import Meta

from vmci_stream.events import ChangePoint
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration
from vmci_stream.stream.pipeline import SegmenterParams, StreamSegmenter
from vmci_stream.wire.frames import encode_frame_values
from vmci_stream.wire.messages import Labels, LabelSegmentModel

TakeEnding = Literal["end_of_stream", "silence", "restart"]
TAKE_ENDINGS: tuple[TakeEnding, ...] = ("end_of_stream", "silence", "restart")
LAB_RIGS = ("lab1", "lab2", "lab3")
"""The rigs of the lab: each comes back take after take."""
GUEST_PROBABILITY = 0.15
"""A take has a guest rig beside the lab's (a name seen once, then forgotten by the service) this often."""
RATES_HZ = (60.0, 100.0, 200.0)
"""Source rates drawn per take: integer multiples of the 20 Hz segmentation rate, as QTM set-ups run."""
DEFAULT_TAKES = 500
DEFAULT_MIN_S = 2.0
DEFAULT_MAX_S = 60.0
TAKE_CLOCK_S = 10_000
"""Seconds between two takes' clocks: more than any take lasts, so a time tells its take."""
_NAMES = (HAND_MARKER,)


@dataclass(frozen=True, slots=True)
class TakePlan:
    index: int
    rigs: tuple[str, ...]
    duration_s: float
    """Stream time of each rig's capture."""
    rate_hz: float
    ending: TakeEnding
    seed: int

    @property
    def clock_ns(self) -> int:
        """The take's clock origin: every frame of the take is at or after it, and before the next take's."""
        return (self.index + 1) * TAKE_CLOCK_S * 1_000_000_000

    def holds_time(self, time_ns: int) -> bool:
        return self.clock_ns <= time_ns < self.clock_ns + TAKE_CLOCK_S * 1_000_000_000


def plan_takes(count: int, seed: int, min_s: float = DEFAULT_MIN_S, max_s: float = DEFAULT_MAX_S) -> list[TakePlan]:
    """``count`` takes drawn with ``seed``: 1-3 rigs each (lab rigs, sometimes a guest), ``min_s``-``max_s`` s
    of stream, a rate of :data:`RATES_HZ`, and the endings in turn (so that every kind comes often)."""
    if count < 1:
        raise ValueError(f"the takes soak needs at least one take, got {count}")
    if not 0 < min_s <= max_s:
        raise ValueError(f"take durations must satisfy 0 < min <= max, got {min_s} and {max_s}")
    draw = random.Random(seed)
    takes = []
    for index in range(count):
        rigs = draw.sample(LAB_RIGS, draw.randint(1, 2))
        if draw.random() < GUEST_PROBABILITY:
            rigs.append(f"guest{index}")
        takes.append(TakePlan(index=index, rigs=tuple(rigs), duration_s=round(draw.uniform(min_s, max_s), 2),
                              rate_hz=draw.choice(RATES_HZ), ending=TAKE_ENDINGS[index % len(TAKE_ENDINGS)],
                              seed=draw.randrange(2**31)))
    return takes


@dataclass(frozen=True, slots=True)
class StreamPart:
    """One stream the service must see: the frames a source sends, from ``accepted_from`` on accepted."""

    payloads: list[bytes]
    frame_numbers: list[int]
    time_ns: list[int]
    positions_mm: list[list[float]]
    accepted_from: int
    """Frames before this index are refused by the service (a restarted clock it does not trust yet)."""


@dataclass(frozen=True, slots=True)
class RigTake:
    """What one rig sends in one take: its labels, then its streams in order."""

    rig: str
    labels: Labels
    parts: list[StreamPart]

    @property
    def frames(self) -> int:
        return sum(len(part.payloads) for part in self.parts)


def take_streams(take: TakePlan, clock_change_frames: int) -> list[RigTake]:
    """Each rig's labels and streams in ``take`` (a ``restart`` take's second stream starts the numbering
    and the clock again, its first ``clock_change_frames - 1`` frames refused)."""
    streams = []
    for number, rig in enumerate(take.rigs):
        simulation = SimulationParams(rate_hz=take.rate_hz, duration_s=take.duration_s, occlusion_prob=0.02)
        recording, labels = simulate_demonstration(simulation, take.seed + number)
        time_ns = (take.clock_ns + np.round(recording.time_s * 1e9)).astype(np.int64).tolist()
        positions = recording.marker(HAND_MARKER).tolist()
        frame_numbers = recording.frame_numbers.tolist()
        cut = len(time_ns) // 2 if take.ending == "restart" else len(time_ns)
        parts = [_part(rig, take.rate_hz, frame_numbers[:cut], time_ns[:cut], positions[:cut], 0)]
        if cut < len(time_ns):
            again = len(time_ns) - cut  # the restarted source counts from its start again
            parts.append(_part(rig, take.rate_hz, frame_numbers[:again], time_ns[:again], positions[cut:],
                               min(clock_change_frames - 1, again)))
        segments = [LabelSegmentModel(start_frame=s.start_frame, end_frame=s.end_frame, label=s.label)
                    for s in labels]
        streams.append(RigTake(rig, Labels(rig=rig, demo=demo_name(take, rig), rate_hz=take.rate_hz,
                                           first_frame=frame_numbers[0], segments=segments), parts))
    return streams


def demo_name(take: TakePlan, rig: str) -> str:
    return f"take{take.index:04d}-{rig}"


def _part(rig: str, rate_hz: float, numbers: list[int], time_ns: list[int], positions: list[list[float]],
          accepted_from: int) -> StreamPart:
    payloads = [encode_frame_values(rig, number, ns, rate_hz, _NAMES, position)
                for number, ns, position in zip(numbers, time_ns, positions, strict=True)]
    return StreamPart(payloads, numbers, time_ns, positions, accepted_from)


def offline_change_points(part: StreamPart, params: SegmenterParams, rate_hz: float) -> list[ChangePoint]:
    """What the service must publish for ``part``: the accepted frames through one StreamSegmenter, decoded as
    the service decodes them (``time_ns / 1e9`` seconds, float64 millimetres)."""
    segmenter = StreamSegmenter(params, source_rate_hz=rate_hz)
    points: list[ChangePoint] = []
    for ns, position in zip(part.time_ns[part.accepted_from:], part.positions_mm[part.accepted_from:], strict=True):
        points += segmenter.push(ns / 1e9, position)
    return points + segmenter.finish()


KINDS = ("frames", "labels", "events", "metrics")
"""The message kinds counted per take (events: segment events, stream starts and ends on the segments key)."""


class KindCounts(msgspec.Struct, kw_only=True):
    frames: int = 0
    labels: int = 0
    events: int = 0
    metrics: int = 0

    def add(self, kind: str, count: int = 1) -> None:
        setattr(self, kind, getattr(self, kind) + count)


class ProcessMemory(msgspec.Struct, frozen=True, kw_only=True):
    """Resident set sizes in bytes (``/proc/PID/status``)."""

    serve: int
    view: int
    record: int


class EventLatency(msgspec.Struct, frozen=True, kw_only=True):
    """From the put of the frame that decided an event to the event's arrival at a subscriber, in ms."""

    events: int
    p50: float | None = None
    p99: float | None = None
    max: float | None = None

    @classmethod
    def of(cls, values_ms: Sequence[float]) -> EventLatency:
        if not values_ms:
            return cls(events=0)
        p50, p99 = np.percentile(values_ms, [50, 99]).tolist()
        return cls(events=len(values_ms), p50=round(p50, 3), p99=round(p99, 3), max=round(max(values_ms), 3))


StalledConsumer = Literal["recorder", "view_client"]
"""The consumers a take can stall (see :class:`Stall`)."""


class Stall(msgspec.Struct, frozen=True, kw_only=True):
    """A consumer that stopped reading: ``recorder`` (its process stopped, SIGSTOP) or ``view_client`` (the
    WebSocket client stops reading its socket)."""

    what: StalledConsumer
    first_take: int
    seconds: float


class TakeResult(msgspec.Struct, kw_only=True):
    """One take, as ``vmci soak --takes --json`` reports it."""

    index: int
    rigs: list[str]
    ending: str
    rate_hz: float
    stream_s: Annotated[float, Meta(description="stream time of each rig's capture")]
    rss_after: ProcessMemory
    published: Annotated[KindCounts, Meta(description=(
        "frames and labels this soak published; events and metrics the service published (as this soak received "
        "them)"))]
    recorded: Annotated[KindCounts, Meta(description="what vmci record's file holds of this take")]
    viewed: Annotated[KindCounts, Meta(description=(
        "what the WebSocket client received from vmci view during the take: scenes of markers (frames, one per "
        "frame), segment events (JSON), metrics; labels are not relayed"))]
    view_channels_missing: Annotated[list[str], Meta(description=(
        "channels of vmci view (and rigs, on its JSON channels) of which the WebSocket client received nothing "
        "during the take"))]
    events_offline: int
    events_match_offline: Annotated[bool, Meta(description=(
        "every event a subscriber beside the recorder received (as a controller would) equals the offline path's"))]
    recorded_events_match_offline: Annotated[bool, Meta(description="so do the recorded ones")]
    comparison: str
    event_latency_ms: Annotated[EventLatency, Meta(description=(
        "segment events at this process, a subscriber beside the recorder and the viewer: from the put of the "
        "frame that decided each to its arrival"))]
    stalled: Annotated[list[str], Meta(description="consumers that were not reading during (part of) this take")]

    @property
    def recorded_everything(self) -> bool:
        return self.recorded == self.published

    @property
    def passed(self) -> bool:
        return (self.recorded_everything and self.recorded_events_match_offline and not self.view_channels_missing
                and self.events_match_offline)


class TakesReport(msgspec.Struct, kw_only=True):
    """What ``vmci soak --takes --json`` writes (:meth:`as_json`)."""

    takes: int
    seed: int
    speed: Annotated[float, Meta(description="stream seconds per wall second the sources keep (0: no pacing)")]
    stalls: list[Stall]
    results: list[TakeResult]
    rss_reference_take: Annotated[int, Meta(description=(
        "the take whose RSS the last one's is compared with (20, or the middle of a shorter run)"))]
    rss_growth_bytes: Annotated[ProcessMemory, Meta(description="RSS after the last take minus after the reference")]
    rss_limit_bytes: int
    wall_s: float

    @property
    def failed_takes(self) -> list[int]:
        """Takes that lost a message, a view channel or an event; a stalled consumer may lose what it did not
        read (and must say so), so those takes are judged on their events only."""
        return [result.index for result in self.results
                if not (result.passed or (result.stalled and result.events_match_offline))]

    @property
    def memory_flat(self) -> bool:
        growth = self.rss_growth_bytes
        return max(growth.serve, growth.view, growth.record) <= self.rss_limit_bytes

    @property
    def passed(self) -> bool:
        return not self.failed_takes and self.memory_flat

    def totals(self) -> dict[str, dict[str, int]]:
        sums = {side: KindCounts() for side in ("published", "recorded", "viewed")}
        for result in self.results:
            for side, counts in sums.items():
                for kind in KINDS:
                    counts.add(kind, getattr(getattr(result, side), kind))
        return {side: msgspec.to_builtins(counts) for side, counts in sums.items()}

    def as_json(self) -> dict[str, Any]:
        return {**msgspec.to_builtins(self), "totals": self.totals(), "failed_takes": self.failed_takes,
                "memory_flat": self.memory_flat, "passed": self.passed}


def rss_reference(takes: int) -> int:
    """The take after which memory is first measured: the 20th, or the middle of a run of fewer than 40."""
    return 19 if takes >= 40 else takes // 2


def growth(after: ProcessMemory, before: ProcessMemory) -> ProcessMemory:
    return ProcessMemory(serve=after.serve - before.serve, view=after.view - before.view,
                         record=after.record - before.record)


def take_of_time(takes: Sequence[TakePlan], time_ns: int) -> int | None:
    """The index of the take whose clock holds ``time_ns``."""
    index = time_ns // (TAKE_CLOCK_S * 1_000_000_000) - 1
    return index if 0 <= index < len(takes) else None
