"""The running segmenter against an attacker on the same network (issue 15), over loopback Zenoh: wildcard rig
names, floods of fresh rig names, and the programs' exit codes for sessions that cannot open."""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from service_helpers import UNPACED, LoopbackSessions, running, until
from vmci_services.programs.serve import SegmenterService
from vmci_services.transport.zenoh_config import free_loopback_endpoint
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.io.recording.reader import DEFAULT_RECORDING
from vmci_stream.service.config import ServiceConfig
from vmci_stream.wire.frames import FRAME_MAGIC, MAX_PAYLOAD_BYTES, encode_frame_values
from vmci_stream.wire.messages import EndOfStream, Metrics, StreamStarted, decode_message, encode_message

VMCI = [sys.executable, "-m", "vmci_services.cli"]
BLOCK = zenoh.CongestionControl.BLOCK
"""For every put of the attacker's here: a put's default is to drop under congestion, and on a loaded machine
128 KiB puts then never left the sender (the service cannot refuse what it never got)."""


def frame(rig: str, number: int) -> bytes:
    return encode_frame_values(rig, number, number * 2_000_000, 500.0, (HAND_MARKER,), [float(number), 0.0, 0.0])


class Received:
    """Every message on one key expression, decoded, in arrival order."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.messages: list[object] = []
        loop = asyncio.get_running_loop()
        self._subscriber = session.declare_subscriber(key, lambda sample: loop.call_soon_threadsafe(
            self.messages.append, decode_message(sample.payload.to_bytes())))


async def test_wildcard_rig_names_are_refused_and_nothing_reaches_another_rigs_keys(
    sessions: LoopbackSessions,
) -> None:
    endpoint = free_loopback_endpoint()
    service = SegmenterService(sessions([endpoint]), ServiceConfig(metrics_interval_s=0.1))
    controller = sessions(connect=[endpoint])
    segments = Received(controller, "vmci/good/segments")
    metrics = Received(controller, "vmci/good/metrics")
    async with running(service):
        source = sessions(connect=[endpoint])
        good = source.declare_publisher("vmci/good/frames", congestion_control=zenoh.CongestionControl.BLOCK)
        await until(lambda: bool(good.matching_status.matching), 10)
        good.put(frame("good", 1))
        await until(lambda: any(isinstance(m, StreamStarted) for m in segments.messages), 10)
        # Zenoh takes a put on a wildcard key; its samples carry the wildcard key to the service.
        for rig in ("*", "**", "a$*", "$*b"):
            for number in range(1, 4):
                source.put(f"vmci/{rig}/frames", frame(rig, number), congestion_control=BLOCK)
            source.put(f"vmci/{rig}/frames", encode_message(EndOfStream(rig=rig, frames=3)), congestion_control=BLOCK)
        for number in range(2, 50):
            good.put(frame("good", number))
        good.put(encode_message(EndOfStream(rig="good", frames=49)))
        await until(lambda: any(isinstance(m, EndOfStream) for m in segments.messages), 10)
        await until(lambda: any(isinstance(m, Metrics) and m.frames_in == 50 for m in metrics.messages), 10)
    assert {m.rig for m in segments.messages + metrics.messages} == {"good"}
    assert [type(m).__name__ for m in segments.messages].count("StreamStarted") == 1
    assert set(service.streams) == {"good"}
    assert service.refused == {"not_literal_rig": 16}  # every wildcard payload reached the service and was refused
    assert metrics.messages[-1].service_refused == dict(service.refused)


async def test_live_rigs_are_capped_taken_on_at_a_bounded_rate_and_forgotten_once_ended_and_silent(
    sessions: LoopbackSessions,
) -> None:
    """At most ``max_rigs`` live; new ones taken on at ``new_rigs_per_s`` (a burst of as many), the rest refused
    and counted; a rig ended by the idle limit and silent since is forgotten and its metrics stop; a rig that
    comes later is taken on again. The rate is checked against this run's own clock, not a quiet machine's."""
    endpoint = free_loopback_endpoint()
    config = ServiceConfig(metrics_interval_s=0.1, max_rigs=8, new_rigs_per_s=4, idle_end_s=0.3, evict_after_s=0.3)
    service = SegmenterService(sessions([endpoint]), config)
    controller = sessions(connect=[endpoint])
    metrics = Received(controller, "vmci/*/metrics")

    def taken_on() -> int:
        return len(service.streams) + service.evicted

    async with running(service):
        source = sessions(connect=[endpoint])
        probe = source.declare_publisher("vmci/probe/frames")
        await until(lambda: bool(probe.matching_status.matching), 10)
        started = time.monotonic()
        for i in range(40):  # a flood of fresh names, one frame each
            source.put(f"vmci/flood{i}/frames", frame(f"flood{i}", 1), congestion_control=BLOCK)
        await until(lambda: sum(service.refused.values()) + taken_on() == 40, 30)
        # The burst: the 4 a second allows at once, and one more for each quarter second the burst took to go
        # through (none on a quiet machine, where it takes milliseconds).
        burst = len(service.streams)
        assert 4 <= burst <= 4 + 4 * (time.monotonic() - started), burst
        assert service.refused == {"admission_limited": 40 - burst}
        live = [burst]
        for i in range(40, 80):  # over the next seconds: taken on at 4 a second up to the cap
            source.put(f"vmci/flood{i}/frames", frame(f"flood{i}", 1), congestion_control=BLOCK)
            await asyncio.sleep(0.05)  # the flood's pace (20 new names a second), not a wait for anything
            live.append(len(service.streams))
        await until(lambda: sum(service.refused.values()) + taken_on() == 80, 30)
        elapsed = time.monotonic() - started
        refused = service.refused["too_many_rigs"] + service.refused["admission_limited"]
        assert max(live) <= 8 and refused == 80 - taken_on()
        assert taken_on() <= 4 + 4 * elapsed, (taken_on(), elapsed)  # the burst, then 4 a second
        # Ended by the idle limit and silent since: forgotten, publishers and all; their metrics stop.
        await until(lambda: not service.streams, 30)
        assert not service._publishers and not service._routes and service.evicted >= 8
        # Each forgotten rig's last metrics (its ended stream's) went out before it was forgotten.
        await until(lambda: len({m.rig for m in metrics.messages if m.epoch >= 1}) == service.evicted, 30)
        # A rig that comes later is taken on once the budget allows (each refused try is counted first); its
        # metrics then say the metrics timer is turning: none of a forgotten rig's may come after them. The
        # service publishes all of them on one session, so they arrive in the order they went out.
        tries = 0
        while "late" not in service.streams:
            refused_before = service.refused["admission_limited"]
            tries += 1
            source.put("vmci/late/frames", frame("late", tries), congestion_control=BLOCK)
            await until(lambda: "late" in service.streams or service.refused["admission_limited"] > refused_before,
                        30, what="the late rig taken on or refused")
        def late_metrics() -> int:
            return sum(isinstance(m, Metrics) and m.rig == "late" for m in metrics.messages)

        for number in range(tries + 1, tries + 4):  # three turns of the metrics timer, each after a new frame
            before = late_metrics()
            source.put("vmci/late/frames", frame("late", number), congestion_control=BLOCK)
            await until(lambda: late_metrics() > before, 30, what="a metrics message of the late rig")
        first_late = next(k for k, m in enumerate(metrics.messages) if m.rig == "late")
        forgotten = [m.rig for m in metrics.messages[first_late:] if m.rig != "late"]
        assert forgotten == [], f"metrics kept going out for forgotten rigs: {sorted(set(forgotten))}"


async def test_a_rig_forgotten_in_the_tick_that_ends_its_stream_still_publishes_its_last_metrics(
    sessions: LoopbackSessions,
) -> None:
    """With the idle end and the eviction due together (a service that took in the last frames late, or the two
    limits alike), the rig is ended and forgotten in one tick: its last metrics, with the ended stream's totals,
    must still go out, or a consumer never learns what the stream came to."""
    endpoint = free_loopback_endpoint()
    config = ServiceConfig(metrics_interval_s=0.1, idle_end_s=0.3, evict_after_s=0.3)
    service = SegmenterService(sessions([endpoint]), config)
    controller = sessions(connect=[endpoint])
    metrics = Received(controller, "vmci/late/metrics")
    async with running(service):
        source = sessions(connect=[endpoint])
        frames = source.declare_publisher("vmci/late/frames", congestion_control=zenoh.CongestionControl.BLOCK)
        await until(lambda: bool(frames.matching_status.matching), 10)
        for number in range(1, 31):
            frames.put(frame("late", number))
        await until(lambda: service.evicted == 1, 10)
        await until(lambda: any(isinstance(m, Metrics) and m.epoch == 1 for m in metrics.messages), 10,
                    "the metrics of the ended stream")
    last = metrics.messages[-1]
    assert isinstance(last, Metrics) and (last.epoch, last.frames_in, last.frames_accepted) == (1, 30, 30)


async def test_payloads_over_the_size_limit_are_refused_uncopied_and_the_good_rigs_frames_all_come_through(
    sessions: LoopbackSessions,
) -> None:
    endpoint = free_loopback_endpoint()
    service = SegmenterService(sessions([endpoint]), ServiceConfig(metrics_interval_s=0.1))
    controller = sessions(connect=[endpoint])
    metrics = Received(controller, "vmci/good/metrics")
    async with running(service):
        source = sessions(connect=[endpoint])
        good = source.declare_publisher("vmci/good/frames", congestion_control=zenoh.CongestionControl.BLOCK)
        await until(lambda: bool(good.matching_status.matching), 10)
        big = FRAME_MAGIC + bytes(MAX_PAYLOAD_BYTES - len(FRAME_MAGIC) + 1)
        for number in range(1, 21):
            good.put(frame("good", number))
            source.put("vmci/bulk/frames", big, congestion_control=BLOCK)
            source.put("vmci/good/frames", big, congestion_control=BLOCK)
        await until(lambda: service.refused["too_large"] == 40, 30, what="40 refused as too large")
        # The metrics that count every refusal: one taken before the last refusal would count fewer.
        await until(lambda: any(isinstance(m, Metrics) and m.frames_in == 20 and m.service_refused.too_large == 40
                                for m in metrics.messages), 30, "metrics counting all 40 refusals")
    # Refused before any rig: no stream for the big payloads' rig, nothing counted against the good rig.
    assert service.refused == {"too_large": 40} and set(service.streams) == {"good"}
    stream = service.streams["good"]
    assert (stream.frames_accepted, dict(stream.rejected), stream.dropped) == (20, {}, 0)
    assert metrics.messages[-1].service_refused == {"too_large": 40}  # and none after them counts otherwise



SHM_SENDER = """
import sys, time, zenoh
from zenoh.shm import ShmProvider
from vmci_services.transport.zenoh_config import session_config
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.wire.frames import encode_frame_values
from vmci_stream.wire.messages import EndOfStream, encode_message

