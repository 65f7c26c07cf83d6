"""``vmci demo``: replayer, segmenter and evaluator together over loopback Zenoh, scores and latency printed.

Three Zenoh sessions in one process, as three services would be: the
segmenter listens on a free loopback port, the replayer and the evaluator
connect to it (and find each other by gossip); multicast scouting is off. Replays the embedded recording
(``recordings/default.mcap``, 75 s at 500 Hz, simulated and labelled) or the
given ones, one after the other.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import sys
from pathlib import Path

import zenoh

from vmci_services.programs.evaluator import LiveEvaluationResult, run_live_evaluation
from vmci_services.programs.replay import ReplaySummary, replay
from vmci_services.programs.serve import SegmenterService
from vmci_services.transport.zenoh_config import ANY_LOOPBACK_PORT, free_loopback_endpoint, session_config
from vmci_stream.errors import InputError
from vmci_stream.io.recording.reader import DEFAULT_RECORDING, read_recording
from vmci_stream.io.recording.replay import ReplayPlan, replay_plan
from vmci_stream.service.config import ServiceConfig, ZenohSettings
from vmci_stream.service.percentiles import percentiles

log = logging.getLogger("vmci.demo")
LOG_LEVEL = "warning"
"""The demo prints its own summary: the services' info lines would bury it."""


async def run_demo(plans: list[ReplayPlan], *, speed: float, output_dir: Path | None,
                   config: ServiceConfig | None = None, timeout_s: float | None = None,
                   ) -> tuple[LiveEvaluationResult, SegmenterService, list[ReplaySummary]]:
    """Segment and score ``plans`` over loopback Zenoh; returns the evaluation, the service and the replays.

    The evaluation stops after ``timeout_s`` (default: a minute more than twice the recordings' duration);
    the result's ``awaiting`` then names what it still waited for."""
    endpoint = free_loopback_endpoint()
    config = (config or ServiceConfig()).replace(zenoh=ZenohSettings(listen=[endpoint], connect=[]))
    sessions = [zenoh.open(session_config([endpoint], [], timestamping=True)),
                zenoh.open(session_config([ANY_LOOPBACK_PORT], [endpoint])),
                zenoh.open(session_config([ANY_LOOPBACK_PORT], [endpoint]))]
    segmenter_session, replay_session, evaluator_session = sessions
    service = SegmenterService(segmenter_session, config)
    service_task = asyncio.create_task(service.run())
    evaluator_ready = asyncio.Event()
    demos = sum(1 for plan in plans for item in plan.items if not item.is_frame)
    duration = sum(plan.items[-1].offset_s for plan in plans if plan.items)
    evaluation = asyncio.create_task(run_live_evaluation(
        evaluator_session, demos=demos, ready=evaluator_ready, output_dir=output_dir,
        hand_marker=config.hand_marker, sample_rate_hz=config.segmenter.rate_hz,
        timeout_s=timeout_s or 60.0 + 2 * (duration / speed if math.isfinite(speed) else duration)))
    replays = []
    try:
        await asyncio.wait_for(asyncio.gather(service.ready.wait(), evaluator_ready.wait()), 30)
        for plan in plans:
            replays.append(await replay(replay_session, plan, speed=speed, wait_for=("frames", "labels")))
        result = await evaluation
    finally:
        evaluation.cancel()
        service_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await service_task
        for session in sessions:
            session.close()
    return result, service, replays


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recordings", nargs="*", type=Path, metavar="RECORDING",
                        help=f"MCAP recordings to replay (default: the embedded {DEFAULT_RECORDING.name})")
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="multiple of the recorded pace (default 1: real time)")
    pace.add_argument("--max", action="store_true", help="replay as fast as the segmenter takes it")
    parser.add_argument("--output", type=Path, default=Path("out/demo"),
                        help="where the reports go (JSON, PNG, summary.json; default out/demo)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--timeout", type=float, metavar="S",
                        help="give up after S seconds, naming what was still awaited (default: a minute more than "
                             "twice the recordings' duration)")


