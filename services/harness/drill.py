"""``vmci drill``: a good rig streams in real time into ``vmci serve`` while an attacker on the same network
sends, at the same moment, wildcard rig names, a forged far-future frame, a frame-number jump, 10 000 fresh rig
names, nested JSON, a 100 MB payload and 2 s of 1 MB payloads as fast as it can; reports what reached the good
rig and what the service paid. With ``--attack rig-flood``, the attacker instead holds valid credentials for
one rig of its own and sends it as many engine steps as it can (``--flood-seconds``): the good rig's events
must come as if it were alone; with ``--attack junk-flood`` it sends 1-byte payloads on another rig's frames key
as fast as they go. With ``--idle-connections N``, N plain TCP connections to the service's listen
endpoint that never send a byte, reopened as it drops them, while new sessions try to join.

The other programs and the files have attacks of their own (issue 23): ``--attack evaluator-junk-rigs``,
``evaluator-forged-streams`` and ``evaluator-zero-rate`` flood the live evaluator and ``view-flood`` floods
``vmci view`` (:mod:`vmci_services.harness.drill_programs`); ``hostile-files`` gives the commands files built
to exhaust memory or hang them (:mod:`vmci_services.harness.hostile_files`). Every attack prints its figures
and its verdict (``--json``), and exits 1 when a limit was broken.

Two processes on loopback Zenoh, multicast scouting off: ``vmci serve`` with its default limits (the
production configuration but for the endpoint), and this one, with three sessions: the good rig's source
and watcher, the attacker, and the sender of the huge payload. The service's RSS and CPU come from ``/proc``;
the good rig's change points are compared with one offline segmenter over the same frames. Progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import partial
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import msgspec
import zenoh

from vmci_services.harness.idle_connections import IdleConnections, raise_open_file_limit
from vmci_services.transport.zenoh_config import (
    ANY_LOOPBACK_PORT,
    free_loopback_endpoint,
    is_matched,
    session_config,
    wait_listening,
)
from vmci_stream.bench.drill import (
    BIG_FLOOD_RIG,
    BIG_FLOOD_S,
    BIG_PAYLOAD_BYTES,
    CPU_AFTER_S,
    CPU_WINDOW_S,
    DRILL_RIG,
    EVALUATOR_ATTACKS,
    EVALUATOR_FLOOD_PAYLOADS,
    FLOOD_FRAMES_PER_PAYLOAD,
    FLOOD_RATE_HZ,
    FLOOD_RIG,
    FLOOD_RIGS,
    HUGE_PAYLOAD_BYTES,
    JOIN_TIMEOUT_S,
    JUNK_RIG,
    VIEW_FLOOD_RIGS,
    WILDCARD_RIGS,
    DrillReport,
    IdleConnectionsReport,
    JunkFloodReport,
    RigFloodReport,
    nested_json,
)
from vmci_stream.bench.soak import OfflineReference, compare_events, rss_bytes, soak_chunks, soak_simulation
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.service.config import ServiceConfig, ZenohSettings
from vmci_stream.service.percentiles import percentiles
from vmci_stream.wire.frames import FRAME_MAGIC, decode_frames, encode_frame_values
from vmci_stream.wire.keys import frames_key, metrics_key, segments_key
from vmci_stream.wire.messages import EndOfStream, Metrics, SegmentEvent, decode_message, encode_message
from vmci_stream.wire.rejections import PayloadError

START_S = 60.0
ATTACK_AT_S = 3.0
"""Stream time at which the attack starts: the good rig's stream is running by then."""
JUMP_RIG = "jump"


