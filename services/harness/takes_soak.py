"""``vmci soak --takes N``: a lab day of short takes through serve, with a recorder and a viewer attached.

Processes on loopback Zenoh, multicast scouting off: ``vmci serve`` (listening), ``vmci record`` (every
rig, every channel, split into parts small enough that even a short day rotates several times:
:data:`RECORDING_SPLIT_BYTES`) and ``vmci view`` (its WebSocket watched by a client
written from the protocol, :mod:`.foxglove_client`), all started once and kept for every take; this
process is the sources (the takes of :mod:`vmci_stream.bench.takes`, paced at ``--speed`` times real
time) and a subscriber of what the segmenter publishes. After each take it waits until the segmenter
has ended every stream of the take and published its final metrics, and the viewer has relayed them,
then reads the three processes' RSS. At the end the recorder is stopped and its parts read in turn, one
message at a time: every message is told to its take by its time (frames, events, stream starts), its name
(labels; a part's repeated labels are passed over) or the metrics this process saw, and each take's events are
compared with the offline path's.
"""

from __future__ import annotations

import asyncio
import json
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import msgspec
import zenoh

from vmci_services.harness.foxglove_client import FoxgloveWatcher, Where
from vmci_services.harness.soak import STALL_S, START_S, Processes, SoakError
from vmci_services.transport import encodings
from vmci_services.transport.zenoh_config import (
    ANY_LOOPBACK_PORT,
    free_loopback_endpoint,
    session_config,
    wait_recorders,
)
from vmci_stream.bench.soak import compare_events, rss_bytes
from vmci_stream.bench.takes import (
    EventLatency,
    KindCounts,
    ProcessMemory,
    RigTake,
    Stall,
    TakePlan,
    TakeResult,
    TakesReport,
    demo_name,
    growth,
    offline_change_points,
    plan_takes,
    rss_reference,
    take_of_time,
    take_streams,
)
from vmci_stream.events import ChangePoint
from vmci_stream.io.recording import recording_parts
from vmci_stream.io.recording.reader import iter_recording
from vmci_stream.service.config import ServiceConfig, ZenohSettings
from vmci_stream.wire.frames import FrameBatcher, MocapFrame, frames_per_message
from vmci_stream.wire.keys import KEY_PREFIX, frames_key, labels_key
from vmci_stream.wire.messages import (
    EndOfStream,
    Labels,
    Metrics,
    SegmentEvent,
    StreamStarted,
    decode_message,
    encode_message,
)
from vmci_stream.wire.rejections import PayloadError

METRICS_INTERVAL_S = 0.2
IDLE_END_S = 1.0
"""A silent source's stream ends this long after its last frame: a silence take costs a second, not 30."""
EVICT_AFTER_S = 2.0
"""Past the idle end and the final metrics after it (the rig is forgotten before the next take only if it sits
the next one out)."""
RSS_LIMIT_BYTES = 5 * 2**20
"""Acceptance: each process's RSS after the last take within 5 MiB of its RSS after the reference take."""
RECORDING_SPLIT_BYTES = 1 << 20
"""The recorder's ``--split-bytes``: a new part every MiB of messages, several times in the suite's short day of
30 takes, so that rotating the file runs under the real load and every take's count spans parts."""
RELAY_WAIT_S = 10.0
"""How long the viewer's client may take to receive a take's final metrics after this process did."""
VIEW_RIG_CHANNELS = ("hand_speed", "segment_events", "metrics")
"""``vmci view``'s JSON channels: the client must receive each of them for every rig of every take."""
VIEW_CHANNELS = ("markers", "transforms", "log")
"""Its protobuf channels (every rig's on one topic): the client must receive each of them in every take."""
_EVENT_KINDS = (SegmentEvent, StreamStarted, EndOfStream)


@dataclass
class _RigSeen:
    """What this process saw the segmenter publish for one rig during the current take."""

    ends: int = 0
    last_end_epoch: int = -1
    metrics: list[tuple[int, int]] = field(default_factory=list)
    """(epoch, Zenoh timestamp) of each metrics message: the segments and metrics keys may arrive in either
    order, so the final metrics are found by their epoch, not by coming after the end."""

    def final_metrics_ns(self) -> int | None:
        """The timestamp of the first metrics of a stream after the last one that ended."""
        return next((stamp for epoch, stamp in self.metrics if epoch > self.last_end_epoch), None)


