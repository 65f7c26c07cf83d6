"""One sender must not starve the others (issue 23): each rig's own queue served round-robin within one byte
budget, and a rig's stream time held to the wall clock's pace. The library's parts first, then the running
service against a rig with valid credentials that sends as many engine steps as it can."""

from __future__ import annotations

import json
import subprocess
import sys
from functools import partial

import pytest
import zenoh

from service_helpers import LoopbackSessions, running, subscribed, until
from vmci_services.programs.replay import _PaceWatch
from vmci_services.programs.serve import SegmenterService
from vmci_services.transport.zenoh_config import free_loopback_endpoint, is_matched
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.params import DEFAULT_PARAMS
from vmci_stream.service.config import ServiceConfig
from vmci_stream.service.pace import WallClockPace
from vmci_stream.service.rig_queues import RigQueues, payload_cost
from vmci_stream.service.rig_stream import RigStream
from vmci_stream.wire.frames import encode_frame_values
from vmci_stream.wire.keys import frames_key, metrics_key
from vmci_stream.wire.messages import EndOfStream, Metrics, Percentiles, RejectionCounts, encode_message

VMCI = [sys.executable, "-m", "vmci_services.cli"]
SECOND = 1_000_000_000


def frames(rig: str, first: int, count: int, rate_hz: float = 20.0) -> bytes:
    """``count`` consecutive frames of ``rig`` from number ``first``, one payload."""
    return b"".join(encode_frame_values(rig, number, round(number * SECOND / rate_hz), rate_hz, (HAND_MARKER,),
                                        [float(number), 0.0, 0.0]) for number in range(first, first + count))


# ---------------------------------------------------------------- the queues
def test_a_round_takes_one_payload_of_each_rig_however_many_one_of_them_sent() -> None:
    queues = RigQueues(budget_bytes=1 << 20)
    for key in ("vmci/flood/frames", "vmci/good/frames"):
        queues.admit(key)
    for n in range(1000):
        queues.put("vmci/flood/frames", b"f%d" % n, n)
    queues.put("vmci/good/frames", b"g", 0)
    assert [payload for _, payload, _ in queues.next_round()] == [b"f0", b"g"]
    assert [payload for _, payload, _ in queues.next_round()] == [b"f1"]
    assert queues.backlog("vmci/flood/frames") == 998 and queues.backlog("vmci/good/frames") == 0


def test_a_full_budget_drops_the_flooders_oldest_never_a_rig_within_its_share() -> None:
    payload = bytes(100)
    budget = 50 * payload_cost(payload)
    queues = RigQueues(budget_bytes=budget)
    for key in ("vmci/flood/frames", "vmci/good/frames"):
        queues.admit(key)
    for n in range(10_000):
        queues.put("vmci/flood/frames", payload, n)
        if n % 1000 == 0:  # the good rig's few payloads (fewer than its share, 25) come while the flood fills it
            queues.put("vmci/good/frames", payload, n)
    assert queues.dropped("vmci/good/frames") == 0 and queues.backlog("vmci/good/frames") == 10
    assert queues.queued_bytes <= budget
    assert queues.dropped("vmci/flood/frames") == 10_000 - queues.backlog("vmci/flood/frames")
    # The flooder kept its newest: drop-oldest.
    while queues.waiting:
        last = queues.next_round()[0]
    assert last[0] == "vmci/flood/frames" and last[2] == 9_999


def test_one_byte_payloads_are_bounded_by_their_overhead_too() -> None:
    budget = 1 << 18
    queues = RigQueues(budget_bytes=budget)
    for n in range(100_000):
        queues.put("vmci/new/frames", b"x", n)
    assert queues.queued_bytes <= budget and queues.newcomers_dropped == 100_000 - budget // payload_cost(b"x")


def test_a_rig_taken_on_keeps_the_order_of_what_it_sent_while_it_waited() -> None:
    queues = RigQueues(budget_bytes=1 << 20)
    for n in range(5):
        queues.put("vmci/a/frames", b"a%d" % n, n)
        queues.put("vmci/b/frames", b"b%d" % n, n)
    first = queues.next_round()
    assert [payload for _, payload, _ in first] == [b"a0"]  # the newcomers' queue is one participant
    queues.admit("vmci/a/frames")
    queues.put("vmci/a/frames", b"a5", 5)
    taken = []
    while queues.waiting:
        taken += [payload for _, payload, _ in queues.next_round()]
    assert [p for p in taken if p.startswith(b"a")] == [b"a1", b"a2", b"a3", b"a4", b"a5"]
    assert [p for p in taken if p.startswith(b"b")] == [b"b0", b"b1", b"b2", b"b3", b"b4"]
    assert queues.queued_bytes == 0