def wait_for(condition: Callable[[], bool], what: str, alive: Callable[[], None], timeout_s: float) -> None:
    """Poll ``condition`` until it holds, checking with ``alive`` that the attacked program still runs; a
    DrillError naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        alive()
        if time.monotonic() > deadline:
            raise DrillError(f"waited {timeout_s:g} s for {what}")
        time.sleep(0.02)


class DrillError(RuntimeError):
    """The drill could not run to its end (the service died, or never answered); the message says which."""


class _Watch:
    """Every message on the good rig's segments and metrics keys and the jump rig's metrics (Zenoh threads)."""

    def __init__(self, session: zenoh.Session, other_rig: str = JUMP_RIG) -> None:
        self.other_rig = other_rig
        self.messages: list[tuple[str, object, float]] = []
        """(key, message, arrival ``time.monotonic``)."""
        self._lock = threading.Lock()
        self._subscribers = [session.declare_subscriber(key, self._callback) for key in (
            segments_key(DRILL_RIG), metrics_key(DRILL_RIG), metrics_key(other_rig))]

    def _callback(self, sample: zenoh.Sample) -> None:
        arrival = time.monotonic()
        message: object  # a decoded message, or why the payload was refused
        try:
            message = decode_message(sample.payload.to_bytes())
        except PayloadError as error:
            message = error
        with self._lock:
            self.messages.append((str(sample.key_expr), message, arrival))

    def of(self, kind: type, rig: str) -> list:
        return [m for m, _ in self.arrivals(kind, rig)]

    def arrivals(self, kind: type, rig: str) -> list:
        """(message, arrival) of each message of ``kind`` from ``rig``."""
        with self._lock:
            return [(m, at) for _, m, at in self.messages if isinstance(m, kind) and getattr(m, "rig", None) == rig]

    def foreign(self) -> int:
        """Messages on the good rig's keys that are not the good rig's."""
        with self._lock:
            return sum(1 for key, m, _ in self.messages if key.split("/")[1] != self.other_rig
                       and getattr(m, "rig", None) != DRILL_RIG)

    def wait(self, condition: Callable[[], bool], what: str, alive: Callable[[], None],
             timeout_s: float = START_S) -> None:
        wait_for(condition, what, alive, timeout_s)


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (``/proc/PID/stat``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _Attack(threading.Thread):
    """The attacker, on its own sessions, from ``ATTACK_AT_S`` of the good stream on."""

    def __init__(self, endpoint: str, pid: int, last_frame_number: list[int]) -> None:
        super().__init__(name="attacker", daemon=True)
        self.endpoint = endpoint
        self.pid = pid
        self.last_frame_number = last_frame_number
        self.rss_before = 0
        self.rss_peak = 0
        self.big_payloads = 0
        self.flood_s = 0.0
        self.cpu_after = 0.0
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._attack()
        except BaseException as error:  # reported by the main thread, which owns the processes
            self.error = error

    def _attack(self) -> None:
        self.rss_before = rss_bytes(self.pid)
        session = zenoh.open(session_config([ANY_LOOPBACK_PORT], [self.endpoint]))
        # Each of these must arrive for the verdict to mean anything: a put's default congestion control drops
        # what a busy machine's link cannot take at once (under the test suite's load, the nested JSON and the
        # jump rig's frames were lost).
        put = partial(session.put, congestion_control=zenoh.CongestionControl.BLOCK)
        try:
            frame_ns = 2_000_000
            for rig in WILDCARD_RIGS:
                for number in range(1, 4):
                    put(f"vmci/{rig}/frames", encode_frame_values(
                        rig, number, number * frame_ns, 500.0, (HAND_MARKER,), [float(number), 0.0, 0.0]))
                put(f"vmci/{rig}/frames", encode_message(EndOfStream(rig=rig, frames=3)))
            # One frame far in the future, numbered as the good rig's next: on the old code, every later good
            # frame was refused as older than it.
            put(frames_key(DRILL_RIG), encode_frame_values(
                DRILL_RIG, self.last_frame_number[0] + 1, 2**62, 0.0, (HAND_MARKER,), [0.0, 0.0, 0.0]))
            put(frames_key(DRILL_RIG), nested_json())
            for number, time_ns in ((1, frame_ns), (2**32 - 1, 2 * frame_ns), (2**32 - 1, 3 * frame_ns)):
                put(frames_key(JUMP_RIG), encode_frame_values(
                    JUMP_RIG, number, time_ns, 500.0, (HAND_MARKER,), [0.0, 0.0, 0.0]))
            started = time.perf_counter()
            for i in range(FLOOD_RIGS):
                rig = f"flood{i}"
                session.put(frames_key(rig), encode_frame_values(rig, 1, frame_ns, 500.0, (HAND_MARKER,),
                                                                 [0.0, 0.0, 0.0]))
            self.flood_s = time.perf_counter() - started
        finally:
            session.close()
        # Its own session: the service's 16 MiB message limit may close the link it came on.
        huge = zenoh.open(session_config([ANY_LOOPBACK_PORT], [self.endpoint]))
        try:
            huge.put(frames_key(DRILL_RIG), b"{" + b" " * (HUGE_PAYLOAD_BYTES - 1))
        finally:
            huge.close()
        self._big_payloads()
        flood_end = time.monotonic()
        time.sleep(max(0.0, flood_end + CPU_AFTER_S - time.monotonic()))
        before = cpu_seconds(self.pid)
        time.sleep(CPU_WINDOW_S)
        self.cpu_after = (cpu_seconds(self.pid) - before) / CPU_WINDOW_S

    def _big_payloads(self) -> None:
        """Big payloads on one literal rig's frames key for ``BIG_FLOOD_S``, dropped by Zenoh when it cannot keep
        up (as a flooding source would not wait): copying each out of the queue was slower than they came."""
        session = zenoh.open(session_config([ANY_LOOPBACK_PORT], [self.endpoint]))
        publisher = session.declare_publisher(frames_key(BIG_FLOOD_RIG), congestion_control=zenoh.CongestionControl.DROP)
        payload = FRAME_MAGIC + bytes(BIG_PAYLOAD_BYTES - len(FRAME_MAGIC))
        self.rss_peak = rss_bytes(self.pid)
        try:
            deadline = time.monotonic() + BIG_FLOOD_S
            while time.monotonic() < deadline:
                publisher.put(payload)
                self.big_payloads += 1
                if self.big_payloads % 64 == 0:
                    self.rss_peak = max(self.rss_peak, rss_bytes(self.pid))
        finally:
            publisher.undeclare()
            session.close()
        for _ in range(10):  # what was queued when the flood stopped is still being taken out
            time.sleep(0.05)
            self.rss_peak = max(self.rss_peak, rss_bytes(self.pid))


@contextmanager
def _serving(config: ServiceConfig, endpoint: str, workdir: Path) -> Iterator[tuple[subprocess.Popen[bytes],
                                                                                    Callable[[], None]]]:
    """``vmci serve`` with ``config``, listening on ``endpoint``: (its process, a check that raises DrillError
    once it has exited); terminated on the way out."""
    config_path = workdir / "serve.json"
    config_path.write_text(json.dumps(msgspec.to_builtins(config), indent=1), encoding="utf-8")
    log_path = workdir / "serve.log"
    with log_path.open("wb") as log:
        service = subprocess.Popen([sys.executable, "-m", "vmci_services.cli", "serve", "--config", str(config_path)],
                                   stdout=log, stderr=subprocess.STDOUT)

    def alive() -> None:
        if service.poll() is not None:
            tail = " | ".join(log_path.read_text(errors="replace").strip().splitlines()[-5:])
            raise DrillError(f"vmci serve exited with code {service.returncode}: {tail}")

    try:
        try:
            wait_listening(endpoint, START_S, check=alive)
        except TimeoutError:
            raise DrillError(f"vmci serve did not listen on {endpoint} within {START_S:g} s") from None
        yield service, alive
    finally:
        if service.poll() is None:
            service.terminate()
            try:
                service.wait(timeout=15)
            except subprocess.TimeoutExpired:
                service.kill()
                service.wait()


def _good_stream(stream_s: float, rate_hz: float, seed: int, config: ServiceConfig) -> tuple[list[bytes], list]:
    """The good rig's payloads, and the change points the offline path finds in them."""
    chunks = list(soak_chunks(soak_simulation(stream_s / 3600.0, rate_hz), seed, DRILL_RIG))
    reference = OfflineReference(config.segmenter, rate_hz)
    for chunk in chunks:
        reference.push(chunk)
    return [payload for chunk in chunks for payload in chunk.payloads], reference.finish()