@dataclass
class _Observer:
    """The segmenter's segments and metrics as this process receives them (Zenoh threads -> the sources)."""

    takes: list[TakePlan]
    changed: threading.Condition = field(default_factory=threading.Condition)
    take: TakePlan | None = None
    seen: dict[str, _RigSeen] = field(default_factory=dict)
    published: KindCounts = field(default_factory=KindCounts)
    metrics_take: dict[tuple[str, int, int], int] = field(default_factory=dict)
    """(rig, sequence, wall time) of every metrics message received -> its take."""
    dropped: int = 0
    sent_ns: dict[tuple[str, int], int] = field(default_factory=dict)
    """(rig, frame number) -> when the sources put it (``perf_counter_ns``), for the take in progress."""
    latencies_ms: list[float] = field(default_factory=list)
    """Each segment event of the take: from the put of the frame that decided it to its arrival here."""
    streams: _StreamsByTake = field(init=False)

    def __post_init__(self) -> None:
        self.streams = _StreamsByTake(self.takes)

    def begin(self, take: TakePlan) -> None:
        with self.changed:
            self.take, self.published = take, KindCounts()
            self.seen = {rig: _RigSeen() for rig in take.rigs}
            self.sent_ns, self.latencies_ms = {}, []

    def on_sample(self, sample: zenoh.Sample) -> None:
        arrived_ns = time.perf_counter_ns()
        try:
            message = decode_message(sample.payload.to_bytes())
        except PayloadError:
            return
        stamp = sample.timestamp
        stamp_ns = stamp.get_time_as_ntp64().as_nanos() if stamp is not None else time.time_ns()
        with self.changed:
            take = self.take
            seen = self.seen.get(message.rig)
            if isinstance(message, Metrics):
                self.dropped = max(self.dropped, message.dropped)
                if take is not None:
                    self.metrics_take[(message.rig, message.sequence, message.wall_time_ns)] = take.index
                    self.published.add("metrics")
                if seen is not None:
                    seen.metrics.append((message.epoch, stamp_ns))
            elif isinstance(message, _EVENT_KINDS):
                if take is not None and self.streams.add(message) == take.index:
                    self.published.add("events")
                if isinstance(message, SegmentEvent):
                    sent = self.sent_ns.get((message.rig, message.trigger_frame_number))
                    if sent is not None:
                        self.latencies_ms.append((arrived_ns - sent) / 1e6)
                if isinstance(message, EndOfStream) and seen is not None:
                    seen.ends += 1
                    seen.last_end_epoch = max(seen.last_end_epoch, message.epoch)
            self.changed.notify_all()

    def wait(self, done: Callable[[], bool], what: str, alive: Callable[[], None]) -> None:
        deadline = time.monotonic() + STALL_S
        with self.changed:
            while not done():
                alive()
                left = deadline - time.monotonic()
                if left <= 0:
                    raise SoakError(f"{what} did not happen within {STALL_S:g} s")
                self.changed.wait(min(left, 0.5))


class _StreamsByTake:
    """The segments key's messages grouped by take, rig and stream (run, epoch), as they come: a stream start
    and an event tell their take by their stream time, an end of stream by the start of its stream."""

    def __init__(self, takes: list[TakePlan]) -> None:
        self._takes = takes
        self._started: dict[tuple[str, int, int], int] = {}
        self.streams: dict[tuple[int, str], dict[tuple[int, int], list[SegmentEvent]]] = defaultdict(dict)

    def add(self, message: SegmentEvent | StreamStarted | EndOfStream) -> int | None:
        """The take of ``message`` (None if it holds none of the takes' times or its stream never started)."""
        stream = (message.rig, message.run_id, message.epoch)
        if isinstance(message, StreamStarted):
            take = take_of_time(self._takes, message.first_time_ns)
            if take is not None:
                self._started[stream] = take
                self.streams[(take, message.rig)][stream[1:]] = []
            return take
        if isinstance(message, SegmentEvent):
            take = take_of_time(self._takes, round(message.time_s * 1e9))
            if take is not None:
                self.streams[(take, message.rig)].setdefault(stream[1:], []).append(message)
            return take
        return self._started.get(stream)

    def differences(self, take: int, rigs: list[str], offline: dict[tuple[int, str], list[list[ChangePoint]]],
                    rate_hz: float) -> list[str]:
        """How ``take``'s streams differ from the offline path's, rig by rig (none: every event equal)."""
        found = []
        for rig in rigs:
            parts = offline[(take, rig)]
            live = list(self.streams[(take, rig)].values())
            if len(live) != len(parts):
                found.append(f"{rig}: {len(live)} streams, {len(parts)} sent")
                continue
            for number, (got, want) in enumerate(zip(live, parts, strict=True)):
                comparison = compare_events(got, want, rate_hz)
                if not comparison.match:
                    found.append(f"{rig} stream {number}: {comparison.detail}")
        return found


