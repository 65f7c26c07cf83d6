"""``vmci soak --hours H``: hours of accelerated stream through the real service path, memory and events checked.

Three processes on loopback Zenoh, multicast scouting off: this one is the
replayer (the stream of :mod:`vmci_stream.bench.soak`), ``vmci serve`` the
segmenter, ``vmci record`` the recorder of what the segmenter publishes
(segments and metrics, into MCAP). Flow control: the replayer stays at most
``--lead`` frames ahead of what the segmenter's metrics say it has taken in,
and the lead is below the segmenter's queue capacity, so its queue cannot
overflow: the stream runs as fast as the segmenter keeps up, without drops.
After the first stream-hour and at the end the replayer lets the queue run
dry and reads the segmenter's RSS (``/proc``) and state memory (its metrics).
At the end the recorded events must equal the offline path's on the same
frames, with no sequence number missing. Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

import msgspec
import zenoh

from vmci_services.transport import encodings
from vmci_services.transport.zenoh_config import (
    ANY_LOOPBACK_PORT,
    free_loopback_endpoint,
    is_matched,
    session_config,
    wait_listening,
)
from vmci_stream.bench.soak import (
    DEFAULT_HOURS,
    DEFAULT_RATE_HZ,
    OCCLUSION_PROBABILITY,
    SOAK_RIG,
    OfflineReference,
    SoakReport,
    compare_events,
    rss_bytes,
    soak_chunks,
    soak_simulation,
)
from vmci_stream.bench.takes import DEFAULT_MAX_S, DEFAULT_MIN_S, DEFAULT_TAKES, Stall, StalledConsumer, TakesReport
from vmci_stream.errors import InputError
from vmci_stream.evaluation.event_sequence import EventSequence
from vmci_stream.io.recording import recording_parts
from vmci_stream.io.recording.reader import iter_recording
from vmci_stream.service.config import ServiceConfig, ZenohSettings
from vmci_stream.wire.frames import FrameBatcher, frames_per_message
from vmci_stream.wire.keys import frames_key, metrics_key, segments_key
from vmci_stream.wire.messages import EndOfStream, Metrics, SegmentEvent, StreamStarted, decode_message, encode_message
from vmci_stream.wire.rejections import PayloadError

DEFAULT_SPEED = 20.0
"""The takes soak's sources run this many times real time: a lab day of takes in well under an hour."""
METRICS_INTERVAL_S = 0.1
"""The replayer's view of the segmenter's progress is at most this old."""
DEFAULT_LEAD = 1024
"""Frames in flight: a quarter of the service's default Zenoh ring, enough for several metrics intervals of work."""
PROGRESS_INTERVAL_S = 10.0
STALL_S = 60.0
"""No progress of the segmenter for this long (wall) fails the soak instead of hanging it."""
START_S = 60.0


class SoakError(RuntimeError):
    """The soak could not run to its end (a process died or stalled); the message says which."""


class _MetricsWatch:
    """The segmenter's latest metrics for the soak rig (Zenoh callback thread -> the replayer's thread)."""

    def __init__(self, rig: str) -> None:
        self.rig = rig
        self.latest: Metrics | None = None
        self._changed = threading.Condition()

    def callback(self, sample: zenoh.Sample) -> None:
        try:
            message = decode_message(sample.payload.to_bytes())
        except PayloadError:
            return
        if isinstance(message, Metrics) and message.rig == self.rig:
            with self._changed:
                self.latest = message
                self._changed.notify_all()

    @property
    def frames_in(self) -> int:
        latest = self.latest
        return 0 if latest is None else latest.frames_in

    def wait(self, condition: Callable[[Metrics], bool], what: str, alive: Callable[[], None]) -> Metrics:
        """The first metrics that satisfy ``condition``; SoakError after ``STALL_S`` without them."""
        deadline = time.monotonic() + STALL_S
        with self._changed:
            while self.latest is None or not condition(self.latest):
                alive()
                left = deadline - time.monotonic()
                if left <= 0:
                    raise SoakError(f"the segmenter did not get to {what} within {STALL_S:g} s "
                                    f"(last metrics: {self.latest.frames_in if self.latest else 0} frames in)")
                self._changed.wait(min(left, 1.0))
            return self.latest