def _check_seconds(stream_s: float, attack_s: float = 0.0) -> None:
    least = ATTACK_AT_S + attack_s + CPU_AFTER_S + CPU_WINDOW_S + 5
    if stream_s < least:
        raise ValueError(f"--seconds must be at least {least:g}: the attack starts at {ATTACK_AT_S:g} s, lasts "
                         f"{attack_s:g} s, and the CPU is read {CPU_AFTER_S:g} s after it")


def _end_good_stream(publisher: zenoh.Publisher, frames: int, watch: _Watch, alive: Callable[[], None]) -> None:
    publisher.put(encode_message(EndOfStream(rig=DRILL_RIG, demo="drill", frames=frames)))
    watch.wait(lambda: bool(watch.of(EndOfStream, DRILL_RIG)), "the service's end of the good rig's stream", alive)
    watch.wait(lambda: any(m.epoch >= 1 for m in watch.of(Metrics, DRILL_RIG)),
               "the good rig's metrics after its end of stream", alive, timeout_s=10)


def run_drill(stream_s: float, rate_hz: float, *, seed: int, workdir: Path) -> DrillReport:
    started_at = time.perf_counter()
    _check_seconds(stream_s)
    endpoint = free_loopback_endpoint()
    config = ServiceConfig(zenoh=ZenohSettings(listen=[endpoint]))
    payloads, offline = _good_stream(stream_s, rate_hz, seed, config)
    with _serving(config, endpoint, workdir) as (service, alive):
        session = zenoh.open(session_config([ANY_LOOPBACK_PORT], [endpoint]))
        try:
            watch = _Watch(session)
            publisher = session.declare_publisher(frames_key(DRILL_RIG),
                                                  congestion_control=zenoh.CongestionControl.BLOCK)
            watch.wait(lambda: is_matched(publisher), "the service's subscription to the good rig's frames", alive)
            last_frame_number = [0]
            attack = _Attack(endpoint, service.pid, last_frame_number)
            print(f"drill: {DRILL_RIG} streams {stream_s:g} s at {rate_hz:g} Hz in real time; the attack starts at "
                  f"{ATTACK_AT_S:g} s", file=sys.stderr, flush=True)
            start = time.monotonic()
            attack_at = round(ATTACK_AT_S * rate_hz)
            baseline_from = attack_at - round(CPU_WINDOW_S * rate_hz)
            cpu_baseline = 0.0
            for i, payload in enumerate(payloads):
                ahead = start + i / rate_hz - time.monotonic()
                if ahead > 0:
                    time.sleep(ahead)
                publisher.put(payload)
                last_frame_number[0] += 1
                if i == baseline_from:
                    cpu_baseline = cpu_seconds(service.pid)
                if i == attack_at:
                    cpu_baseline = (cpu_seconds(service.pid) - cpu_baseline) / CPU_WINDOW_S
                    attack.start()
                if i % round(10 * rate_hz) == 0 and i:
                    alive()
                    print(f"drill: {i / rate_hz:.0f} s of stream", file=sys.stderr, flush=True)
            attack.join(timeout=START_S)
            if attack.is_alive() or attack.error is not None:
                raise DrillError(f"the attacker did not finish: {attack.error or 'still running'}")
            _end_good_stream(publisher, len(payloads), watch, alive)
            rss_after = rss_bytes(service.pid)
        finally:
            session.close()

    metrics = watch.of(Metrics, DRILL_RIG)[-1]
    jump = watch.of(Metrics, JUMP_RIG)
    events = watch.of(SegmentEvent, DRILL_RIG)
    comparison = compare_events(events, offline, config.segmenter.rate_hz)
    refused = metrics.rejected.time_backwards
    return DrillReport(
        good_rig=DRILL_RIG, stream_s=stream_s, rate_hz=rate_hz, frames=len(payloads),
        frames_accepted=metrics.frames_accepted, good_rejected=metrics.rejected.counts(), good_frames_refused=refused,
        good_refused_s=refused / rate_hz, good_dropped=metrics.dropped, foreign_messages_on_good_keys=watch.foreign(),
        service_refused=metrics.service_refused.counts(), live_rigs_at_end=metrics.live_rigs,
        jump_rig_dropped=jump[-1].dropped if jump else -1, flood_rigs=FLOOD_RIGS, flood_s=attack.flood_s,
        rss_before_bytes=attack.rss_before, rss_after_bytes=rss_after, rss_growth_bytes=rss_after - attack.rss_before,
        big_flood_payloads=attack.big_payloads, big_flood_refused=metrics.service_refused.too_large,
        rss_peak_bytes=max(attack.rss_peak, rss_after),
        cpu_before_attack=cpu_baseline, cpu_after_flood=attack.cpu_after, events=len(events),
        events_offline=len(offline),
        change_points_match_offline=comparison.match, comparison=comparison.detail,
        wall_s=time.perf_counter() - started_at,
    )


