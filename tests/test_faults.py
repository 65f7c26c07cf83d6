"""Overload and faults over real loopback Zenoh: a segmenter killed and restarted, publishers, subscribers and a
router that go away and come back, a service driven past its capacity; sequence numbers show every loss."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import msgspec
import pytest
import zenoh

from service_helpers import UNPACED, LoopbackSessions, running, still_running, subscribed, until
from vmci_services.programs.record import Recorder
from vmci_services.programs.serve import SegmenterService
from vmci_services.transport.zenoh_config import free_loopback_endpoint, wait_listening
from vmci_stream.bench.soak import compare_events, soak_chunks, soak_simulation
from vmci_stream.evaluation.event_sequence import MAX_GAPS_KEPT, EventSequence, Gap
from vmci_stream.events import ChangePoint
from vmci_stream.io.recording.reader import read_recording
from vmci_stream.io.recording.writer import RecordingWriter
from vmci_stream.service.config import ServiceConfig, ZenohSettings
from vmci_stream.service.rig_queues import payload_cost
from vmci_stream.stream.pipeline import SegmenterParams, StreamSegmenter
from vmci_stream.wire.frames import decode_marker
from vmci_stream.wire.messages import EndOfStream, Metrics, SegmentEvent, StreamStarted, decode_message, encode_message

VMCI = [sys.executable, "-m", "vmci_services.cli"]
HAND = "Hand top"


# ---------------------------------------------------------------- helpers
@dataclass(frozen=True)
class Stream:
    """A simulated 60 Hz rig stream as VMF1 payloads, and what the segmenter decodes from each."""

    payloads: list[bytes]
    time_ns: list[int]
    positions: list[list[float]]

    def frame_number(self, index: int) -> int:
        return decode_marker(self.payloads[index], HAND).frame_number


def simulated(rig: str, seconds: float, seed: int, rate_hz: float = 60.0) -> Stream:
    payloads, times, positions = [], [], []
    for chunk in soak_chunks(soak_simulation(seconds / 3600, rate_hz), seed, rig):
        payloads += chunk.payloads
        times += chunk.time_ns
        positions += chunk.positions_mm
    return Stream(payloads, times, positions)


def offline(stream: Stream, indices: Iterator[int] | range, params: SegmenterParams | None = None,
            rate_hz: float = 60.0) -> list[ChangePoint]:
    """The change points of one StreamSegmenter over these frames of ``stream``: what one stream's events must be."""
    segmenter = StreamSegmenter(params or SegmenterParams(), source_rate_hz=rate_hz)
    points = [point for i in indices for point in segmenter.push(stream.time_ns[i] / 1e9, stream.positions[i])]
    return points + segmenter.finish()


class Sink:
    """Every message on the segments and metrics keys of ``rigs``, in arrival order."""

    def __init__(self, session: zenoh.Session, rigs: str = "*") -> None:
        self.messages: list[object] = []
        self._loop = asyncio.get_running_loop()
        self._subscribers = [session.declare_subscriber(f"vmci/{rigs}/{channel}", self._callback)
                             for channel in ("segments", "metrics")]

    def _callback(self, sample: zenoh.Sample) -> None:
        message = decode_message(sample.payload.to_bytes())
        self._loop.call_soon_threadsafe(self.messages.append, message)

    def of(self, kind: type, rig: str | None = None) -> list:
        return [m for m in self.messages if isinstance(m, kind) and (rig is None or m.rig == rig)]

    def segments(self, rig: str) -> list[StreamStarted | SegmentEvent | EndOfStream]:
        return [m for m in self.messages if isinstance(m, (StreamStarted, SegmentEvent, EndOfStream)) and m.rig == rig]

    def last_metrics(self, rig: str) -> Metrics | None:
        metrics = self.of(Metrics, rig)
        return metrics[-1] if metrics else None

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


def sequence_of(messages: Sequence[object]) -> EventSequence:
    sequence = EventSequence()
    for message in messages:
        if isinstance(message, (StreamStarted, SegmentEvent, EndOfStream)):
            sequence.observe(message)
    return sequence