class _Sources:
    """The rigs' publishers for one take, and the pace of their frames."""

    def __init__(self, session: zenoh.Session, streams: list[RigTake], rate_hz: float, speed: float,
                 sent_ns: dict[tuple[str, int], int]) -> None:
        self._session = session
        self._sent_ns = sent_ns
        self._streams = streams
        self._speed = speed
        self._frames = {s.rig: session.declare_publisher(frames_key(s.rig), encoding=encodings.FRAME,
                                                         congestion_control=zenoh.CongestionControl.BLOCK)
                        for s in streams}
        self._per_message = frames_per_message(rate_hz)
        self._rate_hz = rate_hz
        self.published = KindCounts()

    def run(self, ending: str) -> None:
        for stream in self._streams:
            self._session.put(labels_key(stream.rig), encode_message(stream.labels), encoding=encodings.JSON,
                              congestion_control=zenoh.CongestionControl.BLOCK)
            self.published.add("labels")
        started = time.perf_counter()
        offset_s = 0.0
        parts = max(len(stream.parts) for stream in self._streams)
        for part in range(parts):
            # A restarted source begins its numbering again: its frames group from the new first frame on.
            batchers = {stream.rig: FrameBatcher(self._per_message) for stream in self._streams}
            length = max(len(stream.parts[part].payloads) for stream in self._streams)
            for index in range(length):
                if self._speed > 0:
                    ahead = started + (offset_s + index / self._rate_hz) / self._speed - time.perf_counter()
                    if ahead > 0.002:
                        time.sleep(ahead)
                for stream in self._streams:
                    payloads = stream.parts[part].payloads
                    if index < len(payloads):
                        payload = batchers[stream.rig].add(payloads[index])
                        if payload is not None:
                            self._frames[stream.rig].put(payload)
                            # A restarted source numbers its frames again: the latest put of a number is the one.
                            self._sent_ns[(stream.rig, stream.parts[part].frame_numbers[index])] = (
                                time.perf_counter_ns())
                        self.published.add("frames")
            for stream in self._streams:
                held = batchers[stream.rig].end_stream()
                if held is not None:
                    self._frames[stream.rig].put(held)
            offset_s += length / self._rate_hz
        if ending != "silence":
            for stream in self._streams:
                # A source counts the frames it sent since it (re)started.
                end = EndOfStream(rig=stream.rig, demo=stream.labels.demo, frames=len(stream.parts[-1].payloads))
                self._frames[stream.rig].put(encode_message(end), encoding=encodings.JSON)
                self.published.add("frames")

    def close(self) -> None:
        for publisher in self._frames.values():
            publisher.undeclare()


class _Stalls:
    """Consumers stopped for a while from a given take on: the recorder's process (SIGSTOP, as a laptop that
    sleeps) or the WebSocket client's reading (as a frozen browser tab)."""

    def __init__(self, stalls: list[Stall]) -> None:
        self.stalls = stalls
        self._until: dict[str, float] = {}
        self._timers: list[threading.Timer] = []

    def begin_take(self, take: int, recorder: subprocess.Popen[bytes], watcher: FoxgloveWatcher) -> None:
        for stall in self.stalls:
            if stall.first_take != take:
                continue
            if stall.what == "recorder":
                recorder.send_signal(signal.SIGSTOP)
                resume: Callable[[], None] = lambda: recorder.send_signal(signal.SIGCONT)  # noqa: E731
            else:
                watcher.pause()
                resume = watcher.resume
            self._until[stall.what] = time.monotonic() + stall.seconds
            timer = threading.Timer(stall.seconds, resume)
            timer.start()
            self._timers.append(timer)

    def active(self, since: float) -> list[str]:
        """The consumers stalled at some time from ``since`` (``time.monotonic``) until now."""
        return sorted(what for what, until in self._until.items() if until > since)

    def cancel(self) -> None:
        for timer in self._timers:
            if timer.is_alive():
                timer.cancel()
                timer.function()  # a stopped process must not be left stopped