# ---------------------------------------------------------------- the pace
def test_a_stream_may_lead_the_wall_clock_by_max_lead_s_and_no_more() -> None:
    pace = WallClockPace(max_lead_s=2.0)
    period = SECOND // 20
    admitted = [pace.admits(n * period, arrival_ns=0, now_ns=0, period_ns=period) for n in range(100)]
    assert admitted == [True] * 40 + [False] * 60  # 40 frames of 50 ms: 2 s of stream in no wall time
    # A second of wall time later, a second more of stream.
    assert [pace.admits(n * period, arrival_ns=SECOND, now_ns=SECOND, period_ns=period)
            for n in range(40, 80)] == [True] * 20 + [False] * 20


def test_new_streams_gain_no_lead_and_forged_arrival_stamps_gain_no_wall_time() -> None:
    pace = WallClockPace(max_lead_s=2.0)
    period = SECOND // 20
    taken = 0
    for restart in range(100):  # each stream on a fresh clock starting at 0
        pace.new_stream()
        taken += sum(pace.admits(n * period, arrival_ns=0, now_ns=0, period_ns=period) for n in range(10))
    assert taken == 40
    # A stamp in the future is taken as now; one in the past as the previous arrival.
    assert not pace.admits(10 * period, arrival_ns=100 * SECOND, now_ns=0, period_ns=period)
    assert not pace.admits(10 * period, arrival_ns=-100 * SECOND, now_ns=0, period_ns=period)


def test_the_service_stream_refuses_frames_ahead_of_the_wall_clock_unless_unpaced() -> None:
    config = ServiceConfig(unpaced_rigs=["replay-$*"])
    assert config.max_lead_s_of("replay-1") is None and config.max_lead_s_of("lab") == config.max_lead_s
    paced = RigStream("lab", DEFAULT_PARAMS, HAND_MARKER, None, max_lead_s=config.max_lead_s_of("lab"))
    unpaced = RigStream("replay-1", DEFAULT_PARAMS, HAND_MARKER, None, max_lead_s=None)
    for first in range(1, 64 * 10, 64):  # 32 s of stream at 20 Hz, all at once
        paced.handle(frames("lab", first, 64), arrival_ns=0)
        unpaced.handle(frames("replay-1", first, 64), arrival_ns=0)
    assert paced.frames_accepted == 40 and paced.rejected == {"ahead_of_wall_clock": 640 - 40}
    assert unpaced.frames_accepted == 640 and not unpaced.rejected
    # Its end of stream still ends it: the next stream starts with the lead it had.
    paced.handle(encode_message(EndOfStream(rig="lab", frames=40)), arrival_ns=0)
    paced.handle(frames("lab", 1, 1), arrival_ns=0)
    assert paced.epoch == 1 and paced.frames_accepted == 40


# ---------------------------------------------------------------- the running service
@pytest.mark.parametrize("flood_s", [3.0, 10.0])
def test_a_rig_flooding_engine_steps_costs_the_good_rig_nothing(flood_s: float) -> None:
    """``vmci drill --attack rig-flood``: a rig with valid credentials sends 64-frame payloads at a claimed 20 Hz
    as fast as it can. The good rig's events are the offline path's, none of its frames is lost, and the
    flooder's frames beyond the lead are refused before the engine. Its latency and CPU limits are for a quiet
    machine (the report's verdict, docs/reliability.md's runs); under the rest of the suite the test holds the
    structure: the flood's frames were almost all refused, so the service did not segment them."""
    seconds = 25 if flood_s < 5 else 32
    done = subprocess.run([*VMCI, "drill", "--attack", "rig-flood", "--seconds", str(seconds), "--flood-seconds",
                           str(flood_s), "--json"], capture_output=True, text=True, timeout=180)
    assert done.returncode in (0, 1), done.stderr[-2000:]  # 1: a limit was broken, and the report says which
    report = json.loads(done.stdout)
    load_dependent = {"good_latency_ms_during_flood", "cpu_after_flood", "rss_peak_bytes"}
    if not set(report["failed_checks"]) <= load_dependent:
        pytest.fail(f"the drill failed {report['failed_checks']}: {json.dumps(report)}")
    assert report["change_points_match_offline"] and report["good_dropped"] == 0
    assert report["frames_accepted"] == report["frames"] and report["good_events_during_flood"] > 0
    assert report["flood_payloads"] > 0 and report["flood_frames_in"] > 0
    # The lead (2 s at 20 Hz: 40 steps) plus the wall time of the flood and of its backlog, at 20 steps a second.
    assert report["flood_frames_accepted"] <= 40 + 20 * (report["flood_s"] + 30)
    assert set(report["flood_rejected"]) == {"ahead_of_wall_clock"}