async def matched(publisher: zenoh.Publisher, want: bool = True, timeout_s: float = 20.0) -> None:
    await until(lambda: bool(publisher.matching_status.matching) == want, timeout_s)


async def gone(session: zenoh.Session, seen_by: zenoh.Session) -> None:
    """Close ``session`` and wait until ``seen_by`` has dropped its link to it: what the other side then sees
    of that publisher is gone for good, as when its process died."""
    zid = str(session.info.zid())
    session.close()
    await until(lambda: zid not in {str(peer) for peer in seen_by.info.peers_zid()},
                what=f"the session {zid} to be gone from the service's peers")


def frames_publisher(session: zenoh.Session, rig: str) -> zenoh.Publisher:
    return session.declare_publisher(f"vmci/{rig}/frames", congestion_control=zenoh.CongestionControl.BLOCK)


async def publish(publisher: zenoh.Publisher, payloads: Sequence[bytes]) -> None:
    for i, payload in enumerate(payloads):
        publisher.put(payload)
        if i % 256 == 255:
            await asyncio.sleep(0)  # let this loop's own subscribers and services take their turn


@pytest.fixture
def processes() -> Iterator[Callable[[list[str]], subprocess.Popen[bytes]]]:
    started: list[subprocess.Popen[bytes]] = []

    def start(argv: list[str]) -> subprocess.Popen[bytes]:
        process = subprocess.Popen([*VMCI, *argv], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        started.append(process)
        return process

    yield start
    for process in started:
        if process.poll() is None:
            process.kill()
        process.wait(timeout=10)


def event_fields(events: Sequence[SegmentEvent]) -> list[tuple[object, ...]]:
    return [(e.sample_index, e.segment_start_index, e.centre) for e in events]


# ---------------------------------------------------------------- what sequence numbers tell a receiver
def started(sequence: int, run_id: int = 1, reason: str = "service_started") -> StreamStarted:
    return StreamStarted(rig="r", run_id=run_id, epoch=0, sequence=sequence, reason=reason, first_frame_number=0,
                         first_time_ns=0)


def event(sequence: int, run_id: int = 1) -> SegmentEvent:
    return SegmentEvent(rig="r", sequence=sequence, epoch=0, run_id=run_id, status="final", sample_index=sequence + 1,
                        time_s=0.0, segment_start_index=0, segment_start_s=0.0, segment_end_index=sequence + 1,
                        segment_end_s=0.0, centre=2, posterior=1.0, forced=False, emitted_at_s=0.0,
                        detection_delay_s=0.0, sample_rate_hz=20.0, trigger_frame_number=0, processing_latency_ms=0.0)


def end(sequence: int, run_id: int = 1) -> EndOfStream:
    return EndOfStream(rig="r", frames=1, run_id=run_id, sequence=sequence)


@pytest.mark.parametrize(("messages", "missing", "repeated", "restarts"), [
    ([started(0), event(0), event(1), event(2), end(3)], 0, 0, 0),
    ([started(0), event(0), event(3), end(4)], 2, 0, 0),  # two lost in the middle
    ([started(0), event(0), end(3)], 2, 0, 0),  # the stream's last two lost: only its end tells
    ([event(0), event(1), event(1), event(0), event(2)], 0, 2, 0),  # repeated or late: not lost
    ([event(57), event(58)], 0, 0, 0),  # joined mid-run: what came before is not a loss
    ([event(0), event(1), started(0, run_id=2), event(0, run_id=2), end(1, run_id=2)], 0, 0, 1),  # a restart
    ([event(0), event(1), event(2, run_id=2)], 2, 0, 1),  # a restart whose announcement and first events were lost
    ([started(0), event(0), started(5, reason="end_of_stream"), event(5)], 4, 0, 0),
])
def test_sequence_numbers_tell_lost_repeated_and_restarted(
    messages: list[StreamStarted | SegmentEvent | EndOfStream], missing: int, repeated: int, restarts: int
) -> None:
    sequence = EventSequence()
    reported = sum(sequence.observe(message) for message in messages)
    assert (sequence.missing, sequence.repeated, sequence.restarts) == (missing, repeated, restarts)
    assert reported == missing == sum(gap.count for gap in sequence.gaps)


def test_a_long_outage_keeps_the_counts_in_bounded_memory() -> None:
    sequence = EventSequence()
    for k in range(10 * MAX_GAPS_KEPT):
        sequence.observe(event(2 * k))
    assert sequence.missing == 10 * MAX_GAPS_KEPT - 1 and len(sequence.gaps) == MAX_GAPS_KEPT
    assert sequence.gaps[0] == Gap("r", 1, 1, 1)


# ---------------------------------------------------------------- overload
FLOOD = """
import json, sys, time, zenoh
from vmci_services.transport.zenoh_config import session_config
from vmci_stream.wire.messages import EndOfStream, encode_message
from vmci_stream.bench.soak import soak_chunks, soak_simulation
endpoint, rigs, rate, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
frames = int(rate * seconds / rigs)
# 20 Hz frames: every one is an engine step, the most expensive kind of frame.
streams = [[p for c in soak_chunks(soak_simulation(frames / 20 / 3600, 20.0), seed=k, rig=f"load{k}")
            for p in c.payloads] for k in range(rigs)]
session = zenoh.open(session_config([], [endpoint]))
publishers = [session.declare_publisher(f"vmci/load{k}/frames", congestion_control=zenoh.CongestionControl.BLOCK)
              for k in range(rigs)]
while not all(p.matching_status.matching for p in publishers):
    time.sleep(0.005)
start = time.perf_counter()
for i in range(frames):
    for k, publisher in enumerate(publishers):
        publisher.put(streams[k][i])
    ahead = start + (i + 1) * rigs / rate - time.perf_counter()
    if ahead > 0.002:
        time.sleep(ahead)
for k, publisher in enumerate(publishers):
    publisher.put(encode_message(EndOfStream(rig=f"load{k}", frames=frames)))
print(json.dumps({"frames_per_rig": frames, "wall_s": time.perf_counter() - start}))
for publisher in publishers:
    publisher.undeclare()
session.close()
"""


async def test_overload_drops_the_oldest_counted_latency_stays_bounded_and_it_recovers(
    sessions: LoopbackSessions,
) -> None:
    """A flood about three times what the service takes: every payload is segmented or counted dropped, each
    rig's kept frames stay in order, no frame waits much longer than a full queue's worth of work (far less
    than an unbounded queue's), and once the flood stops a calm rig is served at once again. The bounds are
    this run's own costs and latencies, not a quiet machine's milliseconds."""
    endpoint = free_loopback_endpoint()
    rigs, rate, seconds = 6, 15000.0, 2.5  # about three times what the service can take
    # The rigs' queues hold 256 KiB together, the least they may: some 1200 of these payloads (one frame of one
    # marker at 20 Hz, an engine step each; ~220 bytes with its overhead), 200 a rig.
    queue_bytes = 1 << 18
    capacity = queue_bytes // payload_cost(simulated("load0", 1, seed=0, rate_hz=20.0).payloads[0])
    # Zenoh's ring holds the whole flood: a payload it drops before its rig's first frame was taken leaves no
    # hole in any rig's numbers (a loop stalled 0.3 s by a loaded machine did that at the default 4096).
    service = SegmenterService(sessions([endpoint]), ServiceConfig(unpaced_rigs=UNPACED, queue_bytes=queue_bytes,
                                                                   queue_capacity=1 << 16, metrics_interval_s=0.1))
    client = sessions(connect=[endpoint])
    sink = Sink(client)
    async with running(service):
        flood = await asyncio.create_subprocess_exec(sys.executable, "-c", FLOOD, endpoint, str(rigs), str(rate),
                                                     str(seconds), stdout=asyncio.subprocess.PIPE)
        out, _ = await asyncio.wait_for(flood.communicate(), 60)
        assert flood.returncode == 0
        frames = json.loads(out)["frames_per_rig"]
        load = [f"load{k}" for k in range(rigs)]
        # Every payload is accounted for: segmented or rejected, or dropped from the full queues; the first
        # frames of a rig, dropped while it waited to be taken on, count service-wide (no stream holds them yet).
        # Each rig's own queue, not queue_bytes: that is all rigs' together, and a rig that ended while the others
        # still queued can be forgotten (evict_after_s) before a heartbeat shows the others' queues empty.
        def accounted() -> bool:
            last = [sink.last_metrics(rig) for rig in load]
            return all(m is not None and m.queue_depth == 0 for m in last) and sum(
                m.frames_in + m.dropped for m in last) + max(
                m.service_refused.newcomer_queue_full for m in last) == rigs * (frames + 1)

        try:
            await until(accounted, 30)
        except TimeoutError:
            last = {rig: sink.last_metrics(rig) for rig in load}
            raise AssertionError(f"{rigs * (frames + 1)} payloads sent, not all accounted: " + "; ".join(
                f"{rig}: in {m.frames_in} dropped {m.dropped} queued {m.queue_depth}/{m.queue_bytes} B refused "
                f"{m.service_refused} rejected {m.rejected} run {m.run_id}" if m is not None else f"{rig}: no metrics"
                for rig, m in last.items())) from None
        overloaded = {rig: sink.last_metrics(rig) for rig in load}
        mark = len(sink.messages)

        # The load falls: one rig at a pace the service easily keeps (20 Hz frames, 100 per second).
        calm = simulated("calm", 150, seed=9, rate_hz=20.0)
        publisher = frames_publisher(client, "calm")
        await matched(publisher)
        for payload in calm.payloads[:300]:
            publisher.put(payload)
            await asyncio.sleep(0.01)
        await until(lambda: (m := sink.last_metrics("calm")) is not None and m.frames_in == 300, 60)
    during = [m for m in sink.of(Metrics)[:mark] if m.rig in load and m.frame_latency_ms.count]
    dropped = sum(m.dropped for m in overloaded.values())
    # At most one queue of frames is left when the flood ends: the rest were taken while it went on. More than
    # a queue's worth taken meanwhile: the service kept segmenting through the overload, it did not stall.
    taken_meanwhile = sum(m.frames_in for m in overloaded.values()) - capacity
    assert dropped > 1000 and taken_meanwhile > capacity, (
        f"no sustained overload: {dropped} dropped, {taken_meanwhile} taken while the flood went on")
    assert all(m.rejected == {} for m in overloaded.values())  # drop-oldest keeps each rig's frames in order
    # While overloaded no frame waited longer than the bounded queue allows; in an unbounded one the
    # last frame would have waited for everything that was dropped (both from this run's own costs).
    worst_ms = max(m.frame_latency_ms.max for m in during)
    per_frame_ms = max(m.processing_us.p50 for m in during) / 1e3
    assert worst_ms < dropped * per_frame_ms / 4, (
        f"a frame waited {worst_ms:.0f} ms in a {capacity}-frame queue; {dropped} dropped, {per_frame_ms:.2f} ms each")
    after = [m for m in sink.messages[mark:] if isinstance(m, Metrics)]
    assert all(m.dropped == overloaded[m.rig].dropped for m in after if m.rig in load)  # no drops once it falls
    calm_metrics = [m for m in after if m.rig == "calm"]
    assert calm_metrics[-1].dropped == 0 and calm_metrics[-1].frames_accepted == 300
    # After its warm-up (100 frames) and the catch-up of the warm-up's samples (two per frame): a one-off.
    steady = [m for m in calm_metrics if m.frame_latency_ms.count and m.frames_in > 160]
    # Recovered: frames processed at once again, against the same run's overload: an interval's p99 a tenth
    # of the overload's worst wait at most in the middle of the intervals, and below it in every one. Latency
    # counts from Zenoh's reception, so a stall of this shared VM (or of the test's own subscribers in this
    # process) shows in one interval now and then; so does a frame found waiting at the loop's turn.
    p99s = sorted(m.frame_latency_ms.p99 for m in steady)
    assert steady and p99s[len(p99s) // 2] < worst_ms / 10 and p99s[-1] < worst_ms, (worst_ms, p99s)
    depths = sorted(m.queue_depth for m in steady)
    assert depths[len(depths) // 2] <= 1, depths


# ---------------------------------------------------------------- the segmenter killed and restarted
async def test_a_segmenter_killed_mid_stream_restarts_with_fresh_state_and_says_so(
    tmp_path: Path, sessions: LoopbackSessions, processes: Callable[[list[str]], subprocess.Popen[bytes]],
) -> None:
    endpoint = free_loopback_endpoint()
    config = tmp_path / "serve.json"
    # The stream goes out as fast as the link takes it, 4800 payloads at once after the restart, to a service in
    # another process: Zenoh's ring must hold them all while a loaded machine starves that process (at the
    # default 4096, a starved turn let it drop frames, counted, and the events after them differed).
    config.write_bytes(msgspec.json.encode(ServiceConfig(unpaced_rigs=UNPACED, rigs=["crash"], metrics_interval_s=0.1,
                                                         queue_capacity=1 << 15,
                                                         zenoh=ZenohSettings(listen=[endpoint]))))
    stream = simulated("crash", 150, seed=5)
    killed_at, back_at = 3600, 4200  # frames: 60 s of stream, then 10 s while no segmenter runs
    first = processes(["serve", "--config", str(config)])
    wait_listening(endpoint, 30.0, check=still_running(first))
    client = sessions(connect=[endpoint])
    sink = Sink(client, "crash")
    publisher = frames_publisher(client, "crash")
    await matched(publisher)
    await publish(publisher, stream.payloads[:killed_at])
    await until(lambda: (m := sink.last_metrics("crash")) is not None and m.frames_in == killed_at
                and len(sink.of(SegmentEvent)) == m.events_published > 0)
    first.send_signal(signal.SIGKILL)  # no chance to flush or say goodbye
    first.wait(timeout=10)
    await matched(publisher, False)
    await publish(publisher, stream.payloads[killed_at:back_at])  # nobody takes these
    second = processes(["serve", "--config", str(config)])
    wait_listening(endpoint, 30.0, check=still_running(second))
    await matched(publisher)
    await publish(publisher, stream.payloads[back_at:])
    publisher.put(encode_message(EndOfStream(rig="crash", frames=len(stream.payloads))))
    await until(lambda: bool(sink.of(EndOfStream)))
    second.terminate()
    assert second.wait(timeout=15) == 0

    announcements = sink.of(StreamStarted)
    assert [a.reason for a in announcements] == ["service_started", "service_started"]
    before, after = announcements
    assert before.run_id != after.run_id and after.sequence == 0 and after.epoch == 0
    assert after.first_frame_number == stream.frame_number(back_at)
    sequence = sequence_of(sink.messages)
    assert (sequence.restarts, sequence.missing, sequence.repeated) == (1, 0, 0)
    events = sink.of(SegmentEvent)
    runs = [[e for e in events if e.run_id == a.run_id] for a in announcements]
    assert [e.sequence for e in runs[1]] == list(range(len(runs[1])))
    # Before the crash: what the frames until then gave offline; after it: a fresh segmenter from the
    # first frame it got, exactly as if the stream had begun there.
    reference = StreamSegmenter(SegmenterParams(), source_rate_hz=60.0)
    until_crash = [p for i in range(killed_at) for p in reference.push(stream.time_ns[i] / 1e9, stream.positions[i])]
    assert compare_events(runs[0], until_crash, 20.0).match
    assert compare_events(runs[1], offline(stream, range(back_at, len(stream.payloads))), 20.0).match
    (ended,) = sink.of(EndOfStream)
    assert ended.run_id == after.run_id and ended.sequence == len(runs[1]) and not ended.timed_out


# ---------------------------------------------------------------- publishers that go away
async def test_a_publisher_gone_and_back_with_its_stream_going_on_is_one_stream_with_a_gap(
    sessions: LoopbackSessions,
) -> None:
    endpoint = free_loopback_endpoint()
    service = SegmenterService(sessions([endpoint]), ServiceConfig(unpaced_rigs=UNPACED, metrics_interval_s=0.1, idle_end_s=30))
    sink = Sink(sessions(connect=[endpoint]), "bridge")
    stream = simulated("bridge", 120, seed=6)
    lost_from, back_at = 3000, 3600  # a 10 s hole in the stream: longer than any bridged occlusion
    sent = 0
    async with running(service):
        for part in (range(lost_from), range(back_at, len(stream.payloads))):
            source = sessions(connect=[endpoint])  # a new session each time, as a restarted bridge would open
            publisher = frames_publisher(source, "bridge")
            await matched(publisher)
            await publish(publisher, [stream.payloads[i] for i in part])
            sent += len(part)
            await until(lambda: (m := sink.last_metrics("bridge")) is not None and m.frames_in == sent)
            publisher.undeclare()
            await gone(source, service.session)
        source = sessions(connect=[endpoint])
        publisher = frames_publisher(source, "bridge")
        await matched(publisher)
        publisher.put(encode_message(EndOfStream(rig="bridge", frames=0)))
        await until(lambda: bool(sink.of(EndOfStream)))
        await until(lambda: sink.last_metrics("bridge").epoch == 1)
    metrics = sink.last_metrics("bridge")
    assert metrics.rejected == {} and metrics.gaps >= 1 and metrics.frames_accepted == len(stream.payloads) - 600
    assert len(sink.of(StreamStarted)) == 1  # the same stream went on: same state, same normalisation
    sequence = sequence_of(sink.messages)
    assert (sequence.missing, sequence.restarts) == (0, 0)
    expected = offline(stream, [*range(lost_from), *range(back_at, len(stream.payloads))])
    assert compare_events(sink.of(SegmentEvent), expected, 20.0).match


@pytest.mark.parametrize("idle_end_s", [0.5, 0.0])
async def test_a_replayer_restarted_from_the_beginning_is_a_new_stream_once_timed_out_or_its_clock_agreed(
    sessions: LoopbackSessions, idle_end_s: float,
) -> None:
    endpoint = free_loopback_endpoint()
    service = SegmenterService(sessions([endpoint]), ServiceConfig(unpaced_rigs=UNPACED, metrics_interval_s=0.1, idle_end_s=idle_end_s))
    sink = Sink(sessions(connect=[endpoint]), "replay")
    stream = simulated("replay", 60, seed=7)
    cut = 2400  # the first replayer dies 40 s into the recording, without an end of stream
    async with running(service):
        source = sessions(connect=[endpoint])
        publisher = frames_publisher(source, "replay")
        await matched(publisher)
        await publish(publisher, stream.payloads[:cut])
        await until(lambda: (m := sink.last_metrics("replay")) is not None and m.frames_in == cut)
        await gone(source, service.session)
        if idle_end_s:  # the service ends the dead replayer's stream once its frames have stopped that long
            await until(lambda: any(e.timed_out for e in sink.of(EndOfStream)), what="the idle stream's end")
        again = frames_publisher(sessions(connect=[endpoint]), "replay")
        await matched(again)
        await publish(again, stream.payloads)
        again.put(encode_message(EndOfStream(rig="replay", demo="again", frames=len(stream.payloads))))
        await until(lambda: any(e.demo == "again" for e in sink.of(EndOfStream)))
        await until(lambda: sink.last_metrics("replay").frames_in == cut + len(stream.payloads) + 1)
    metrics = sink.last_metrics("replay")
    ends = sink.of(EndOfStream)
    if idle_end_s:
        # The dead replayer's stream was ended by the service: its last change points flushed, marked timed out.
        assert [(e.timed_out, e.epoch, e.frames) for e in ends] == [(True, 0, cut), (False, 1, len(stream.payloads))]
        assert [a.reason for a in sink.of(StreamStarted)] == ["service_started", "idle_timeout"]
        assert metrics.rejected == {}
        events = sink.of(SegmentEvent)
        assert compare_events([e for e in events if e.epoch == 0], offline(stream, range(cut)), 20.0).match
        assert compare_events([e for e in events if e.epoch == 1], offline(stream, range(len(stream.payloads))),
                              20.0).match
        assert sequence_of(sink.messages).missing == 0
    else:
        # Never timing out, the restarted replay's times lie before the ones already seen: refused until
        # clock_change_frames of them agree with each other, then the service restarts the stream on their clock.
        changed = ServiceConfig().clock_change_frames
        assert metrics.rejected == {"time_backwards": changed - 1}
        assert [(e.timed_out, e.epoch, e.frames) for e in ends] == [
            (False, 0, cut), (False, 1, len(stream.payloads) - changed + 1)]
        assert [a.reason for a in sink.of(StreamStarted)] == ["service_started", "clock_changed"]
        events = sink.of(SegmentEvent)
        assert compare_events([e for e in events if e.epoch == 0], offline(stream, range(cut)), 20.0).match
        assert compare_events([e for e in events if e.epoch == 1],
                              offline(stream, range(changed - 1, len(stream.payloads))), 20.0).match
        assert sequence_of(sink.messages).missing == 0


# ---------------------------------------------------------------- subscribers and routers that go away
async def test_a_subscriber_gone_and_back_learns_exactly_how_many_events_it_missed(
    sessions: LoopbackSessions,
) -> None:
    endpoint = free_loopback_endpoint()
    service = SegmenterService(sessions([endpoint]), ServiceConfig(unpaced_rigs=UNPACED, metrics_interval_s=0.1))
    stream = simulated("watched", 180, seed=8)
    thirds = [range(0, 3600), range(3600, 7200), range(7200, len(stream.payloads))]
    monitor = Sink(sessions(connect=[endpoint]), "watched")  # stays, to know what the service published
    received: list[object] = []
    async with running(service):
        publisher = frames_publisher(sessions(connect=[endpoint]), "watched")
        await matched(publisher)
        for k, part in enumerate(thirds):
            subscriber_session = sessions(connect=[endpoint]) if k != 1 else None
            # The robot on every rig, the monitor on this one: a probe of another rig matches the robot alone.
            robot = Sink(subscriber_session, "*") if subscriber_session is not None else None
            if robot is not None:
                await subscribed(service.session, "vmci/probe/segments")
            await publish(publisher, [stream.payloads[i] for i in part])
            if k == 2:
                publisher.put(encode_message(EndOfStream(rig="watched", frames=len(stream.payloads))))
                await until(lambda: bool(monitor.of(EndOfStream)) and bool(robot.of(EndOfStream)))
            await until(lambda: (m := monitor.last_metrics("watched")) is not None and m.frames_in >= part.stop)
            await until(lambda: len(monitor.of(SegmentEvent)) == monitor.last_metrics("watched").events_published)
            if robot is not None:
                received += robot.segments("watched")
                robot.close()
                await gone(subscriber_session, service.session)  # no stale subscription matches the next probe
    published = monitor.of(SegmentEvent)
    got = [m for m in received if isinstance(m, SegmentEvent)]
    sequence = sequence_of(received)
    assert sequence.missing > 0 and sequence.missing == len(published) - len(got)
    (gap,) = sequence.gaps
    assert [e.sequence for e in published[gap.first_missing:gap.first_missing + gap.count]] == \
        list(range(gap.first_missing, gap.first_missing + gap.count))
    assert {e.sequence for e in got} | set(range(gap.first_missing, gap.first_missing + gap.count)) == \
        {e.sequence for e in published}


async def test_a_router_restarted_mid_stream_loses_nothing_published_after_it_is_back(
    sessions: LoopbackSessions, processes: Callable[[list[str]], subprocess.Popen[bytes]],
) -> None:
    endpoint = free_loopback_endpoint()
    router = processes(["router", "--listen", endpoint])
    wait_listening(endpoint, 30.0, check=still_running(router))
    service = SegmenterService(sessions([], [endpoint], "client"), ServiceConfig(unpaced_rigs=UNPACED, metrics_interval_s=0.1))
    sink = Sink(sessions([], [endpoint], "client"), "routed")
    stream = simulated("routed", 120, seed=10)
    half = len(stream.payloads) // 2
    async with running(service):
        publisher = frames_publisher(sessions([], [endpoint], "client"), "routed")
        await matched(publisher)
        await publish(publisher, stream.payloads[:half])
        await until(lambda: (m := sink.last_metrics("routed")) is not None and m.frames_in == half
                    and len(sink.of(SegmentEvent)) == m.events_published)
        router.send_signal(signal.SIGKILL)
        router.wait(timeout=10)
        await matched(publisher, False)
        router = processes(["router", "--listen", endpoint])
        wait_listening(endpoint, 30.0, check=still_running(router))
        await matched(publisher)
        metrics_seen = len(sink.of(Metrics))
        await until(lambda: len(sink.of(Metrics)) > metrics_seen + 2)  # the service's side is back too
        await publish(publisher, stream.payloads[half:])
        publisher.put(encode_message(EndOfStream(rig="routed", frames=len(stream.payloads))))
        await until(lambda: bool(sink.of(EndOfStream)))
    assert len(sink.of(StreamStarted)) == 1 and sink.last_metrics("routed").rejected == {}
    assert sequence_of(sink.messages).missing == 0
    assert compare_events(sink.of(SegmentEvent), offline(stream, range(len(stream.payloads))), 20.0).match


# ---------------------------------------------------------------- segmenter -> recorder under normal operation
async def test_no_event_is_lost_between_segmenter_and_recorder(
    tmp_path: Path, sessions: LoopbackSessions,
) -> None:
    endpoint = free_loopback_endpoint()
    # Tentative and retracted events too (they come with the agreement rule): the busiest event stream.
    params = SegmenterParams(tentative=True, decision_lag_s=None)
    service = SegmenterService(sessions([endpoint]), ServiceConfig(unpaced_rigs=UNPACED, metrics_interval_s=0.1, segmenter=params))
    output = tmp_path / "events.mcap"
    writer = RecordingWriter(output, chunk_bytes=8 * 1024)
    recorder = Recorder(sessions(connect=[endpoint]), writer, ["*"], flush_interval_s=0.1,
                        channels=("segments", "metrics"))
    rigs = {f"rig{k}": simulated(f"rig{k}", 120, seed=20 + k) for k in range(4)}
    client = sessions(connect=[endpoint])
    async with running(service), running(recorder):
        publishers = {rig: frames_publisher(client, rig) for rig in rigs}
        for publisher in publishers.values():
            await matched(publisher)
        await subscribed(service.session, "vmci/rig0/segments")  # the recorder's, the only one on segments
        for i in range(len(rigs["rig0"].payloads)):  # interleaved, flat out
            for rig, publisher in publishers.items():
                publisher.put(rigs[rig].payloads[i])
            if i % 64 == 63:
                await asyncio.sleep(0)
        for rig, publisher in publishers.items():
            publisher.put(encode_message(EndOfStream(rig=rig, frames=len(rigs[rig].payloads))))
        # Each rig's end of stream comes after its events, on the same key: once all are in, so is every event.
        await until(lambda: recorder.ends["segments"] == len(rigs), 60)
    writer.close()
    recording = read_recording(output)
    assert not recording.truncated and recording.skipped == 0
    assert recorder.inbox is not None and sum(recorder.inbox.dropped.values()) == 0
    assert service.dropped == 0
    for rig, stream in rigs.items():
        segments = [item.message for item in recording.messages
                    if item.topic == f"vmci/{rig}/segments"]
        events = [m for m in segments if isinstance(m, SegmentEvent)]
        assert sequence_of(segments).missing == 0 and {e.status for e in events} >= {"final", "tentative"}
        assert len(events) == service.streams[rig].events_published
        assert compare_events(events, offline(stream, range(len(stream.payloads)), params), 20.0).match, rig
