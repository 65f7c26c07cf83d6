"""``vmci drill --attack evaluator-*`` and ``--attack view-flood``: the programs beside the service, flooded.

The live evaluator (``vmci evaluate --live``, a process of its own) scores a good rig's labelled stream, is
flooded as issue 23 flooded it (junk on a fresh rig name each time; events of a new run and epoch each; frames
claiming no rate), and scores the good rig's next stream; its RSS and CPU come from ``/proc``, its drop counts
from the reports it publishes and the summary it prints at its exit (SIGTERM).

``vmci view`` (a process of its own) is watched by a WebSocket client while fresh rig names flood it, then
sent SIGTERM: the channels and the advertisement bytes its client got, its RSS, and how it exited.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import numpy as np
import zenoh

from vmci_services.harness.drill import CPU_AFTER_S, CPU_WINDOW_S, START_S, DrillError, cpu_seconds, wait_for
from vmci_services.transport.zenoh_config import free_loopback_endpoint, is_matched, session_config
from vmci_stream.bench.drill import (
    EVALUATOR_ATTACKS,
    FLOOD_FRAMES_PER_PAYLOAD,
    FLOOD_RIG,
    GOOD_EVENTS,
    EvaluatorFloodReport,
    ViewFloodReport,
)
from vmci_stream.bench.soak import rss_bytes
from vmci_stream.events import ChangePoint
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.wire.frames import encode_frame_values
from vmci_stream.wire.keys import frames_key, key_for, segments_key
from vmci_stream.wire.messages import (
    EndOfStream,
    EvaluationReport,
    Labels,
    LabelSegmentModel,
    SegmentEvent,
    decode_message,
    encode_message,
)
from vmci_stream.wire.rejections import PayloadError

GOOD_RIG = "good"
GOOD_FRAMES = 500
"""The good rig's stream: 1 s of 500 Hz frames, 25 a payload, with ``GOOD_EVENTS`` final events."""
JUNK = b"\xff" * 8
REPORT_WAIT_S = 60.0
"""How long a report may take to come after its stream's end (the evaluator catching up on what the flood left)."""


class _Peak(threading.Thread):
    """The largest RSS of process ``pid``, sampled every 20 ms until :meth:`stop`."""

    def __init__(self, pid: int) -> None:
        super().__init__(name="rss-peak", daemon=True)
        self.pid = pid
        self.peak = rss_bytes(pid)
        self._done = threading.Event()

    def run(self) -> None:
        while not self._done.wait(0.02):
            try:
                self.peak = max(self.peak, rss_bytes(self.pid))
            except (OSError, ValueError):  # exited: the caller finds out
                return

    def stop(self) -> int:
        self._done.set()
        self.join(timeout=5)
        return self.peak


class _Reports:
    """Every evaluation report on ``vmci/*/report`` (Zenoh threads)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.reports: list[EvaluationReport] = []
        self._lock = threading.Lock()
        self._subscriber = session.declare_subscriber(key_for("*", "report"), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            message = decode_message(sample.payload.to_bytes())
        except PayloadError:
            return
        if isinstance(message, EvaluationReport):
            with self._lock:
                self.reports.append(message)

    def of(self, rig: str, demo: str | None = None) -> EvaluationReport | None:
        with self._lock:
            return next((r for r in self.reports if r.rig == rig and (demo is None or r.demo == demo)), None)


def _event(rig: str, sequence: int, *, run_id: int, epoch: int, sample_index: int) -> SegmentEvent:
    point = ChangePoint(status="final", sample_index=sample_index, time_s=sample_index / 20, segment_start_index=0,
                        segment_start_s=0.0, centre=2, posterior=0.9, emitted_at_s=sample_index / 20 + 0.3)
    return SegmentEvent.from_change_point(point, rig=rig, sequence=sequence, epoch=epoch, run_id=run_id,
                                          sample_rate_hz=20.0, trigger_frame_number=1, processing_latency_ms=0.1)


def _good_stream(session: zenoh.Session, epoch: int) -> str:
    """One labelled stream of the good rig, as a replayer and a segmenter publish it; its demonstration's name."""
    demo = f"{GOOD_RIG}{epoch}"
    put = lambda key, payload: session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)  # noqa: E731
    put(key_for(GOOD_RIG, "labels"), encode_message(Labels(
        rig=GOOD_RIG, demo=demo, rate_hz=500.0, first_frame=1,
        segments=[LabelSegmentModel(start_frame=1 + 75 * k, end_frame=75 * (k + 1), label="reach") for k in range(6)])))
    for start in range(0, GOOD_FRAMES, 25):
        put(frames_key(GOOD_RIG), b"".join(encode_frame_values(
            GOOD_RIG, 1 + k, k * 2_000_000, 500.0, (HAND_MARKER,), [float(k), 0.0, 0.0]) for k in range(start, start + 25)))
    put(frames_key(GOOD_RIG), encode_message(EndOfStream(rig=GOOD_RIG, demo=demo, frames=GOOD_FRAMES)))
    for k in range(GOOD_EVENTS):
        put(segments_key(GOOD_RIG), encode_message(_event(GOOD_RIG, epoch * GOOD_EVENTS + k, run_id=1, epoch=epoch,
                                                          sample_index=3 * (k + 1))))
    put(segments_key(GOOD_RIG), encode_message(EndOfStream(rig=GOOD_RIG, demo=demo, frames=GOOD_FRAMES, run_id=1,
                                                           epoch=epoch, sequence=(epoch + 1) * GOOD_EVENTS)))
    return demo