async def test_a_replay_faster_than_real_time_learns_that_the_service_refuses_it(
    sessions: LoopbackSessions, caplog: pytest.LogCaptureFixture,
) -> None:
    """The service says it refuses a paced rig's frames only in its log and metrics: the replay watches the
    metrics and tells its user what to do."""
    endpoint = free_loopback_endpoint()
    service = SegmenterService(sessions([endpoint]), ServiceConfig(metrics_interval_s=0.1, unpaced_rigs=["fast"]))
    client = sessions(connect=[endpoint])
    async with running(service):
        watches = {rig: _PaceWatch(client, [rig]) for rig in ("paced", "fast")}
        for rig in watches:
            await subscribed(service.session, metrics_key(rig))  # the watch's subscription reached the service
            publisher = client.declare_publisher(frames_key(rig), congestion_control=zenoh.CongestionControl.BLOCK)
            await until(partial(is_matched, publisher), 10)
            for first in range(1, 64 * 20, 64):  # 64 s of stream at 20 Hz, at once
                publisher.put(frames(rig, first, 64))
            publisher.undeclare()
        await until(lambda: watches["paced"].refused > 0, 30, "the paced rig's refusals in its metrics")
        await until(lambda: (m := service.streams.get("fast")) is not None and m.frames_in == 64 * 20, 30)
    for watch in watches.values():
        watch.close()
    assert watches["fast"].refused == 0
    assert [record.getMessage() for record in caplog.records if record.name == "vmci.replay"] == [
        "the service refuses rig paced's frames as running ahead of the wall clock: a replay faster than real time "
        "needs `vmci serve --unpaced-rig paced` (or replay at --speed 1)"]


def _refusals(rig: str, refused: int, wall_time_ns: int) -> bytes:
    return encode_message(Metrics(
        rig=rig, sequence=0, wall_time_ns=wall_time_ns, interval_s=1.0, epoch=0, run_id=1, frames_in=refused + 1,
        frames_accepted=1, dropped=0, occluded_frames=0, gaps=0,
        rejected=RejectionCounts(ahead_of_wall_clock=refused), queue_depth=0, queue_capacity=1, events_published=0,
        processing_us=Percentiles(count=0), frame_latency_ms=Percentiles(count=0), latency_ms=Percentiles(count=0),
        alive_particles=1, state_bytes=1))


async def test_the_pace_watch_counts_refusals_already_in_the_first_metrics_it_sees(sessions: LoopbackSessions) -> None:
    """A quick service counts every refusal of a replay before its first metrics of a new rig go out: they are
    the replay's all the same. Only what metrics published before the watch began show is not."""
    endpoint = free_loopback_endpoint()
    service_side = sessions([endpoint])
    watch = _PaceWatch(sessions(connect=[endpoint]), ["new", "known"])
    publishers = {rig: service_side.declare_publisher(metrics_key(rig)) for rig in ("new", "known")}
    for publisher in publishers.values():
        await until(partial(is_matched, publisher), 10)
    begun = watch._started_ns
    publishers["known"].put(_refusals("known", 5, begun - 1))  # before the replay: not its refusals
    publishers["known"].put(_refusals("known", 8, begun + 1))
    publishers["new"].put(_refusals("new", 19, begun + 1))  # the service's first metrics of the rig
    await until(lambda: watch.refused == 3 + 19, 10, "both rigs' refusals counted")
    watch.close()