FLOODER = """
import json, sys, time
import zenoh
from vmci_services.transport.zenoh_config import ANY_LOOPBACK_PORT, is_matched, session_config
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.wire.frames import encode_frame_values
endpoint, rig, seconds, per_payload, rate_hz = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5])
session = zenoh.open(session_config([ANY_LOOPBACK_PORT], [endpoint]))
publisher = session.declare_publisher(f"vmci/{rig}/frames", congestion_control=zenoh.CongestionControl.BLOCK)
while not is_matched(publisher):
    time.sleep(0.005)
print(json.dumps({"ready": time.monotonic()}), flush=True)
sys.stdin.readline()
number, payloads, start = 1, 0, time.monotonic()
while time.monotonic() - start < seconds:
    frames = []
    for _ in range(per_payload):
        frames.append(encode_frame_values(rig, number, round(number * 1e9 / rate_hz), rate_hz, (HAND_MARKER,),
                                          [float(number % 500), 0.0, 0.0]))
        number += 1
    publisher.put(b"".join(frames))
    payloads += 1
print(json.dumps({"payloads": payloads, "start": start, "end": time.monotonic()}), flush=True)
publisher.undeclare()
session.close()
"""
"""The flooder: a process of its own (its puts would otherwise take the drill's GIL from the good rig's source
and its watcher), with valid credentials for its own rig, sending consecutive frames at a claimed 20 Hz, 64 per
payload, as fast as its session takes them, once it reads a line on stdin."""


JUNK_FLOODER = """
import json, sys, time
import zenoh
from vmci_services.transport.zenoh_config import ANY_LOOPBACK_PORT, is_matched, session_config
endpoint, rig, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
session = zenoh.open(session_config([ANY_LOOPBACK_PORT], [endpoint]))
publisher = session.declare_publisher(f"vmci/{rig}/frames", congestion_control=zenoh.CongestionControl.DROP)
while not is_matched(publisher):
    time.sleep(0.005)
print(json.dumps({"ready": time.monotonic()}), flush=True)
sys.stdin.readline()
payloads, start = 0, time.monotonic()
while time.monotonic() - start < seconds:
    for _ in range(1000):
        publisher.put(b"x")
    payloads += 1000
print(json.dumps({"payloads": payloads, "start": start, "end": time.monotonic()}), flush=True)
publisher.undeclare()
session.close()
"""
"""The junk flooder: a process of its own sending 1-byte payloads on another rig's frames key as fast as its
session takes them, dropped by Zenoh where a link cannot take them at once (as a flooding source would not
wait), once it reads a line on stdin."""