class Processes:
    """The segmenter and recorder child processes, their logs in the work directory."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.started: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        with (self.workdir / f"{name}.log").open("wb") as log:
            process = subprocess.Popen([sys.executable, "-m", "vmci_services.cli", *argv], stdout=log,
                                       stderr=subprocess.STDOUT)
        self.started[name] = process
        return process

    def start_segmenter(self, config_path: Path, endpoint: str) -> subprocess.Popen[bytes]:
        """``vmci serve --config config_path``, once it listens on ``endpoint``."""
        segmenter = self.start("segmenter", ["serve", "--config", str(config_path)])
        try:
            wait_listening(endpoint, START_S, check=self.check_alive)
        except TimeoutError:
            raise SoakError(f"the segmenter did not listen on {endpoint} within {START_S:g} s") from None
        return segmenter

    def check_alive(self, names: tuple[str, ...] = ("segmenter",)) -> None:
        """SoakError when one of ``names`` has exited (the recorder exits by itself, once the stream has ended)."""
        for name in names:
            process = self.started[name]
            if process.poll() is not None:
                raise SoakError(f"the {name} exited with code {process.returncode}: {self.log_tail(name)}")

    def log_tail(self, name: str) -> str:
        lines = (self.workdir / f"{name}.log").read_text(errors="replace").strip().splitlines()
        return " | ".join(lines[-5:]) or "(no output)"

    def stop(self) -> None:
        for process in self.started.values():
            if process.poll() is None:
                process.terminate()
        for process in self.started.values():
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def wait_matched(publisher: zenoh.Publisher, processes: Processes, what: str) -> None:
    deadline = time.monotonic() + START_S
    while not is_matched(publisher):
        processes.check_alive(tuple(processes.started))
        if time.monotonic() > deadline:
            raise SoakError(f"no {what} subscribed within {START_S:g} s")
        time.sleep(0.01)


def run_soak(hours: float, rate_hz: float, *, seed: int, lead: int, checkpoint_hours: float, workdir: Path,
             progress: TextIO) -> SoakReport:
    started_at = time.perf_counter()
    simulation = soak_simulation(hours, rate_hz)
    endpoint = free_loopback_endpoint()
    rig = SOAK_RIG
    # Hours of stream in less wall time: the soak's rig runs ahead of the wall clock on purpose.
    config = ServiceConfig(rigs=[rig], metrics_interval_s=METRICS_INTERVAL_S, unpaced_rigs=[rig],
                           zenoh=ZenohSettings(listen=[endpoint]))
    if not 0 < lead <= config.queue_capacity // 2:
        raise InputError(f"--lead must be 1..{config.queue_capacity // 2} (half the segmenter's queue), got {lead}")
    config_path = workdir / "serve.json"
    config_path.write_text(json.dumps(msgspec.to_builtins(config), indent=1), encoding="utf-8")
    recording_path = workdir / "soak.mcap"
    checkpoint_frames = max(1, round(min(checkpoint_hours, hours / 2) * 3600.0 * rate_hz))
    reference = OfflineReference(config.segmenter, rate_hz)

    processes = Processes(workdir)
    session: zenoh.Session | None = None
    try:
        segmenter = processes.start_segmenter(config_path, endpoint)
        recorder = processes.start("recorder", ["record", "-o", str(recording_path), "--rig", rig,
                                                "--channel", "segments", "--channel", "metrics", "--ends", "1",
                                                "--connect", endpoint])
        session = zenoh.open(session_config([ANY_LOOPBACK_PORT], [endpoint]))
        watch = _MetricsWatch(rig)
        subscriber = session.declare_subscriber(metrics_key(rig), watch.callback)
        frames = session.declare_publisher(frames_key(rig), congestion_control=zenoh.CongestionControl.BLOCK)
        # Declared only to learn when the recorder's subscription has reached us; nothing is put on it.
        recorder_probe = session.declare_publisher(segments_key(rig))
        wait_matched(frames, processes, "segmenter")
        wait_matched(recorder_probe, processes, "recorder")
        recorder_probe.undeclare()

        def drained(what: str) -> tuple[int, int]:
            """(RSS, state bytes) of the segmenter once it has taken in every frame published so far."""
            metrics = watch.wait(lambda m: m.frames_in >= published and m.queue_depth == 0, what,
                                 processes.check_alive)
            return rss_bytes(segmenter.pid), metrics.state_bytes

        published = 0
        first: tuple[int, int] | None = None
        resume = lead // 2  # waiting for half the lead to drain amortises the wake-ups
        stream_start = time.perf_counter()
        next_progress = stream_start + PROGRESS_INTERVAL_S
        # As a live source sends them: several frames per message (the hold is the source's, not the soak's).
        batcher = FrameBatcher(frames_per_message(rate_hz))

        def send(payload: bytes | None) -> None:
            if payload is not None:
                frames.put(payload, encoding=encodings.FRAME)

        for chunk in soak_chunks(simulation, seed, rig):
            reference.push(chunk)
            for payload in chunk.payloads:
                if published - watch.frames_in >= lead:
                    send(batcher.flush())  # what is waited for must be out
                    def caught_up(metrics: Metrics, target: int = published - resume) -> bool:
                        return metrics.frames_in >= target

                    watch.wait(caught_up, f"frame {published - resume}", processes.check_alive)
                send(batcher.add(payload))
                published += 1
                if published == checkpoint_frames:
                    send(batcher.flush())
                    first = drained(f"frame {published} (the checkpoint)")
            now = time.perf_counter()
            if now >= next_progress:
                next_progress = now + PROGRESS_INTERVAL_S
                _progress(progress, published, rate_hz, hours, now - stream_start, watch.latest)
        send(batcher.end_stream())
        end = drained(f"frame {published} (the end)")
        assert first is not None  # the checkpoint lies at or before half the stream
        frames.put(encode_message(EndOfStream(rig=rig, demo="soak", frames=published)), encoding=encodings.JSON)
        offline = reference.finish()
        final = watch.wait(lambda m: m.epoch >= 1, "the end of the stream", processes.check_alive)
        try:
            recorder.wait(timeout=STALL_S)
        except subprocess.TimeoutExpired:
            raise SoakError(f"the recorder did not see the end of the stream within {STALL_S:g} s: "
                            f"{processes.log_tail('recorder')}") from None
        if recorder.returncode != 0:
            raise SoakError(f"the recorder exited with code {recorder.returncode}: {processes.log_tail('recorder')}")
        _progress(progress, published, rate_hz, hours, time.perf_counter() - stream_start, final)
        subscriber.undeclare()
        frames.undeclare()
    finally:
        processes.stop()
        if session is not None:
            session.close()

    sequence = EventSequence()
    events: list[SegmentEvent] = []
    # The recorder's parts (vmci record splits its recording), in turn: every event is in exactly one.
    for item in iter_recording(recording_parts(recording_path), topics=[segments_key(rig)]):
        message = item.message
        if isinstance(message, (SegmentEvent, StreamStarted, EndOfStream)):
            sequence.observe(message)
        if isinstance(message, SegmentEvent):
            events.append(message)
    comparison = compare_events(events, offline, config.segmenter.rate_hz)
    wall_s = time.perf_counter() - started_at
    return SoakReport(
        stream_hours=hours, rate_hz=rate_hz, segmentation_rate_hz=config.segmenter.rate_hz,
        source=f"vmci_stream.sim.simulate, seed {seed}, occlusion probability {OCCLUSION_PROBABILITY:g} per movement",
        frames=published, frames_segmented=final.frames_accepted, events=len(events),
        events_published=final.events_published, events_offline=len(offline),
        events_lost=max(sequence.missing, final.events_published - len(events)), dropped=final.dropped,
        rejected=final.rejected.counts(), checkpoint_hours=checkpoint_frames / rate_hz / 3600.0,
        rss_bytes_first_hour=first[0], rss_bytes_end=end[0], rss_growth=end[0] / first[0] - 1.0,
        state_bytes_first_hour=first[1], state_bytes_end=end[1], events_match_offline=comparison.match,
        comparison=comparison.detail, wall_s=wall_s, stream_speedup=hours * 3600.0 / wall_s,
    )


def _progress(out: TextIO, published: int, rate_hz: float, hours: float, wall_s: float,
              metrics: Metrics | None) -> None:
    stream_h = published / rate_hz / 3600.0
    extra = "" if metrics is None else (f", {metrics.events_published} events, {metrics.dropped} dropped, "
                                        f"state {metrics.state_bytes / 1e3:.0f} kB")
    print(f"soak: {stream_h:.2f} of {hours:g} stream hours at {rate_hz:g} Hz, {published} frames in {wall_s:.0f} s "
          f"({published / max(wall_s, 1e-9):.0f} frames/s){extra}", file=out, flush=True)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--hours", type=float, default=DEFAULT_HOURS,
                        help=f"stream time to run, hours (default {DEFAULT_HOURS:g})")
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, metavar="HZ",
                        help=f"source frame rate (default {DEFAULT_RATE_HZ:g} Hz, like the QTM recordings)")
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the report as JSON")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated stream (default 0)")
    parser.add_argument("--lead", type=int, default=DEFAULT_LEAD, metavar="FRAMES",
                        help=f"most frames published ahead of the segmenter (default {DEFAULT_LEAD})")
    parser.add_argument("--checkpoint-hours", type=float, default=1.0, metavar="H",
                        help="stream time of the first memory measurement (default 1; at most half the stream)")
    takes = parser.add_argument_group("a lab day of short takes (--takes N; vmci record and vmci view attached)")
    takes.add_argument("--takes", type=int, metavar="N",
                       help=f"run N short takes instead of one long stream (a lab day: {DEFAULT_TAKES})")
    takes.add_argument("--take-seconds", type=float, nargs=2, default=(DEFAULT_MIN_S, DEFAULT_MAX_S),
                       metavar=("MIN", "MAX"), help=f"stream time of a take, drawn between MIN and MAX "
                                                    f"(default {DEFAULT_MIN_S:g} {DEFAULT_MAX_S:g})")
    takes.add_argument("--speed", type=float, default=DEFAULT_SPEED,
                       help=f"the sources' pace, times real time (default {DEFAULT_SPEED:g}; 0: as fast as they can)")
    takes.add_argument("--stall-recorder", type=float, metavar="S",
                       help="stop the recorder's process (SIGSTOP) for S seconds from the middle take on")
    takes.add_argument("--stall-view", type=float, metavar="S",
                       help="the WebSocket client stops reading for S seconds from the middle take on")
    parser.add_argument("--keep", type=Path, metavar="DIR",
                        help="keep the segmenter's config, both logs and the recording in DIR (default: a temporary "
                             "directory, removed)")


def main(args: argparse.Namespace) -> int:
    if args.takes is not None:
        return _main_takes(args)
    if not args.hours > 0 or not args.checkpoint_hours > 0:
        print("vmci soak: --hours and --checkpoint-hours must be positive", file=sys.stderr)
        return 2
    try:
        if args.keep is not None:
            args.keep.mkdir(parents=True, exist_ok=True)
            report = _run(args, args.keep)
        else:
            with tempfile.TemporaryDirectory(prefix="vmci-soak-") as workdir:
                report = _run(args, Path(workdir))
    except (InputError, ValueError) as error:
        print(f"vmci soak: {error}", file=sys.stderr)
        return 2
    except SoakError as error:
        print(f"vmci soak: failed: {error}", file=sys.stderr)
        return 1
    print(f"soak: {report.stream_hours:g} h of stream at {report.rate_hz:g} Hz (segmented at "
          f"{report.segmentation_rate_hz:g} Hz) in {report.wall_s:.0f} s wall ({report.stream_speedup:.0f}x)")
    print(f"  frames {report.frames} published, {report.frames_segmented} segmented, {report.dropped} dropped, "
          f"rejected {report.rejected or 0}")
    print(f"  events {report.events} recorded, {report.events_published} published, {report.events_lost} lost; "
          f"offline path: {report.events_offline}; identical: {report.events_match_offline} ({report.comparison})")
    print(f"  segmenter RSS {report.rss_bytes_first_hour / 2**20:.1f} MiB after {report.checkpoint_hours:g} h, "
          f"{report.rss_bytes_end / 2**20:.1f} MiB at the end ({report.rss_growth:+.1%}); state "
          f"{report.state_bytes_first_hour} B -> {report.state_bytes_end} B")
    print(f"  {'passed' if report.passed else 'FAILED'}")
    if args.json is not None:
        args.json.write_text(json.dumps(report.as_json(), indent=1) + "\n", encoding="utf-8")
    return 0 if report.passed else 1


def _run(args: argparse.Namespace, workdir: Path) -> SoakReport:
    return run_soak(args.hours, args.rate, seed=args.seed, lead=args.lead, checkpoint_hours=args.checkpoint_hours,
                    workdir=workdir, progress=sys.stderr)


def _main_takes(args: argparse.Namespace) -> int:
    from vmci_services.harness.takes_soak import print_report, run_takes

    if args.speed < 0:
        print(f"vmci soak: --speed must be 0 or more, got {args.speed:g}", file=sys.stderr)
        return 2

    asked: tuple[tuple[StalledConsumer, float], ...] = (("recorder", args.stall_recorder),
                                                         ("view_client", args.stall_view))
    stalls = [Stall(what=what, first_take=args.takes // 2, seconds=seconds) for what, seconds in asked if seconds]
    if any(stall.seconds < 0 for stall in stalls):
        print("vmci soak: a stall lasts 0 seconds or more", file=sys.stderr)
        return 2

    def run(workdir: Path) -> TakesReport:
        return run_takes(args.takes, seed=args.seed, min_s=args.take_seconds[0], max_s=args.take_seconds[1],
                         speed=args.speed, workdir=workdir, progress=sys.stderr, stalls=stalls)

    try:
        if args.keep is not None:
            args.keep.mkdir(parents=True, exist_ok=True)
            report = run(args.keep)
        else:
            with tempfile.TemporaryDirectory(prefix="vmci-takes-") as workdir:
                report = run(Path(workdir))
    except ValueError as error:
        print(f"vmci soak: {error}", file=sys.stderr)
        return 2
    except SoakError as error:
        print(f"vmci soak: failed: {error}", file=sys.stderr)
        return 1
    print_report(report)
    if args.json is not None:
        args.json.write_text(json.dumps(report.as_json(), indent=1) + "\n", encoding="utf-8")
    return 0 if report.passed else 1