config = session_config(["tcp/127.0.0.1:0"], [sys.argv[1]])
config.insert_json5("transport/shared_memory/enabled", "true")  # Zenoh's default, which any other program keeps
session = zenoh.open(config)
# Each payload in shared memory from the first: Zenoh's own copy into its 16 MiB pool (what `vmci replay` did)
# starts only once the pool is ready, after a number of payloads that depends on the machine's load.
pool = ShmProvider.default_backend(1 << 20)
frames = session.declare_publisher("vmci/shm/frames", congestion_control=zenoh.CongestionControl.BLOCK)
while not frames.matching_status.matching:
    time.sleep(0.005)
for first in range(1, 1201, 60):
    payload = b"".join(encode_frame_values("shm", n, n * 2_000_000, 500.0, (HAND_MARKER,), [float(n), 0.0, 0.0])
                       for n in range(first, first + 60))
    buffer = pool.alloc(len(payload))
    buffer[:] = payload
    frames.put(buffer)
frames.put(encode_message(EndOfStream(rig="shm", frames=1200)))
sys.stdin.read()  # until the test has seen the take
session.close()
"""


def mapped_zenoh_shared_memory() -> set[str]:
    """The Zenoh shared-memory segments (``/dev/shm/*.zenoh``) this process has mapped."""
    paths = {line.split()[-1] for line in Path("/proc/self/maps").read_text().splitlines()}
    return {path for path in paths if path.startswith("/dev/shm/") and path.endswith(".zenoh")}


async def test_takes_from_senders_offering_shared_memory_leave_no_segment_mapped_in_the_service(
    sessions: LoopbackSessions,
) -> None:
    """A receiver whose Zenoh takes shared memory maps each sender's pool (of the sender's chosen size) and
    never unmaps it, not even once the sender is gone: ``vmci serve`` kept ~20 MB per replayed take (issue 22)."""
    endpoint = free_loopback_endpoint()
    service = SegmenterService(sessions([endpoint]), ServiceConfig(unpaced_rigs=UNPACED))
    before = mapped_zenoh_shared_memory()
    async with running(service):
        for take in range(3):  # a sender process per take, as `vmci replay` is
            sender = subprocess.Popen([sys.executable, "-c", SHM_SENDER, endpoint], stdin=subprocess.PIPE)
            try:
                await until(lambda: "shm" in service.streams and service.streams["shm"].epoch == take + 1, 30,
                            f"the end of take {take} of the shared-memory sender")
            finally:
                sender.communicate(timeout=30)
            assert sender.returncode == 0
    stream = service.streams["shm"]
    assert (stream.frames_accepted, dict(stream.rejected)) == (3 * 1200, {})
    assert mapped_zenoh_shared_memory() == before


def test_the_drill_runs_end_to_end_and_its_big_payloads_are_refused_by_size() -> None:
    """``vmci drill`` at its shortest: every attack at once, the good rig's events those of the offline path.
    Its RSS and CPU limits are for a quiet machine (docs/benchmarks.md's runs); under the rest of the suite the
    test holds the service's peak RSS growth to 256 MiB, which the big payloads broke by far before they
    were refused by their length (+521 MB)."""
    done = subprocess.run([*VMCI, "drill", "--seconds", "20", "--json"], capture_output=True, text=True, timeout=120)
    assert done.returncode in (0, 1), done.stderr[-2000:]  # 1: a limit was broken, and the report says which
    report = json.loads(done.stdout)
    load_dependent = {"rss_growth_bytes", "rss_peak_bytes", "cpu_added_by_flood"}
    if not set(report["failed_checks"]) <= load_dependent:
        pytest.fail(f"the drill failed {report['failed_checks']}: {json.dumps(report)}")
    assert report["rss_peak_bytes"] - report["rss_before_bytes"] < 256 * 2**20, report["failed_checks"]
    assert report["change_points_match_offline"] and report["good_dropped"] == 0
    assert report["foreign_messages_on_good_keys"] == 0 and report["good_frames_refused"] == 0
    assert report["good_rejected"] == {"malformed": 1, "time_jump": 1}  # the nested JSON, the forged frame
    assert report["big_flood_payloads"] > 0
    # What Zenoh delivered of them before the attacker's session closed; each refused by its length alone.
    assert 0 < report["service_refused"]["too_large"] == report["big_flood_refused"] <= report["big_flood_payloads"]


def _port_in_use() -> tuple[socket.socket, str]:
    holder = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    holder.bind(("127.0.0.1", 0))
    holder.listen()
    return holder, f"tcp/127.0.0.1:{holder.getsockname()[1]}"


@pytest.mark.parametrize("endpoint,says", [
    ("tcp/no-such-host.invalid:7447", "cannot open the Zenoh session"),
    ("port-in-use", "cannot open the Zenoh session"),
    ("tls/127.0.0.1:0", "Missing TLS"),
])
def test_serve_says_why_its_session_cannot_open(endpoint: str, says: str) -> None:
    holder = None
    if endpoint == "port-in-use":
        holder, endpoint = _port_in_use()
    try:
        done = subprocess.run([*VMCI, "serve", "--listen", endpoint], capture_output=True, text=True, timeout=60)
    finally:
        if holder is not None:
            holder.close()
    assert done.returncode == 1 and says in done.stderr and "Traceback" not in done.stderr, done.stderr


def test_serve_refuses_a_queue_it_could_not_allocate(tmp_path: Path) -> None:
    config = tmp_path / "serve.toml"
    config.write_text("queue_capacity = 100000000000\n")
    done = subprocess.run([*VMCI, "serve", "--config", str(config)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "queue_capacity" in done.stderr, done.stderr


def test_replay_of_a_recording_that_yields_nothing_is_an_error(tmp_path: Path) -> None:
    damaged = bytearray(DEFAULT_RECORDING.read_bytes())
    damaged[2000] ^= 0x10
    path = tmp_path / "flipped.mcap"
    path.write_bytes(damaged)
    done = subprocess.run([*VMCI, "replay", str(path), "--wait", "1"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "no message is readable" in done.stderr, done.stderr