def run_rig_flood(stream_s: float, rate_hz: float, flood_s: float, *, seed: int, workdir: Path) -> RigFloodReport:
    """The good rig streams in real time; from ``ATTACK_AT_S`` on, a rig of the attacker's floods for
    ``flood_s``; the good rig's events are timed from each triggering frame's put to the event's arrival."""
    measured = _flood_beside_good_rig(
        stream_s, rate_hz, flood_s, seed=seed, workdir=workdir, flood_rig=FLOOD_RIG,
        flooder=["-c", FLOODER, str(flood_s), str(FLOOD_FRAMES_PER_PAYLOAD), str(FLOOD_RATE_HZ)])
    del measured["service_refused"]  # the rig flood's report as it always was
    return RigFloodReport(**measured)


def run_junk_flood(stream_s: float, rate_hz: float, flood_s: float, *, seed: int, workdir: Path) -> JunkFloodReport:
    """The good rig streams in real time; from ``ATTACK_AT_S`` on, 1-byte payloads flood another rig's frames key
    for ``flood_s`` (issue 23: 673k a second for 10 s dropped 404 of 2400 good frames)."""
    return JunkFloodReport(**_flood_beside_good_rig(stream_s, rate_hz, flood_s, seed=seed, workdir=workdir,
                                                    flood_rig=JUNK_RIG, flooder=["-c", JUNK_FLOODER, str(flood_s)]))