def run_takes(count: int, *, seed: int, min_s: float, max_s: float, speed: float, workdir: Path,
              progress: TextIO, stalls: list[Stall] | None = None) -> TakesReport:
    started_at = time.perf_counter()
    takes = plan_takes(count, seed, min_s, max_s)
    stalled = _Stalls(stalls or [])
    endpoint = free_loopback_endpoint()
    # The sources run at --speed times real time: their rigs run ahead of the wall clock on purpose.
    config = ServiceConfig(metrics_interval_s=METRICS_INTERVAL_S, idle_end_s=IDLE_END_S, evict_after_s=EVICT_AFTER_S,
                           unpaced_rigs=["*"], zenoh=ZenohSettings(listen=[endpoint]))
    config_path = workdir / "serve.json"
    config_path.write_text(json.dumps(msgspec.to_builtins(config), indent=1), encoding="utf-8")
    recording_path = workdir / "takes.mcap"
    view_port = int(free_loopback_endpoint().rsplit(":", 1)[1])

    processes = Processes(workdir)
    session: zenoh.Session | None = None
    watcher: FoxgloveWatcher | None = None
    observer = _Observer(takes)
    results: list[TakeResult] = []
    offline: dict[tuple[int, str], list[list[ChangePoint]]] = {}
    try:
        serve = processes.start_segmenter(config_path, endpoint)
        record = processes.start("recorder", ["record", "-o", str(recording_path), "--connect", endpoint,
                                              "--split-bytes", str(RECORDING_SPLIT_BYTES)])
        view = processes.start("viewer", ["view", "--port", str(view_port), "--connect", endpoint])
        session = zenoh.open(session_config([ANY_LOOPBACK_PORT], [endpoint], timestamping=True))
        subscribers = [session.declare_subscriber(f"{KEY_PREFIX}/*/{channel}", observer.on_sample)
                       for channel in ("segments", "metrics")]
        _wait_subscribed(session, processes)
        watcher = FoxgloveWatcher(f"ws://127.0.0.1:{view_port}")
        _connect(watcher, processes)

        def alive() -> None:
            processes.check_alive(("segmenter", "recorder", "viewer"))

        for take in takes:
            take_started = time.monotonic()
            stalled.begin_take(take.index, record, watcher)
            observer.begin(take)
            viewed_before = watcher.counts()
            streams = take_streams(take, config.clock_change_frames)
            sources = _Sources(session, streams, take.rate_hz, speed, observer.sent_ns)
            try:
                sources.run(take.ending)
            finally:
                sources.close()
            for stream in streams:
                offline[(take.index, stream.rig)] = [
                    offline_change_points(part, config.segmenter, take.rate_hz) for part in stream.parts]
            def ended(streams: list[RigTake] = streams) -> bool:
                return all(seen.ends >= len(s.parts) and seen.final_metrics_ns() is not None
                           for s, seen in ((s, observer.seen[s.rig]) for s in streams))

            observer.wait(ended, f"take {take.index}: the segmenter's ends and final metrics", alive)
            final = {rig: seen.final_metrics_ns() for rig, seen in observer.seen.items()}
            if "view_client" not in stalled.active(take_started):  # a client that is not reading gets nothing
                _wait_relayed(watcher, final, alive)
            viewed_counts, view_missing = _viewed(watcher.counts() - viewed_before, take.rigs, {
                rig for rig in take.rigs if any(offline[(take.index, rig)])})
            with observer.changed:
                differences = observer.streams.differences(take.index, list(take.rigs), offline,
                                                           config.segmenter.rate_hz)
            memory = ProcessMemory(serve=rss_bytes(serve.pid), view=rss_bytes(view.pid), record=rss_bytes(record.pid))
            results.append(TakeResult(
                index=take.index, rigs=list(take.rigs), ending=take.ending, rate_hz=take.rate_hz,
                stream_s=take.duration_s, rss_after=memory,
                published=KindCounts(frames=sources.published.frames, labels=sources.published.labels,
                                     events=observer.published.events, metrics=observer.published.metrics),
                recorded=KindCounts(), viewed=viewed_counts, view_channels_missing=view_missing,
                events_offline=sum(len(points) for rig in take.rigs for points in offline[(take.index, rig)]),
                events_match_offline=not differences, recorded_events_match_offline=False,
                comparison="; ".join(differences) or "every event equal",
                event_latency_ms=EventLatency.of(observer.latencies_ms), stalled=stalled.active(take_started)))
            _progress(progress, take, count, memory, started_at, results[-1])
        for subscriber in subscribers:
            subscriber.undeclare()
        # The service first: a metrics message it published after the recorder was told to stop reached the
        # observer and was counted as published, not recorded (the last take of a suite run, 1 run in 5).
        serve.terminate()
        try:
            serve.wait(timeout=STALL_S)
        except subprocess.TimeoutExpired:
            raise SoakError(f"the segmenter did not stop within {STALL_S:g} s: {processes.log_tail('segmenter')}") from None
        record.send_signal(signal.SIGINT)
        try:
            record.wait(timeout=STALL_S)
        except subprocess.TimeoutExpired:
            raise SoakError(f"the recorder did not stop within {STALL_S:g} s: {processes.log_tail('recorder')}") from None
    finally:
        stalled.cancel()
        if watcher is not None:
            watcher.close()
        processes.stop()
        if session is not None:
            session.close()

    # The metrics each take saw, counted at the end: one arriving after a take's line was printed (the service's
    # timer does not wait for the takes) still belongs to that take, as the recorder's copy of it does.
    for result in results:
        result.published.metrics = sum(take == result.index for take in observer.metrics_take.values())
    _score_recording(recording_path, takes, results, offline, observer.metrics_take, config.segmenter.rate_hz)
    reference = rss_reference(count)
    return TakesReport(takes=count, seed=seed, speed=speed, stalls=stalled.stalls, results=results, rss_reference_take=reference,
                       rss_growth_bytes=growth(results[-1].rss_after, results[reference].rss_after),
                       rss_limit_bytes=RSS_LIMIT_BYTES, wall_s=time.perf_counter() - started_at)