def _print_summary(result: LiveEvaluationResult, service: SegmenterService, replays: list[ReplaySummary],
                   output: Path, recording_holes: int) -> None:
    for report in result.reports:
        score = report.score
        line = (f"F1 {score.f1:.3f}  P {score.precision:.3f}  R {score.recall:.3f}  "
                f"TP {score.tp}  FP {score.fp}  FN {score.fn}" if score is not None else "no labels")
        print(f"{report.rig} {report.demo or report.epoch}: {line}  ({report.events} events)")
    summary = result.summary()
    mean = summary["mean"]
    assert isinstance(mean, dict)
    print(f"mean F1 over {summary['scored']} demonstration(s): {mean['f1']:.3f}")
    at_delay = summary["f1_at_delay"]
    assert isinstance(at_delay, dict)
    if at_delay:
        print("F1 of the change points decided within " + ", ".join(
            f"{key} s: {value:.3f}" for key, value in at_delay.items() if key != "inf"))
    frames = sum(s.frames_accepted for s in service.streams.values())
    dropped = service.dropped
    rejected = sum(sum(s.rejected.values()) for s in service.streams.values())
    processing = percentiles([v for s in service.streams.values() for v in s.processing_us.run_values()])
    frame_latency = percentiles([v for s in service.streams.values() for v in s.frame_latency_ms.run_values()])
    latency = percentiles(result.latencies_ms)
    missing = f" ({recording_holes} of them missing from the recording)" if recording_holes else ""
    print(f"frames: {frames} segmented, {dropped} dropped{missing}, {rejected} rejected "
          f"(replayed in {sum(r.wall_s for r in replays):.1f} s)")
    if latency.count:
        print(f"event latency, frame arrival to publication (ms): p50 {latency.p50:.3f}  p99 {latency.p99:.3f}  "
              f"max {latency.max:.3f}  ({latency.count} events)")
    if processing.count:
        print(f"per-frame processing (us): p50 {processing.p50:.1f}  p99 {processing.p99:.1f}  max {processing.max:.1f}; "
              f"frame arrival to processed (ms): p50 {frame_latency.p50:.3f}  p99 {frame_latency.p99:.3f}")
    print(f"reports: {output}/")


def main(args: argparse.Namespace) -> int:
    speed = math.inf if args.max else args.speed
    if not speed > 0:
        print("vmci demo: --speed must be positive", file=sys.stderr)
        return 2
    try:
        recordings = [read_recording(path) for path in args.recordings or [DEFAULT_RECORDING]]
        for recording in recordings:
            if recording.truncated:
                print(f"vmci demo: {recording.path} is truncated ({recording.problem}); replaying what is readable",
                      file=sys.stderr)
        plans = [replay_plan(recording) for recording in recordings]
    except InputError as error:
        print(f"vmci demo: {error}", file=sys.stderr)
        return 2
    if not any(plan.frames for plan in plans):
        print("vmci demo: no frames to replay", file=sys.stderr)
        return 2
    print(f"replaying {sum(p.frames for p in plans)} frames of {len(plans)} recording(s) over loopback Zenoh"
          f"{' as fast as possible' if math.isinf(speed) else f' at {speed:g}x the recorded pace'} ...", flush=True)
    result, service, replays = asyncio.run(run_demo(plans, speed=speed, output_dir=args.output,
                                                    timeout_s=args.timeout))
    holes = sum(plan.frame_number_holes for plan in plans)
    if args.json:
        print(json.dumps(result.summary(), indent=1))
    else:
        _print_summary(result, service, replays, args.output, holes)
    expected = sum(1 for plan in plans for item in plan.items if not item.is_frame)
    if len(result.reports) != expected:
        print(f"vmci demo: only {len(result.reports)} of {expected} demonstrations were scored; still waiting for "
              + ("; ".join(result.awaiting) or "the first frame or label of any rig"), file=sys.stderr)
        return 1
    # The segmenter counts the recordings' own holes in the frame numbers as dropped, too.
    return 0 if service.dropped == holes else 1
