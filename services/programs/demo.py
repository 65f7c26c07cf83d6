"""``vmci demo``: replayer, segmenter and evaluator together over loopback Zenoh, scores and latency printed.

Three Zenoh sessions in one process, as three services would be: the
segmenter listens on ``--listen`` (default: a free loopback port), the replayer and the evaluator
connect to it (and find each other by gossip); multicast scouting is off. Replays the embedded recording
(``recordings/default.mcap``, 75 s at 500 Hz, simulated and labelled) or the
given ones, one after the other. The first line printed names the endpoint, so that ``vmci record`` and
``vmci view`` can connect to it; with ``--recorders N`` the replay waits for N recorders to be ready.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import sys
from collections.abc import Callable
from pathlib import Path

import zenoh

from vmci_services.programs.evaluator import LiveEvaluationResult, run_live_evaluation
from vmci_services.programs.replay import NoSubscriberError, ReplaySummary, replay
from vmci_services.programs.serve import SegmenterService
from vmci_services.transport.zenoh_config import ANY_LOOPBACK_PORT, free_loopback_endpoint, open_session, session_config
from vmci_stream.errors import InputError
from vmci_stream.io.recording.reader import DEFAULT_RECORDING, read_recording
from vmci_stream.io.recording.replay import ReplayPlan, replay_plan
from vmci_stream.service.config import ServiceConfig, ZenohSettings
from vmci_stream.service.percentiles import percentiles

log = logging.getLogger("vmci.demo")
LOG_LEVEL = "warning"
"""The demo prints its own summary: the services' info lines would bury it."""
ATTACH_WAIT_S = 120.0
"""How long the replay waits for ``--recorders``: time for a person to start them."""


async def run_demo(plans: list[ReplayPlan], *, speed: float, output_dir: Path | None,
                   config: ServiceConfig | None = None, timeout_s: float | None = None,
                   endpoint: str | None = None, recorders: int = 0,
                   on_listening: Callable[[str], None] = lambda endpoint: None,
                   ) -> tuple[LiveEvaluationResult, SegmenterService, list[ReplaySummary]]:
    """Segment and score ``plans`` over loopback Zenoh; returns the evaluation, the service and the replays.

    The segmenter listens on ``endpoint`` (default: a free loopback port; ``on_listening`` gets it once the
    session listens, so that whoever it tells can connect at once); the replay first waits up to
    ``ATTACH_WAIT_S`` for ``recorders`` recorders to be ready. The evaluation stops after ``timeout_s``
    (default: a minute more than twice the recordings' duration, plus that wait); the result's ``awaiting``
    then names what it still waited for."""
    endpoint = endpoint or free_loopback_endpoint()
    config = (config or ServiceConfig()).replace(zenoh=ZenohSettings(listen=[endpoint], connect=[]))
    if speed > 1:  # the demo's own recordings, replayed faster than real time on purpose
        config = config.replace(unpaced_rigs=[*config.unpaced_rigs, *(rig for plan in plans for rig in plan.rigs)])
    # The listening session first, and as every program opens one: an endpoint in use is one line and exit 1.
    sessions = [open_session(session_config([endpoint], [], timestamping=True))]
    on_listening(endpoint)
    sessions += [zenoh.open(session_config([ANY_LOOPBACK_PORT], [endpoint])),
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
        timeout_s=timeout_s or 60.0 + 2 * (duration / speed if math.isfinite(speed) else duration)
        + (ATTACH_WAIT_S if recorders else 0.0)))
    replays = []
    try:
        await asyncio.wait_for(asyncio.gather(service.ready.wait(), evaluator_ready.wait()), 30)
        for plan in plans:
            replays.append(await replay(replay_session, plan, speed=speed, wait_for=("frames", "labels"),
                                        recorders=recorders, wait_s=ATTACH_WAIT_S if recorders else 10.0))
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
    parser.add_argument("--listen", metavar="ENDPOINT",
                        help="where the segmenter listens, for vmci record and vmci view to connect to (default: a "
                             "free loopback port; printed first)")
    parser.add_argument("--recorders", type=int, default=0, metavar="N",
                        help=f"wait up to {ATTACH_WAIT_S:g} s for N `vmci record --connect ENDPOINT`s to be ready "
                             f"before replaying, so that each records the whole demo (default 0)")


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
    at_deadline, label_delay, at_delay = summary["f1_at_deadline"], summary["label_delay_s"], summary["f1_at_delay"]
    assert isinstance(at_deadline, dict) and isinstance(label_delay, dict) and isinstance(at_delay, dict)
    if at_deadline:
        print("F1 of the change points emitted within B s of the labelled boundary: " + ", ".join(
            f"{key} s: {value:.3f}" for key, value in at_deadline.items() if key != "inf"))
    if label_delay["median"] is not None:
        print(f"emission after the labelled boundary (s): median {label_delay['median']:.2f}  p90 "
              f"{label_delay['p90']:.2f}  max {label_delay['max']:.2f}")
    if at_delay:
        print("F1 of the change points decided within B s of their reported boundary: " + ", ".join(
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
    if args.recorders < 0:
        print("vmci demo: --recorders must be 0 or more", file=sys.stderr)
        return 2

    def announce(endpoint: str) -> None:
        print(f"demo: Zenoh listening on {endpoint} (vmci record --connect {endpoint} -o demo.mcap; "
              f"vmci view --connect {endpoint})", flush=True)
        waiting = f", once {args.recorders} recorder(s) are ready" if args.recorders else ""
        print(f"replaying {sum(p.frames for p in plans)} frames of {len(plans)} recording(s) over loopback Zenoh"
              f"{' as fast as possible' if math.isinf(speed) else f' at {speed:g}x the recorded pace'}{waiting} ...",
              flush=True)

    try:
        result, service, replays = asyncio.run(run_demo(plans, speed=speed, output_dir=args.output,
                                                        timeout_s=args.timeout, endpoint=args.listen,
                                                        recorders=args.recorders, on_listening=announce))
    except NoSubscriberError as error:
        print(f"vmci demo: {error}", file=sys.stderr)
        return 1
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