def _flood_beside_good_rig(stream_s: float, rate_hz: float, flood_s: float, *, seed: int, workdir: Path,
                           flood_rig: str, flooder: list[str]) -> dict[str, Any]:
    """What both floods report: ``flooder`` (a Python command line after the interpreter, given the endpoint
    and ``flood_rig`` first) floods ``flood_rig``'s frames key from ``ATTACK_AT_S`` for ``flood_s``."""
    started_at = time.perf_counter()
    _check_seconds(stream_s, flood_s)
    endpoint = free_loopback_endpoint()
    config = ServiceConfig(zenoh=ZenohSettings(listen=[endpoint]))
    payloads, offline = _good_stream(stream_s, rate_hz, seed, config)
    first_number = decode_frames(payloads[0])[0].frame_number
    put_at: list[float] = []
    with _serving(config, endpoint, workdir) as (service, alive):
        session = zenoh.open(session_config([ANY_LOOPBACK_PORT], [endpoint]))
        flooding = subprocess.Popen([sys.executable, flooder[0], flooder[1], endpoint, flood_rig, *flooder[2:]],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            assert flooding.stdin is not None and flooding.stdout is not None
            watch = _Watch(session, flood_rig)
            publisher = session.declare_publisher(frames_key(DRILL_RIG),
                                                  congestion_control=zenoh.CongestionControl.BLOCK)
            watch.wait(lambda: is_matched(publisher), "the service's subscription to the good rig's frames", alive)
            if not flooding.stdout.readline():
                raise DrillError(f"the flooder exited with code {flooding.wait()} before it was ready")
            print(f"drill: {DRILL_RIG} streams {stream_s:g} s at {rate_hz:g} Hz in real time; {flood_rig} floods for "
                  f"{flood_s:g} s from {ATTACK_AT_S:g} s", file=sys.stderr, flush=True)
            rss_before = rss_bytes(service.pid)
            rss_peak = rss_before
            attack_at = round(ATTACK_AT_S * rate_hz)
            baseline_from = attack_at - round(CPU_WINDOW_S * rate_hz)
            cpu_mark, cpu_baseline = 0.0, 0.0
            flood: dict[str, float] = {}
            cpu_read_at: float | None = None
            """When the reading of the CPU after the flood starts (once the flood's end is known)."""
            cpu_window: tuple[float, float] | None = None
            """(put time, the service's CPU seconds) when that reading started."""
            cpu_after: float | None = None
            start = time.monotonic()
            for i, payload in enumerate(payloads):
                ahead = start + i / rate_hz - time.monotonic()
                if ahead > 0:
                    time.sleep(ahead)
                put_at.append(time.monotonic())
                publisher.put(payload)
                if i == baseline_from:
                    cpu_mark = cpu_seconds(service.pid)
                elif i == attack_at:
                    cpu_baseline = (cpu_seconds(service.pid) - cpu_mark) / CPU_WINDOW_S
                    flooding.stdin.write("go\n")
                    flooding.stdin.flush()
                if attack_at < i and not flood:
                    rss_peak = max(rss_peak, rss_bytes(service.pid)) if i % 6 == 0 else rss_peak
                    if flooding.poll() is not None:
                        flood = json.loads(flooding.stdout.readline() or "{}")
                        if not flood:
                            raise DrillError(f"the flooder exited with code {flooding.returncode} without its report")
                        cpu_read_at = flood["end"] + CPU_AFTER_S
                if cpu_read_at is not None and put_at[-1] >= cpu_read_at:
                    cpu_window, cpu_read_at = (put_at[-1], cpu_seconds(service.pid)), None
                elif cpu_window is not None and cpu_after is None and put_at[-1] >= cpu_window[0] + CPU_WINDOW_S:
                    cpu_after = (cpu_seconds(service.pid) - cpu_window[1]) / (put_at[-1] - cpu_window[0])
                if i % round(10 * rate_hz) == 0 and i:
                    alive()
                    print(f"drill: {i / rate_hz:.0f} s of stream", file=sys.stderr, flush=True)
            if cpu_after is None:
                raise DrillError("the stream ended before the CPU after the flood was read: raise --seconds")
            _end_good_stream(publisher, len(payloads), watch, alive)
            rss_after = rss_bytes(service.pid)
        finally:
            if flooding.poll() is None:
                flooding.kill()
            flooding.wait()
            session.close()

    metrics = watch.of(Metrics, DRILL_RIG)[-1]
    flooded = watch.of(Metrics, flood_rig)
    arrivals = watch.arrivals(SegmentEvent, DRILL_RIG)
    events = [event for event, _ in arrivals]
    latencies = [(put_at[event.trigger_frame_number - first_number], (at - put_at[event.trigger_frame_number
                                                                                  - first_number]) * 1e3)
                 for event, at in arrivals]
    during = [ms for put, ms in latencies if flood["start"] <= put <= flood["end"]]
    summary = percentiles(sorted(during))
    comparison = compare_events(events, offline, config.segmenter.rate_hz)
    last_flood = flooded[-1] if flooded else None
    return dict(
        good_rig=DRILL_RIG, stream_s=stream_s, rate_hz=rate_hz, frames=len(payloads),
        frames_accepted=metrics.frames_accepted, good_dropped=metrics.dropped, flood_rig=flood_rig,
        flood_s=flood["end"] - flood["start"], flood_payloads=int(flood["payloads"]),
        flood_frames_in=last_flood.frames_in if last_flood else 0,
        flood_frames_accepted=last_flood.frames_accepted if last_flood else 0,
        flood_rejected=last_flood.rejected.counts() if last_flood else {},
        flood_queue_dropped=last_flood.queue_dropped if last_flood else 0,
        good_latency_ms_during_flood=[] if not during else [summary.p50 or 0.0, summary.p99 or 0.0,
                                                            summary.max or 0.0],
        good_events_during_flood=len(during),
        good_latency_ms_p99=percentiles(sorted(ms for _, ms in latencies)).p99 or 0.0,
        cpu_before_attack=cpu_baseline, cpu_after_flood=cpu_after, rss_before_bytes=rss_before,
        rss_peak_bytes=max(rss_peak, rss_after), rss_after_bytes=rss_after, events=len(events),
        events_offline=len(offline), change_points_match_offline=comparison.match, comparison=comparison.detail,
        service_refused=metrics.service_refused.counts(), wall_s=time.perf_counter() - started_at,
    )


class _NewSession:
    """A session that joins the service as a bridge that just (re)started would: it connects, sends a short
    stream of its own rig and waits for the service's end of stream back on the rig's segments key."""

    FRAMES = 3

    def __init__(self, endpoint: str, rig: str) -> None:
        self.rig = rig
        self.session = zenoh.open(session_config([ANY_LOOPBACK_PORT], [endpoint]))
        self.ended = threading.Event()
        self._sent = False
        self.session.declare_subscriber(segments_key(rig), self._on_segments)
        self._publisher = self.session.declare_publisher(frames_key(rig),
                                                         congestion_control=zenoh.CongestionControl.BLOCK)

    def _on_segments(self, sample: zenoh.Sample) -> None:
        if isinstance(decode_message(sample.payload.to_bytes()), EndOfStream):
            self.ended.set()

    def send_once_matched(self) -> None:
        """Send the stream as soon as the service's subscription has reached this session (before, it is lost)."""
        if not self._sent and is_matched(self._publisher):
            for number in range(1, self.FRAMES + 1):
                self._publisher.put(encode_frame_values(self.rig, number, number * 2_000_000, 500.0, (HAND_MARKER,),
                                                        [float(number), 0.0, 0.0]))
            self._publisher.put(encode_message(EndOfStream(rig=self.rig, frames=self.FRAMES)))
            self._sent = True


def _joined(endpoint: str, rigs: list[str], alive: Callable[[], None]) -> int:
    """How many new sessions, one per rig, all trying at once, joined within ``JOIN_TIMEOUT_S``."""
    joining: list[_NewSession] = []
    try:
        for rig in rigs:
            joining.append(_NewSession(endpoint, rig))
        deadline = time.monotonic() + JOIN_TIMEOUT_S
        while not all(new.ended.is_set() for new in joining) and time.monotonic() < deadline:
            alive()
            for new in joining:
                new.send_once_matched()
            time.sleep(0.01)
        return sum(new.ended.is_set() for new in joining)
    finally:
        for new in joining:
            new.session.close()


def _open_files_limit(pid: int) -> int:
    """The soft limit of open files of process ``pid`` (``/proc/PID/limits``; -1: unlimited)."""
    for line in Path(f"/proc/{pid}/limits").read_text().splitlines():
        if line.startswith("Max open files"):
            soft = line.split()[3]
            return -1 if soft == "unlimited" else int(soft)
    raise DrillError(f"no open-files limit in /proc/{pid}/limits")


def run_idle_connections_drill(idle: int, sessions: int, *, workdir: Path) -> IdleConnectionsReport:
    """``sessions`` new sessions join ``vmci serve`` (its default limits), then as many again while ``idle``
    plain TCP connections that never send a byte are held open to its listen endpoint (issue 23)."""
    started_at = time.perf_counter()
    if idle < 1 or sessions < 1:
        raise ValueError("--idle-connections and --sessions must be at least 1")
    endpoint = free_loopback_endpoint()
    with _serving(ServiceConfig(zenoh=ZenohSettings(listen=[endpoint])), endpoint, workdir) as (service, alive):
        print(f"drill: {sessions} new sessions join vmci serve, then {sessions} more while {idle} idle connections "
              f"are open", file=sys.stderr, flush=True)
        without_attack = _joined(endpoint, [f"quiet{i}" for i in range(sessions)], alive)
        rss_before = rss_bytes(service.pid)
        # Only this process's: the service keeps the limit it started with, as a deployed one would.
        raise_open_file_limit(idle + 256)
        try:
            with IdleConnections(endpoint, idle) as attack:
                under_attack = _joined(endpoint, [f"attacked{i}" for i in range(sessions)], alive)
                rss_under_attack = rss_bytes(service.pid)
        except OSError as error:  # opening them: this process's own limit of open files, or the service is gone
            raise DrillError(f"cannot open {idle} idle connections: {error}") from None
        if attack.error is not None:
            raise DrillError(f"the idle connections could not all be held open: {attack.error}")
        open_files = _open_files_limit(service.pid)
    return IdleConnectionsReport(
        idle_connections=idle, sessions=sessions, join_timeout_s=JOIN_TIMEOUT_S,
        joined_without_attack=without_attack, joined_under_attack=under_attack,
        idle_connections_reopened=attack.reopened, service_open_files_limit=open_files,
        rss_before_attack_bytes=rss_before, rss_under_attack_bytes=rss_under_attack,
        wall_s=time.perf_counter() - started_at,
    )


ATTACKS: dict[str, str] = {
    "mixed": "every attack of a hostile network on vmci serve at once (default)",
    "rig-flood": "a rig with valid credentials sends vmci serve as many engine steps as it can",
    "junk-flood": "1-byte payloads on another rig's frames key as fast as they go, beside the good rig",
    **{name: f"the live evaluator flooded with {what}" for name, what in EVALUATOR_ATTACKS.items()},
    "view-flood": "vmci view, watched by a WebSocket client, fed fresh rig names, then SIGTERM",
    "hostile-files": "files built to exhaust memory or hang their reader, through the vmci commands",
}
"""Every ``--attack``, by name, and what it does."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--attack", choices=list(ATTACKS), default="mixed", metavar="NAME",
                        help="; ".join(f"{name}: {what}" for name, what in ATTACKS.items()))
    parser.add_argument("--flood-seconds", type=float, default=3.0, metavar="S",
                        help="how long the rig flood or the junk flood lasts (default 3)")
    parser.add_argument("--payloads", type=int, metavar="N",
                        help="with an evaluator attack: the flood's payloads (default: "
                             + ", ".join(f"{name} {count}" for name, count in EVALUATOR_FLOOD_PAYLOADS.items())
                             + f"); with view-flood: the fresh rig names (default {VIEW_FLOOD_RIGS})")
    parser.add_argument("--program-python", metavar="PYTHON", default=sys.executable,
                        help="with an evaluator attack or view-flood: run the attacked program with this interpreter "
                             "(e.g. an older checkout's .venv/bin/python), to measure it as it was")
    parser.add_argument("--seconds", type=float, default=30.0, help="stream time of the good rig (default 30)")
    parser.add_argument("--rate", type=float, default=60.0, metavar="HZ", help="its frame rate (default 60 Hz)")
    parser.add_argument("--seed", type=int, default=0, help="seed of its simulated stream (default 0)")
    parser.add_argument("--idle-connections", type=int, metavar="N",
                        help="instead: hold N idle TCP connections open to the service's endpoint (reopened as it "
                             "drops them) and count the new sessions that can still join")
    parser.add_argument("--sessions", type=int, default=7, metavar="M",
                        help="with --idle-connections: new sessions that try to join, without the attack and under "
                             "it (default 7)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


class _Report(Protocol):
    @property
    def passed(self) -> bool: ...

    @property
    def failed_checks(self) -> list[str]: ...


@runtime_checkable
class _Summarised(Protocol):
    def summary_line(self) -> str: ...


def _run_attack(args: argparse.Namespace, workdir: Path) -> _Report:
    """The report of ``--attack`` (the service's attacks here, the programs' and the files' in their modules)."""
    if args.attack in EVALUATOR_ATTACKS:
        from vmci_services.harness.drill_programs import run_evaluator_flood

        payloads = EVALUATOR_FLOOD_PAYLOADS[args.attack] if args.payloads is None else args.payloads
        return run_evaluator_flood(args.attack, payloads, workdir=workdir, python=args.program_python)
    if args.attack == "view-flood":
        from vmci_services.harness.drill_programs import run_view_flood

        return run_view_flood(VIEW_FLOOD_RIGS if args.payloads is None else args.payloads, workdir=workdir,
                              python=args.program_python)
    if args.attack == "hostile-files":
        from vmci_services.harness.hostile_files import run_hostile_files

        return run_hostile_files(workdir=workdir)
    if args.attack == "junk-flood":
        return run_junk_flood(args.seconds, args.rate, args.flood_seconds, seed=args.seed, workdir=workdir)
    if args.attack == "rig-flood":
        return run_rig_flood(args.seconds, args.rate, args.flood_seconds, seed=args.seed, workdir=workdir)
    return run_drill(args.seconds, args.rate, seed=args.seed, workdir=workdir)


def main(args: argparse.Namespace) -> int:
    try:
        with tempfile.TemporaryDirectory(prefix="vmci-drill-") as workdir:
            if args.idle_connections is not None:
                return _print_idle_connections(
                    run_idle_connections_drill(args.idle_connections, args.sessions, workdir=Path(workdir)), args.json)
            report = _run_attack(args, Path(workdir))
    except ValueError as error:
        print(f"vmci drill: {error}", file=sys.stderr)
        return 2
    except DrillError as error:
        print(f"vmci drill: failed: {error}", file=sys.stderr)
        return 1
    verdict = "passed" if report.passed else "FAILED: " + ", ".join(report.failed_checks)
    if args.json:
        extra = {"cpu_added_by_flood": report.cpu_added_by_flood} if isinstance(report, DrillReport) else {}
        print(json.dumps({**msgspec.to_builtins(report), **extra, "failed_checks": report.failed_checks,
                          "passed": report.passed}, indent=1))
    elif isinstance(report, RigFloodReport):
        during = report.good_latency_ms_during_flood
        print(f"drill: {report.flood_rig} sent {report.flood_payloads} payloads of {FLOOD_FRAMES_PER_PAYLOAD} frames in "
              f"{report.flood_s:.1f} s ({report.flood_frames_accepted} segmented, refused {report.flood_rejected}); "
              f"{report.good_rig}'s events during it: {report.good_events_during_flood}, frame put to event p50/p99/max "
              f"{'/'.join(f'{ms:.1f}' for ms in during) or '-'} ms; CPU {report.cpu_after_flood:.1%} of a core "
              f"{CPU_AFTER_S:g} s after the flood; change points equal offline: {report.change_points_match_offline} "
              f"({report.comparison}); {verdict}")
    elif isinstance(report, DrillReport):
        print(f"drill: {report.foreign_messages_on_good_keys} foreign messages on {report.good_rig}'s keys; "
              f"{report.good_frames_refused} good frames refused after the forged one ({report.good_refused_s:.2f} s); "
              f"service RSS {report.rss_growth_bytes / 2**20:+.1f} MiB (at most "
              f"{(report.rss_peak_bytes - report.rss_before_bytes) / 2**20:+.1f} MiB, {report.big_flood_payloads} "
              f"payloads of {BIG_PAYLOAD_BYTES / 1e6:g} MB among the attack); CPU {report.cpu_after_flood:.1%} of a core "
              f"{CPU_AFTER_S:g} s after the flood ({report.cpu_before_attack:.1%} before the attack); change points "
              f"equal offline: {report.change_points_match_offline} ({report.comparison}); {verdict}")
    elif isinstance(report, _Summarised):
        print(f"drill: {args.attack}: {report.summary_line()}; {verdict}")
    return 0 if report.passed else 1


def _print_idle_connections(report: IdleConnectionsReport, as_json: bool) -> int:
    if as_json:
        print(json.dumps({**msgspec.to_builtins(report), "passed": report.passed}, indent=1))
    else:
        print(f"drill: {report.joined_without_attack} of {report.sessions} new sessions joined without the attack, "
              f"{report.joined_under_attack} of {report.sessions} with {report.idle_connections} idle connections "
              f"open (the service dropped {report.idle_connections_reopened} of them, each reopened); "
              f"{'passed' if report.passed else 'FAILED'}")
    return 0 if report.passed else 1