def _zero_rate_payloads(count: int) -> Iterator[bytes]:
    """``count`` payloads of 64 consecutive frames claiming ``rate_hz=0``, 2 ms apart, made 1024 at a time (numpy
    patches a template's number and time: the project's encoder per frame would make the sender, not the
    evaluator, the bottleneck)."""
    template = np.frombuffer(encode_frame_values(FLOOD_RIG, 0, 0, 0.0, (HAND_MARKER,), [1.0, 2.0, 3.0]), np.uint8)
    for first in range(0, count, 1024):
        payloads = min(1024, count - first)
        numbers = np.arange(first * FLOOD_FRAMES_PER_PAYLOAD + 1, (first + payloads) * FLOOD_FRAMES_PER_PAYLOAD + 1,
                            dtype="<u4")
        frames = np.tile(template, (len(numbers), 1))
        frames[:, 4:12] = (numbers.astype("<i8") * 2_000_000).view(np.uint8).reshape(-1, 8)
        frames[:, 12:16] = numbers.view(np.uint8).reshape(-1, 4)
        yield from (row.tobytes() for row in frames.reshape(payloads, -1))


def _flood(session: zenoh.Session, attack: str, payloads: int) -> tuple[int, float]:
    """The attack's payloads as fast as the session takes them, then the end of the flooding rig's stream
    (forged: its last stream; zero rate: the source's and the segmenter's); (frames sent, seconds)."""
    frames = 0
    if attack == "evaluator-zero-rate":
        frames = payloads * FLOOD_FRAMES_PER_PAYLOAD
        publisher = session.declare_publisher(frames_key(FLOOD_RIG), congestion_control=zenoh.CongestionControl.BLOCK)
        started = time.perf_counter()
        for payload in _zero_rate_payloads(payloads):
            publisher.put(payload)
        took = time.perf_counter() - started
        publisher.put(encode_message(EndOfStream(rig=FLOOD_RIG, demo="flood", frames=frames)))
        publisher.undeclare()
        session.put(segments_key(FLOOD_RIG), encode_message(EndOfStream(rig=FLOOD_RIG, demo="flood", frames=frames,
                                                                         run_id=1)))
        return frames, took
    started = time.perf_counter()
    if attack == "evaluator-junk-rigs":
        for number in range(payloads):  # each must arrive: the evaluator's counts are checked against them
            session.put(frames_key(f"junk{number}"), JUNK, congestion_control=zenoh.CongestionControl.BLOCK)
        return 0, time.perf_counter() - started
    publisher = session.declare_publisher(segments_key(FLOOD_RIG), congestion_control=zenoh.CongestionControl.BLOCK)
    for number in range(payloads):
        publisher.put(encode_message(_event(FLOOD_RIG, number, run_id=number + 1, epoch=number, sample_index=3)))
    took = time.perf_counter() - started
    publisher.put(encode_message(EndOfStream(rig=FLOOD_RIG, demo="flood", frames=0, run_id=payloads,
                                             epoch=payloads - 1, sequence=payloads)))
    publisher.undeclare()
    return 0, took


