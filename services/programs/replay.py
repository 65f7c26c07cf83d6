"""``vmci replay REC.mcap``: publish a recording's labels, frames and end-of-stream marker over Zenoh."""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from vmci_services.transport import encodings
from vmci_services.transport.zenoh_config import (
    add_batch_hold_argument,
    add_zenoh_arguments,
    config_from_args,
    open_session,
    wait_matched,
    wait_recorders,
)
from vmci_stream.errors import InputError
from vmci_stream.io.recording.reader import read_recording
from vmci_stream.io.recording.replay import ReplayPlan, replay_plan
from vmci_stream.wire.frames import BATCH_HOLD_S, FrameBatcher, decode_frame, frames_per_message
from vmci_stream.wire.keys import frames_key, labels_key, metrics_key
from vmci_stream.wire.messages import Metrics, decode_message, encode_message
from vmci_stream.wire.rejections import PayloadError

log = logging.getLogger("vmci.replay")

# Frames published before yielding to the event loop when running flat out.
_BURST = 64


class NoSubscriberError(RuntimeError):
    """Nobody subscribed to the keys a replay must reach within the wait: a run-time failure, not bad input."""


@dataclass(frozen=True)
class ReplaySummary:
    frames: int
    rigs: list[str]
    wall_s: float
    late_s: float
    """How far the last frame was behind its schedule (0 when the replayer kept up)."""
    refused_ahead: int = 0
    """Frames the service said, in its metrics during the replay, it refused as running ahead of the wall clock."""


class _PaceWatch:
    """The service's metrics of the replayed rigs while a replay runs faster than real time: a service that does
    not name a rig in its ``unpaced_rigs`` refuses its frames beyond a 2 s lead on the wall clock, and says so
    only in its log and metrics, which the user of the replay may never see."""

    def __init__(self, session: zenoh.Session, rigs: list[str]) -> None:
        self._lock = threading.Lock()
        # The metrics' counts are totals over the rig's stream in the service: what metrics published before this
        # watch began show is not ours. A rig the service took on for this replay has none before (its first
        # metrics may already count every refusal of ours, when the service is quick).
        self._started_ns = time.time_ns()
        self._before: dict[str, int] = {}
        self._latest: dict[str, int] = {}
        self._subscribers = [session.declare_subscriber(metrics_key(rig), self._on_metrics) for rig in rigs]

    def _on_metrics(self, sample: zenoh.Sample) -> None:
        try:
            metrics = decode_message(sample.payload.to_bytes())
        except PayloadError:
            return
        if not isinstance(metrics, Metrics):
            return
        refused = metrics.rejected.counts().get("ahead_of_wall_clock", 0)
        with self._lock:
            if metrics.wall_time_ns < self._started_ns:
                self._before[metrics.rig] = refused
                return
            before = self._before.get(metrics.rig, 0)
            warn = refused > before and self._latest.get(metrics.rig, before) <= before
            self._latest[metrics.rig] = refused
        if warn:
            log.warning("the service refuses rig %s's frames as running ahead of the wall clock: a replay faster "
                        "than real time needs `vmci serve --unpaced-rig %s` (or replay at --speed 1)",
                        metrics.rig, metrics.rig)

    @property
    def refused(self) -> int:
        with self._lock:
            return sum(latest - self._before.get(rig, 0) for rig, latest in self._latest.items())

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