def _wait_subscribed(session: zenoh.Session, processes: Processes) -> None:
    """Until the recorder's subscriptions reach this process: its liveliness token follows them on the link, so
    once this session has it, nothing the sources publish can miss the recorder (the viewer is waited for by its
    WebSocket, :func:`_connect`)."""
    if asyncio.run(wait_recorders(session, 1, START_S)) < 1:
        processes.check_alive(("recorder",))
        raise SoakError(f"the recorder did not announce itself within {START_S:g} s: {processes.log_tail('recorder')}")


def _connect(watcher: FoxgloveWatcher, processes: Processes) -> None:
    deadline = time.monotonic() + START_S
    while True:
        processes.check_alive(("segmenter", "recorder", "viewer"))
        if "showing" in (processes.workdir / "viewer.log").read_text(errors="replace"):
            break
        if time.monotonic() > deadline:
            raise SoakError(f"the viewer did not start within {START_S:g} s: {processes.log_tail('viewer')}")
        time.sleep(0.05)
    watcher.start(START_S)


def _wait_relayed(watcher: FoxgloveWatcher, final: dict[str, int | None], alive: Callable[[], None]) -> bool:
    """Whether the viewer's client gets the final metrics of every rig of the take within ``RELAY_WAIT_S`` (the
    viewer stamps a relayed message with its Zenoh timestamp, the one this process saw). A viewer that lost a
    channel fails the take, not the soak: the report says which channels, take by take."""
    deadline = time.monotonic() + RELAY_WAIT_S
    for rig, stamp_ns in final.items():
        while (watcher.last_time_ns((f"{KEY_PREFIX}/metrics", rig)) or 0) < (stamp_ns or 0):
            alive()
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
    return True


def _viewed(viewed: Counter[Where], rigs: tuple[str, ...], with_events: set[str]) -> tuple[KindCounts, list[str]]:
    """What the client received of a take (scenes as frames, JSON events, metrics), and the channels it missed
    (the segment events only of the rigs ``with_events``: a short take may have no change point)."""
    counts = KindCounts(frames=viewed[(f"{KEY_PREFIX}/markers", None)],
                        events=sum(viewed[(f"{KEY_PREFIX}/segment_events", rig)] for rig in rigs),
                        metrics=sum(viewed[(f"{KEY_PREFIX}/metrics", rig)] for rig in rigs))
    missing = [f"{KEY_PREFIX}/{channel}" for channel in VIEW_CHANNELS if not viewed[(f"{KEY_PREFIX}/{channel}", None)]]
    missing += [f"{KEY_PREFIX}/{channel} ({rig})" for rig in rigs for channel in VIEW_RIG_CHANNELS
                if not viewed[(f"{KEY_PREFIX}/{channel}", rig)] and (channel != "segment_events" or rig in with_events)]
    return counts, missing