def run_evaluator_flood(attack: str, payloads: int, *, workdir: Path, python: str = sys.executable
                        ) -> EvaluatorFloodReport:
    """``vmci evaluate --live`` (run by ``python``) scores a good rig's stream, is flooded with ``payloads`` of
    ``attack`` (:data:`~vmci_stream.bench.drill.EVALUATOR_ATTACKS`), then scores the good rig's next stream."""
    started_at = time.perf_counter()
    if attack not in EVALUATOR_ATTACKS:
        raise ValueError(f"no evaluator attack {attack!r}: one of {', '.join(EVALUATOR_ATTACKS)}")
    if payloads < 1:
        raise ValueError("--payloads must be at least 1")
    endpoint = free_loopback_endpoint()
    session = zenoh.open(session_config([endpoint], []))
    log_path, out_path = workdir / "evaluator.log", workdir / "evaluator.json"
    with log_path.open("wb") as log, out_path.open("wb") as out:
        evaluator = subprocess.Popen([python, "-m", "vmci_services.cli", "evaluate", "--live", "--connect",
                                      endpoint, "--output", str(workdir / "evaluation")], stdout=out, stderr=log,
                                     cwd=workdir)  # not a checkout's root, whose library would shadow another's

    def alive() -> None:
        if evaluator.poll() is not None:
            tail = " | ".join(log_path.read_text(errors="replace").strip().splitlines()[-5:])
            raise DrillError(f"the evaluator exited with code {evaluator.returncode}: {tail}")

    peak: _Peak | None = None
    try:
        reports = _Reports(session)
        probe = session.declare_publisher(segments_key("probe"))
        wait_for(lambda: is_matched(probe), "the evaluator's subscriptions", alive, START_S)
        probe.undeclare()
        print(f"drill: the evaluator scores {GOOD_RIG}'s stream; then {payloads} payloads of "
              f"{EVALUATOR_ATTACKS[attack]}", file=sys.stderr, flush=True)
        warm = _good_stream(session, 0)
        wait_for(lambda: reports.of(GOOD_RIG, warm) is not None, "the good rig's first report", alive, REPORT_WAIT_S)
        rss_before = rss_bytes(evaluator.pid)
        peak = _Peak(evaluator.pid)
        peak.start()
        flood_started = time.monotonic()
        frames, flood_s = _flood(session, attack, payloads)
        flood_end = flood_started + flood_s
        time.sleep(max(0.0, flood_end + CPU_AFTER_S - time.monotonic()))
        before = cpu_seconds(evaluator.pid)
        time.sleep(CPU_WINDOW_S)
        cpu_after = (cpu_seconds(evaluator.pid) - before) / CPU_WINDOW_S
        alive()
        after = _good_stream(session, 1)
        wait_for(lambda: reports.of(GOOD_RIG, after) is not None, "the good rig's report after the flood", alive,
              REPORT_WAIT_S)
        if attack != "evaluator-junk-rigs":
            wait_for(lambda: reports.of(FLOOD_RIG) is not None, "the report of the flooding rig's stream", alive,
                  REPORT_WAIT_S)
        rss_after = rss_bytes(evaluator.pid)
        rss_peak = max(peak.stop(), rss_after)
        evaluator.send_signal(signal.SIGTERM)
        try:
            exit_code = evaluator.wait(timeout=START_S)
        except subprocess.TimeoutExpired:
            raise DrillError(f"the evaluator did not exit within {START_S:g} s of SIGTERM") from None
    finally:
        if peak is not None:
            peak.stop()
        if evaluator.poll() is None:
            evaluator.kill()
            evaluator.wait()
        session.close()
    good = reports.of(GOOD_RIG, after)
    flooded = reports.of(FLOOD_RIG)
    try:
        summary = json.loads(out_path.read_text())["summary"]
    except (ValueError, KeyError, TypeError):
        raise DrillError(f"the evaluator printed no summary at its exit (code {exit_code})") from None
    dropped = summary.get("dropped", {})  # an evaluator that counts nothing (before issue 23) says nothing
    return EvaluatorFloodReport(
        attack=attack, what=EVALUATOR_ATTACKS[attack], payloads=payloads, frames=frames, flood_s=flood_s,
        rss_before_bytes=rss_before, rss_peak_bytes=rss_peak, rss_after_bytes=rss_after, cpu_after_flood=cpu_after,
        good_scored_after_flood=good is not None and good.events == GOOD_EVENTS,
        good_events=0 if good is None else good.events,
        flood_report_dropped={} if flooded is None else msgspec.structs.asdict(flooded.dropped),
        dropped=dropped, exit_code=exit_code, wall_s=time.perf_counter() - started_at)


def _two_frames(rig: str, first: int = 0) -> bytes:
    return b"".join(encode_frame_values(rig, k, k * 2_000_000, 500.0, (HAND_MARKER,), [float(k), 0.0, 0.0])
                    for k in (first, first + 1))