async def replay(
    session: zenoh.Session,
    plan: ReplayPlan,
    *,
    speed: float = 1.0,
    wait_for: tuple[str, ...] = ("frames",),
    wait_s: float = 10.0,
    batch_hold_s: float = BATCH_HOLD_S,
    recorders: int = 0,
) -> ReplaySummary:
    """Publish ``plan`` at ``speed`` x the recorded pace (``math.inf``: as fast as possible).

    First waits up to ``wait_s`` for ``recorders`` recorders to have their subscriptions in place here
    (:func:`~vmci_services.transport.zenoh_config.wait_recorders`: then they receive everything from the
    labels on), and for a subscriber on each rig's ``wait_for`` keys (``frames``, ``labels``): publications
    before that are lost to them.
    Publishers block rather than drop under congestion, so every frame arrives.
    Each rig's frames go out as a live source sends them (:class:`FrameBatcher`): several per message,
    none held longer than ``batch_hold_s`` of the replay's time.
    """
    frames_pubs = {rig: session.declare_publisher(frames_key(rig), congestion_control=zenoh.CongestionControl.BLOCK)
                   for rig in plan.rigs}
    pace = _PaceWatch(session, plan.rigs) if speed > 1 else None
    labels_pubs = {rig: session.declare_publisher(labels_key(rig), congestion_control=zenoh.CongestionControl.BLOCK,
                                                  encoding=encodings.JSON)
                   for rig in {label.rig for label in plan.labels} | set(plan.rigs)}
    try:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + wait_s
        if recorders and (seen := await wait_recorders(session, recorders, wait_s)) < recorders:
            raise NoSubscriberError(f"only {seen} of {recorders} recorder(s) ready within {wait_s:g} s")
        required = ([*frames_pubs.values()] if "frames" in wait_for else []) + (
            [*labels_pubs.values()] if "labels" in wait_for else [])
        if not await wait_matched(required, max(0.0, deadline - loop.time())):
            raise NoSubscriberError(f"no subscriber on {'/'.join(wait_for)} of rig(s) {plan.rigs} within {wait_s:g} s")
        for labels in plan.labels:
            labels_pubs[labels.rig].put(encode_message(labels))
        batchers = {rig: FrameBatcher(_frames_per_message(plan, rig, batch_hold_s)) for rig in plan.rigs}

        def put_frames(rig: str, payload: bytes | None) -> None:
            if payload is not None:
                frames_pubs[rig].put(payload, encoding=encodings.FRAME)

        def first_due() -> tuple[float, str] | None:
            """The rig whose held frames must go out first, and when."""
            due = [(when, rig) for rig, batcher in batchers.items() if (when := batcher.due(batch_hold_s)) is not None]
            return min(due) if due else None

        start = loop.time()
        late = 0.0
        for count, item in enumerate(plan.items):
            due = start + item.offset_s / speed if math.isfinite(speed) else start
            while (held := first_due()) is not None and held[0] < due:
                await asyncio.sleep(max(0.0, held[0] - loop.time()))
                put_frames(held[1], batchers[held[1]].flush())
            ahead = due - loop.time()
            if ahead > 0:
                await asyncio.sleep(ahead)
            elif count % _BURST == 0:
                await asyncio.sleep(0)
            late = max(0.0, loop.time() - due)
            batcher = batchers[item.rig]
            if not item.is_frame:  # the end of a stream, after its frames
                put_frames(item.rig, batcher.end_stream())
                frames_pubs[item.rig].put(item.payload, encoding=encodings.JSON)
                continue
            put_frames(item.rig, batcher.add(item.payload, due))
        for rig, batcher in batchers.items():
            put_frames(rig, batcher.end_stream())
        return ReplaySummary(plan.frames, plan.rigs, loop.time() - start, late if math.isfinite(speed) else 0.0,
                             0 if pace is None else pace.refused)
    finally:
        if pace is not None:
            pace.close()
        for publisher in [*frames_pubs.values(), *labels_pubs.values()]:
            publisher.undeclare()


def _frames_per_message(plan: ReplayPlan, rig: str, batch_hold_s: float) -> int:
    """As a live source of the rig's rate would send (its first frame's ``rate_hz``; 1 without one)."""
    first = next((item.payload for item in plan.items if item.rig == rig and item.is_frame), None)
    rate_hz = decode_frame(first).rate_hz if first is not None else None
    return frames_per_message(rate_hz, batch_hold_s) if rate_hz else 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, help="MCAP recording (vmci import / vmci record)")
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="multiple of the recorded pace (default 1)")
    pace.add_argument("--max", action="store_true", help="publish as fast as the subscribers take it")
    parser.add_argument("--rig", help="publish a single-rig recording under this rig name")
    parser.add_argument("--frames", type=int, metavar="N", help="stop after N frames (then end of stream)")
    parser.add_argument("--wait", type=float, default=30.0, metavar="S",
                        help="seconds to wait for the subscribers before giving up (default 30)")
    parser.add_argument("--wait-for", nargs="+", choices=["frames", "labels"], default=["frames"],
                        help="keys that must have a subscriber before publishing starts (default: frames; "
                             "add labels when an evaluator must get them)")
    parser.add_argument("--recorders", type=int, default=0, metavar="N",
                        help="before publishing, wait for N `vmci record`s to be ready here, so that each records "
                             "the replay whole from its labels on (default 0; within --wait)")
    add_batch_hold_argument(parser)
    add_zenoh_arguments(parser, "connects")


def main(args: argparse.Namespace) -> int:
    if not args.max and not args.speed > 0:
        print("vmci replay: --speed must be positive", file=sys.stderr)
        return 2
    if args.recorders < 0:
        print("vmci replay: --recorders must be 0 or more", file=sys.stderr)
        return 2
    try:
        recording = read_recording(args.recording)
        if recording.truncated:
            log.warning("%s is truncated (%s): replaying the %d messages before the damage",
                        args.recording, recording.problem, len(recording.messages))
        plan = replay_plan(recording, rig=args.rig, frame_limit=args.frames)
        if not plan.frames:
            # A damaged file may yield nothing readable: replaying it would look like success and publish nothing.
            damage = f" ({recording.problem})" if recording.truncated else ""
            raise InputError(f"{args.recording}: no frames to replay{damage}")
    except InputError as error:
        print(f"vmci replay: {error}", file=sys.stderr)
        return 2
    session = open_session(config_from_args(args))
    try:
        summary = asyncio.run(replay(session, plan, speed=math.inf if args.max else args.speed,
                                     wait_for=tuple(args.wait_for), wait_s=args.wait, batch_hold_s=args.batch_hold,
                                     recorders=args.recorders))
    except NoSubscriberError as error:
        print(f"vmci replay: {error}", file=sys.stderr)
        return 1
    finally:
        session.close()
    print(f"replayed {summary.frames} frames of {', '.join(summary.rigs)} in {summary.wall_s:.2f} s"
          f"{f' (last frame {summary.late_s * 1e3:.1f} ms late)' if summary.late_s > 0.001 else ''}"
          f"{f'; the service refused {summary.refused_ahead} as ahead of the wall clock' if summary.refused_ahead else ''}")
    return 0
