"""The live evaluator: scores each demonstration's segment events against its labels at end of stream.

Subscribes to ``vmci/<rig>/labels``, ``frames`` and ``segments``; per scored
demonstration publishes an ``evaluation_report`` on ``vmci/<rig>/report`` and
writes ``<output>/<rig>_<demo>.json`` and ``.png`` (like the paper's Fig. 8);
at the end ``<output>/summary.json``. Run it as ``python -m vmci_services.evaluator``
or through ``vmci evaluate --live``, or call :func:`run_live_evaluation`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import re
import signal
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from vmci_services import encodings
from vmci_services.queues import Inbox
from vmci_services.zenoh_config import add_zenoh_arguments, config_from_args
from vmci_stream.evaluation.live import PAPER_TOLERANCE_S, LiveDemoResult, RigEvaluation, summarise
from vmci_stream.evaluation.plot import plot_segmentation
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.stream.pipeline import SegmenterParams
from vmci_stream.wire.keys import KEY_PREFIX, key_for
from vmci_stream.wire.messages import EvaluationReport, encode_message

log = logging.getLogger("vmci.evaluator")


@dataclass
class LiveEvaluationResult:
    reports: list[EvaluationReport] = field(default_factory=list)
    latencies_ms: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, object]:
        return summarise(self.reports, self.latencies_ms)


class LiveEvaluator:
    def __init__(
        self,
        session: zenoh.Session,
        *,
        rigs: list[str] | tuple[str, ...] = ("*",),
        output_dir: Path | None = None,
        hand_marker: str = HAND_MARKER,
        sample_rate_hz: float = SegmenterParams().rate_hz,
        tolerance_s: float = PAPER_TOLERANCE_S,
        key_prefix: str = KEY_PREFIX,
    ) -> None:
        self.session = session
        self.rigs = list(rigs)
        self.output_dir = output_dir
        self.hand_marker = hand_marker
        self.sample_rate_hz = sample_rate_hz
        self.tolerance_s = tolerance_s
        self.key_prefix = key_prefix
        self.result = LiveEvaluationResult()
        self.ready = asyncio.Event()
        self.scored = asyncio.Condition()
        self._rigs: dict[str, RigEvaluation] = {}
        self._report_publishers: dict[str, zenoh.Publisher] = {}

    def _rig(self, rig: str) -> RigEvaluation:
        evaluation = self._rigs.get(rig)
        if evaluation is None:
            evaluation = RigEvaluation(rig, hand_marker=self.hand_marker, sample_rate_hz=self.sample_rate_hz,
                                       tolerance_s=self.tolerance_s)
            self._rigs[rig] = evaluation
            self._report_publishers[rig] = self.session.declare_publisher(key_for(rig, "report", self.key_prefix),
                                                                            encoding=encodings.JSON)
        return evaluation

    async def run(self) -> None:
        """Evaluate until cancelled."""
        inbox = Inbox(asyncio.get_running_loop(), 1 << 18)
        # One inbox for the three keys keeps their arrival order: labels before frames before events.
        subscribers = [self.session.declare_subscriber(f"{self.key_prefix}/{rig}/{channel}", inbox.callback)
                       for rig in self.rigs for channel in ("labels", "frames", "segments")]
        self.ready.set()
        try:
            while True:
                for key, payload, _ in await inbox.take(1024):
                    await self._handle(key, payload)
        finally:
            for subscriber in subscribers:
                subscriber.undeclare()
            for publisher in self._report_publishers.values():
                publisher.undeclare()

    async def _handle(self, key: str, payload: bytes) -> None:
        parts = key.split("/")
        if len(parts) < 3:
            return
        rig, channel = parts[-2], parts[-1]
        evaluation = self._rig(rig)
        outcome = None
        if channel == "labels":
            evaluation.on_labels(payload)
        elif channel == "frames":
            outcome = evaluation.on_frame(payload)
        elif channel == "segments":
            outcome = evaluation.on_segments(payload)
        if outcome is not None:
            # Drawing takes a few hundred ms: off the loop, so that arrivals keep being taken in.
            report = await asyncio.to_thread(self._file, outcome)
            self._report_publishers[rig].put(encode_message(report))
            self.result.reports.append(report)
            self.result.latencies_ms.extend(outcome.latencies_ms)
            score = f"F1 {report.score.f1:.3f}" if report.score is not None else "no labels"
            log.info("%s %s: %s (%d events)", rig, report.demo or f"stream {report.epoch}", score, report.events)
            async with self.scored:
                self.scored.notify_all()

    def _file(self, outcome: LiveDemoResult) -> EvaluationReport:
        report = outcome.report
        if self.output_dir is None:
            return report
        stem = re.sub(r"[^\w.-]", "_", f"{report.rig}_{report.demo or f'stream{report.epoch}'}")
        png = self.output_dir / f"{stem}.png"
        trajectory = outcome.trajectory
        if trajectory.time_s:
            plot_segmentation(png, trajectory.time_s, trajectory.position_mm, outcome.true_boundaries_s,
                              outcome.detected_boundaries_s, f"{report.rig} {report.demo or ''}".strip(),
                              decided_at_s=outcome.decided_at_s)
            report = report.model_copy(update={"plot": str(png)})
        self.output_dir.mkdir(parents=True, exist_ok=True)
        (self.output_dir / f"{stem}.json").write_text(report.model_dump_json(indent=1), encoding="utf-8")
        return report

    def write_summary(self) -> Path | None:
        if self.output_dir is None:
            return None
        self.output_dir.mkdir(parents=True, exist_ok=True)
        path = self.output_dir / "summary.json"
        path.write_text(json.dumps({"summary": self.result.summary(),
                                    "reports": [r.model_dump() for r in self.result.reports]}, indent=1),
                        encoding="utf-8")
        return path


async def run_live_evaluation(
    session: zenoh.Session,
    *,
    demos: int | None = None,
    timeout_s: float | None = None,
    ready: asyncio.Event | None = None,
    stop: asyncio.Event | None = None,
    rigs: list[str] | tuple[str, ...] = ("*",),
    output_dir: Path | None = None,
    hand_marker: str = HAND_MARKER,
    sample_rate_hz: float = SegmenterParams().rate_hz,
    tolerance_s: float = PAPER_TOLERANCE_S,
) -> LiveEvaluationResult:
    """Evaluate until ``demos`` demonstrations are scored, ``timeout_s`` passes or ``stop`` is set.

    ``ready`` is set once the subscribers are declared: start publishing after that.
    With ``output_dir``, writes each report's JSON and PNG and ``summary.json``.
    """
    evaluator = LiveEvaluator(session, rigs=rigs, output_dir=output_dir, hand_marker=hand_marker,
                              sample_rate_hz=sample_rate_hz, tolerance_s=tolerance_s)
    task = asyncio.create_task(evaluator.run())
    try:
        await evaluator.ready.wait()
        if ready is not None:
            ready.set()

        async def enough() -> None:
            async with evaluator.scored:
                await evaluator.scored.wait_for(lambda: demos is not None and len(evaluator.result.reports) >= demos)

        waiters = {asyncio.create_task(enough())} | ({asyncio.create_task(stop.wait())} if stop else set())
        done, _ = await asyncio.wait(waiters | {task}, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
        for waiter in waiters:
            waiter.cancel()
        if task in done:
            task.result()
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        evaluator.write_summary()
    return evaluator.result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rig", action="append", metavar="RIG", help="rig name or pattern, repeatable (default '*')")
    parser.add_argument("--output", type=Path, default=Path("out/evaluation"),
                        help="directory of the reports (JSON, PNG, summary.json; default out/evaluation)")
    parser.add_argument("--demos", type=int, metavar="N", help="stop after N scored demonstrations")
    parser.add_argument("--timeout", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument("--hand-marker", default=HAND_MARKER)
    parser.add_argument("--tolerance", type=float, default=PAPER_TOLERANCE_S, metavar="S",
                        help="true-positive margin in seconds (paper: 0.3)")
    add_zenoh_arguments(parser, "connects")


async def _evaluate_until_done(args: argparse.Namespace, session: zenoh.Session) -> LiveEvaluationResult:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    return await run_live_evaluation(
        session, demos=args.demos, timeout_s=args.timeout, stop=stop, rigs=args.rig or ["*"],
        output_dir=args.output, hand_marker=args.hand_marker, tolerance_s=args.tolerance)


def main(args: argparse.Namespace) -> int:
    session = zenoh.open(config_from_args(args))
    try:
        result = asyncio.run(_evaluate_until_done(args, session))
    finally:
        session.close()
    summary = result.summary()
    print(json.dumps(summary, indent=1))
    return 0 if args.demos is None or summary["demonstrations"] == args.demos else 1


def main_live(args: argparse.Namespace) -> int:
    """``vmci evaluate --live``: the evaluator with ``vmci evaluate``'s options.

    Uses ``args.rate`` (segmentation rate), ``args.margin``, ``args.hand_marker``,
    ``args.json`` (the summary and reports, also written to ``out/evaluation``)
    and, when ``args.demos`` names demonstrations, stops after that many are
    scored (else at Ctrl-C); Zenoh options default to connecting to
    ``vmci serve`` on this host.
    """
    output = getattr(args, "output", None) or Path("out/evaluation")
    demos = len(args.demos) if getattr(args, "demos", None) else None
    session = zenoh.open(config_from_args(args))

    async def evaluate() -> LiveEvaluationResult:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(signum, stop.set)
        return await run_live_evaluation(session, demos=demos, stop=stop, output_dir=output,
                                         hand_marker=args.hand_marker, sample_rate_hz=args.rate,
                                         tolerance_s=args.margin)

    try:
        result = asyncio.run(evaluate())
    finally:
        session.close()
    text = json.dumps({"summary": result.summary(), "reports": [r.model_dump() for r in result.reports]}, indent=1)
    if getattr(args, "json", None) is not None and str(args.json) != "-":
        Path(args.json).write_text(text + "\n", encoding="utf-8")
    print(text)
    return 0 if demos is None or len(result.reports) == demos else 1


if __name__ == "__main__":
    cli = argparse.ArgumentParser(prog="python -m vmci_services.evaluator", description=__doc__.splitlines()[0])
    add_arguments(cli)
    raise SystemExit(main(cli.parse_args()))