def run_view_flood(rigs: int, *, workdir: Path, python: str = sys.executable) -> ViewFloodReport:
    """``vmci view`` (run by ``python``) shows a good rig to a WebSocket client, gets ``rigs`` fresh rig names as
    fast as they go, shows the good rig's next frame, and is sent SIGTERM."""
    started_at = time.perf_counter()
    if rigs < 1:
        raise ValueError("--payloads must be at least 1")
    try:
        from vmci_services.harness.foxglove_client import FoxgloveWatcher
        from vmci_services.programs.view import MAX_RIGS, channel_specs, topic
        from vmci_stream.io.foxglove_channels import available
    except ImportError as error:
        raise DrillError(f"the view flood needs the test extra (websockets): {error}") from None
    if not available():
        raise DrillError("the view flood needs the foxglove extra: pip install 'vmci-stream[foxglove]'")
    endpoint = free_loopback_endpoint()
    session = zenoh.open(session_config([endpoint], []))
    port = int(free_loopback_endpoint().rsplit(":", 1)[1])  # once the session holds its own: never the same
    log_path = workdir / "view.log"
    with log_path.open("wb") as log:
        view = subprocess.Popen([python, "-m", "vmci_services.cli", "view", "--port", str(port), "--connect",
                                 endpoint], stdout=subprocess.PIPE, stderr=log, text=True, cwd=workdir)

    def alive() -> None:
        if view.poll() is not None:
            tail = " | ".join(log_path.read_text(errors="replace").strip().splitlines()[-5:])
            raise DrillError(f"vmci view exited with code {view.returncode}: {tail}")

    hand_speed = topic("hand_speed")
    client = FoxgloveWatcher(f"ws://127.0.0.1:{port}")
    peak: _Peak | None = None
    try:
        assert view.stdout is not None
        if "ws://" not in view.stdout.readline():
            alive()
            raise DrillError("vmci view did not say where it serves")
        client.start(START_S)
        probe = session.declare_publisher(frames_key("probe"))
        wait_for(lambda: is_matched(probe), "the view's subscriptions", alive, START_S)
        probe.undeclare()
        put = lambda key, payload: session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)  # noqa: E731
        sent = [0]

        def good_shown() -> bool:
            """Whether the good rig's latest frames reached the client; if not, its next ones are sent (the
            protocol acknowledges no subscription: what comes before the client's is not shown to it)."""
            if client.counts()[(hand_speed, GOOD_RIG)] >= shown_before[0] + 1:
                return True
            put(frames_key(GOOD_RIG), _two_frames(GOOD_RIG, sent[0]))
            sent[0] += 2
            time.sleep(0.1)
            return False

        shown_before = [0]
        wait_for(good_shown, "the good rig at the client", alive, START_S)
        print(f"drill: vmci view shows {GOOD_RIG}; now {rigs} fresh rig names", file=sys.stderr, flush=True)
        rss_before = rss_bytes(view.pid)
        peak = _Peak(view.pid)
        peak.start()
        flood_started = time.perf_counter()
        for number in range(rigs):
            put(frames_key(f"fresh{number}"), _two_frames(f"fresh{number}"))
        flood_s = time.perf_counter() - flood_started
        shown_before[0] = client.counts()[(hand_speed, GOOD_RIG)]
        good_after = True
        try:
            wait_for(good_shown, "the good rig after the flood", alive, 30.0)
        except DrillError:
            good_after = False
        rss_at_sigterm = rss_bytes(view.pid)
        rss_peak = max(peak.stop(), rss_at_sigterm)
        signalled = time.perf_counter()
        view.send_signal(signal.SIGTERM)
        try:
            exit_code = view.wait(timeout=60)
        except subprocess.TimeoutExpired:
            view.kill()
            exit_code = view.wait()
        exit_s = time.perf_counter() - signalled
    finally:
        if peak is not None:
            peak.stop()
        client.close()
        if view.poll() is None:
            view.kill()
            view.wait()
        session.close()
    counts = client.counts()
    return ViewFloodReport(
        rigs_sent=rigs, flood_s=flood_s, max_rigs=MAX_RIGS, rigs_shown=len(client.rigs(hand_speed)),
        good_rig_shown_after_flood=good_after, channels_advertised=client.advertised_channels,
        channels=len(channel_specs()), advertisements=client.advertisements,
        advertisement_bytes=client.advertisement_bytes,
        messages_received=sum(count for (_, rig), count in counts.items() if rig is None),
        rss_before_bytes=rss_before, rss_peak_bytes=rss_peak, rss_at_sigterm_bytes=rss_at_sigterm,
        exit_code=exit_code, exit_s=exit_s, traceback="Traceback" in log_path.read_text(errors="replace"),
        wall_s=time.perf_counter() - started_at)