def _score_recording(path: Path, takes: list[TakePlan], results: list[TakeResult],
                     offline: dict[tuple[int, str], list[list[ChangePoint]]],
                     metrics_take: dict[tuple[str, int, int], int], rate_hz: float) -> None:
    """Each take's recorded messages counted by kind across the recorder's parts of ``path``, and its recorded
    events compared with the offline path's."""
    streams = _StreamsByTake(takes)
    demos = {demo_name(take, rig): take.index for take in takes for rig in take.rigs}
    for item in iter_recording(recording_parts(path)):
        if item.repeated:  # a part's copy of labels recorded in the part before: counted there
            continue
        message = item.message
        take: int | None = None
        kind = "frames"
        if isinstance(message, MocapFrame):
            take = take_of_time(takes, message.time_ns)
        elif isinstance(message, Labels):
            take, kind = demos.get(message.demo), "labels"
        elif isinstance(message, Metrics):
            take, kind = metrics_take.get((message.rig, message.sequence, message.wall_time_ns)), "metrics"
        elif isinstance(message, EndOfStream) and item.topic.endswith("/frames"):
            take = demos.get(message.demo or "")
        elif isinstance(message, _EVENT_KINDS):
            take, kind = streams.add(message), "events"
        if take is not None and take < len(results):
            results[take].recorded.add(kind)
    for result in results:
        differences = streams.differences(result.index, result.rigs, offline, rate_hz)
        result.recorded_events_match_offline = not differences
        if differences:
            result.comparison += "; recorded: " + "; ".join(differences)


def _progress(out: TextIO, take: TakePlan, count: int, memory: ProcessMemory, started_at: float,
              result: TakeResult) -> None:
    missing = f", view missing {result.view_channels_missing}" if result.view_channels_missing else ""
    print(f"takes: {take.index + 1}/{count} ({take.ending}, {'+'.join(take.rigs)}, {take.duration_s:g} s at "
          f"{take.rate_hz:g} Hz) in {time.perf_counter() - started_at:.0f} s; RSS serve {memory.serve / 2**20:.1f}, "
          f"view {memory.view / 2**20:.1f}, record {memory.record / 2**20:.1f} MiB{missing}", file=out, flush=True)


def print_report(report: TakesReport, out: TextIO = sys.stdout) -> None:
    totals = report.totals()
    latencies = [r.event_latency_ms.p99 for r in report.results if r.event_latency_ms.p99 is not None]
    growth_ = report.rss_growth_bytes
    print(f"soak: {report.takes} takes in {report.wall_s:.0f} s wall (sources at {report.speed:g}x real time)", file=out)
    for side in ("published", "recorded", "viewed"):
        print(f"  {side}: " + ", ".join(f"{count} {kind}" for kind, count in totals[side].items()), file=out)
    if latencies:
        print(f"  frame put to event arrival, p99 per take: median {statistics.median(latencies):.1f} ms, worst "
              f"{max(latencies):.1f} ms", file=out)
    for stall in report.stalls:
        during = [r for r in report.results if stall.what in r.stalled]
        worst = max((r.event_latency_ms.max or 0.0 for r in during), default=0.0)
        print(f"  {stall.what} stalled {stall.seconds:g} s from take {stall.first_take + 1}: {len(during)} takes, "
              f"worst event latency {worst:.1f} ms", file=out)
    print(f"  RSS growth from take {report.rss_reference_take + 1} to {report.takes}: serve "
          f"{growth_.serve / 2**20:+.1f}, view {growth_.view / 2**20:+.1f}, record {growth_.record / 2**20:+.1f} MiB "
          f"(limit {report.rss_limit_bytes / 2**20:g})", file=out)
    print(f"  {'passed' if report.passed else 'FAILED: takes ' + str(report.failed_takes[:20])}", file=out)
