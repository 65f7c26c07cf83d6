"""The live evaluator: scores each demonstration's segment events against its labels at end of stream.

Subscribes to ``vmci/<rig>/labels``, ``frames`` and ``segments``; per scored
demonstration publishes an ``evaluation_report`` on ``vmci/<rig>/report`` and
writes ``<output>/<rig>_<demo>.json`` and ``.png`` (like the paper's Fig. 8, with each
segment's name when the events carry names, and then ``_confusion.png`` beside it);
at the end ``<output>/summary.json`` (and ``confusion.png`` over all demonstrations).
Run it as ``python -m vmci_services.programs.evaluator``
or through ``vmci evaluate --live``, or call :func:`run_live_evaluation`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import logging
import re
import signal
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import zenoh

from vmci_services.programs.serve import Admission
from vmci_services.transport import encodings
from vmci_services.transport.queues import Inbox
from vmci_services.transport.zenoh_config import add_zenoh_arguments, config_from_args, open_session
from vmci_stream.errors import FileFormatError
from vmci_stream.evaluation.live import PAPER_TOLERANCE_S, LiveDemoResult, RigEvaluation, summarise
from vmci_stream.evaluation.plot import plot_confusion, plot_segmentation
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.labelling.classifier import NearestNeighbour
from vmci_stream.labelling.gallery import Gallery, check_rate, read_gallery
from vmci_stream.stream.pipeline import SegmenterParams
from vmci_stream.wire.frames import FRAME_MAGIC, MarkerDecoder
from vmci_stream.wire.keys import KEY_PREFIX, is_literal_rig, key_for
from vmci_stream.wire.messages import EvaluationReport, decode_message, encode_message
from vmci_stream.wire.rejections import PayloadError

log = logging.getLogger("vmci.evaluator")
MAX_RIGS = 256
"""Rigs evaluated at once (as many as ``vmci serve`` takes on by default): a new rig beyond them is refused
(``too_many_rigs``) until one is forgotten; rig names come from the network."""
NEW_RIGS_PER_S = 50.0
"""New rigs taken on per second at most, a burst of as many (``vmci serve``'s default ``new_rigs_per_s``):
beyond, a new rig's payloads are refused (``admission_limited``) until the rate allows."""
FORGET_AFTER_S = 10.0
"""A rig with nothing waiting to be scored that sent nothing for this long is forgotten, its publisher with it
(``vmci serve``'s ``evict_after_s``)."""
ABANDON_AFTER_S = 60.0
"""A rig silent this long is forgotten even with something waiting (``rigs_abandoned``): the service ends a
stream whose frames stopped after ``idle_end_s`` (30 s) and an end waits ``SOURCE_END_GRACE_S`` for the
source's, so by then nothing of a real stream is still to come; a sender that starts streams and never ends
them holds no rig's place for longer."""
HELD_BYTES = 32 << 20
"""What all rigs' evaluations hold together at most (``RigEvaluation.held_bytes``): when a payload takes it
over, the rig holding the most gives some up (``RigEvaluation.shed``), so that a rig within its share (the
budget over the rigs held) never loses anything to another's flood, and one rig alone may use all of it."""
INBOX_PAYLOADS = 1 << 14
INBOX_BYTES = 8 << 20
"""What waits between Zenoh's threads and the evaluator's loop at most (payloads, and their bytes): beyond,
the oldest are dropped and counted (``dropped.inbox``). A few seconds of many rigs' frames; a flood the
evaluator cannot keep up with costs it no more, and leaves it at most this much to catch up on."""


@dataclass
class LiveEvaluationResult:
    reports: list[EvaluationReport] = field(default_factory=list)
    latencies_ms: list[float] = field(default_factory=list)
    awaiting: list[str] = field(default_factory=list)
    """What the evaluation still waited for when it stopped (which rig, which key's end of stream)."""
    dropped: dict[str, int] = field(default_factory=dict)
    """What the evaluator refused or dropped for all rigs, by kind, when it stopped (``EvaluatorDrops``'s
    evaluator-wide counts)."""

    def summary(self) -> dict[str, object]:
        return {**summarise(self.reports, self.latencies_ms), "dropped": self.dropped}


class LiveEvaluator:
    """Scores the streams of every rig matching ``rigs``, each with its own state, within bounds.

    A rig is taken on with its first payload that is a vmci message (junk on a fresh name costs no rig's place)
    if the :class:`~vmci_services.programs.serve.Admission` of ``vmci serve`` allows: at most ``max_rigs`` at once,
    ``new_rigs_per_s`` a second. It is forgotten ``FORGET_AFTER_S`` after its last payload with nothing waiting
    to be scored, ``ABANDON_AFTER_S`` after with something. All rigs together hold at most ``held_bytes``.
    Every refusal and drop is counted in the reports (``EvaluationReport.dropped``).
    """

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
        gallery: Gallery | None = None,
        max_rigs: int = MAX_RIGS,
        new_rigs_per_s: float = NEW_RIGS_PER_S,
        held_bytes: int = HELD_BYTES,
    ) -> None:
        self.session = session
        self.rigs = list(rigs)
        self.output_dir = output_dir
        self.hand_marker = hand_marker
        self.sample_rate_hz = sample_rate_hz
        self.tolerance_s = tolerance_s
        self.key_prefix = key_prefix
        self.classifier = NearestNeighbour(gallery) if gallery is not None else None
        self.result = LiveEvaluationResult()
        self.ready = asyncio.Event()
        self.scored = asyncio.Condition()
        self.max_rigs = max_rigs
        self.budget_bytes = held_bytes
        self.held_bytes = 0
        """What the rigs' evaluations hold, as last counted (each rig's after each of its payloads)."""
        self.refused: Counter[str] = Counter()
        """Payloads of rigs not taken on, by kind: ``too_many_rigs``, ``admission_limited``, and
        ``undecodable_new_rigs`` (no vmci message, so no rig was taken on for it)."""
        self.abandoned = 0
        self.failed = 0
        """Payloads whose handling raised (a defect): logged once, counted, the other rigs untouched."""
        self.inbox: Inbox | None = None
        self._admission = Admission(max_rigs, new_rigs_per_s)
        self._probe = MarkerDecoder(hand_marker)
        """Decodes the first frames of a rig not taken on yet, to tell a vmci message from junk."""
        self._rigs: dict[str, RigEvaluation] = {}
        self._counted: dict[str, int] = {}
        self._report_publishers: dict[str, zenoh.Publisher] = {}

    def _refuse(self, kind: str, key: str) -> None:
        if kind not in self.refused:
            log.warning("refused a payload on %s (%s); further ones of this kind are only counted", key, kind)
        self.refused[kind] += 1

    def _take_on(self, rig: str, key: str, channel: str, payload: bytes) -> RigEvaluation | None:
        """A new rig's evaluation, if its payload is a vmci message and admission allows; else None, counted."""
        try:
            if channel == "frames" and payload[:4] == FRAME_MAGIC:
                self._probe.decode_all(payload)
            else:
                decode_message(payload)
        except PayloadError:
            self._refuse("undecodable_new_rigs", key)
            return None
        refusal = self._admission.refusal(len(self._rigs))
        if refusal is not None:
            self._refuse(refusal, key)
            return None
        evaluation = self._rigs[rig] = RigEvaluation(
            rig, hand_marker=self.hand_marker, sample_rate_hz=self.sample_rate_hz, tolerance_s=self.tolerance_s,
            classifier=self.classifier)
        return evaluation

    def _account(self, evaluation: RigEvaluation) -> None:
        """Count what ``evaluation`` holds now; while all rigs hold more than the budget, the one holding the
        most gives some up (``evaluation`` itself when it holds at least its share: no scan)."""
        self._recount(evaluation)
        while self.held_bytes > self.budget_bytes:
            share = self.held_bytes / len(self._rigs)
            fullest = evaluation if self._counted[evaluation.rig] >= share else self._rigs[
                max(self._counted, key=self._counted.__getitem__)]
            if not fullest.shed():
                return  # only the least is left: over the budget by at most that, until more is scored
            self._recount(fullest)

    def _recount(self, evaluation: RigEvaluation) -> None:
        held = evaluation.held_bytes
        self.held_bytes += held - self._counted.get(evaluation.rig, 0)
        self._counted[evaluation.rig] = held

    def _forget(self, rig: str) -> None:
        evaluation = self._rigs.pop(rig)
        self.held_bytes -= self._counted.pop(rig, 0)
        if evaluation.pending:
            self.abandoned += 1
            log.warning("rig %s: forgotten with a stream not scored (silent for %g s)", rig, ABANDON_AFTER_S)
        publisher = self._report_publishers.pop(rig, None)
        if publisher is not None:
            publisher.undeclare()

    def forget_silent_rigs(self, now: float) -> None:
        """Forget the rigs with nothing to score that sent nothing for ``FORGET_AFTER_S``, and any that sent
        nothing for ``ABANDON_AFTER_S``."""
        for evaluation in [e for e in self._rigs.values() if now - e.last_seen > (
                ABANDON_AFTER_S if e.pending else FORGET_AFTER_S)]:
            self._forget(evaluation.rig)

    def drops(self) -> dict[str, int]:
        """What the evaluator refused or dropped for all rigs so far, by kind."""
        inbox = 0 if self.inbox is None else sum(self.inbox.dropped.values())
        return {"inbox": inbox, "too_many_rigs": self.refused["too_many_rigs"],
                "admission_limited": self.refused["admission_limited"], "rigs_abandoned": self.abandoned,
                "undecodable_new_rigs": self.refused["undecodable_new_rigs"], "failed": self.failed,
                "live_rigs": len(self._rigs)}

    async def run(self) -> None:
        """Evaluate until cancelled."""
        self.inbox = inbox = Inbox(asyncio.get_running_loop(), INBOX_PAYLOADS, INBOX_BYTES)
        # One inbox for the three keys keeps their arrival order: labels before frames before events.
        subscribers = [self.session.declare_subscriber(f"{self.key_prefix}/{rig}/{channel}", inbox.handler())
                       for rig in self.rigs for channel in ("labels", "frames", "segments")]
        self.ready.set()
        try:
            while True:
                for key, payload, _ in await inbox.take(1024, timeout_s=0.5):
                    await self._handle(key, payload)
                for evaluation in list(self._rigs.values()):
                    outcome = evaluation.overdue()
                    if outcome is not None:
                        log.warning("rig %s: the source's end of stream did not come; scored without it",
                                    evaluation.rig)
                        self._account(evaluation)
                        await self._report(evaluation.rig, outcome)
                self.forget_silent_rigs(time.monotonic())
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
        if not is_literal_rig(rig):  # a put on a wildcard key: no rig, and no report key derived from it
            return
        outcome = None
        evaluation = self._rigs.get(rig)
        try:
            if evaluation is None and (evaluation := self._take_on(rig, key, channel, payload)) is None:
                return
            evaluation.last_seen = time.monotonic()
            if channel == "labels":
                evaluation.on_labels(payload)
            elif channel == "frames":
                outcome = evaluation.on_frame(payload)
            elif channel == "segments":
                outcome = evaluation.on_segments(payload)
        except Exception:  # a defect, or input no check foresaw: it must not end the evaluation of every rig
            if not self.failed:
                log.exception("rig %s: a payload on %s could not be handled (further failures are only counted)",
                              rig, key)
            self.failed += 1
        if evaluation is None:
            return
        self._account(evaluation)
        if outcome is not None:
            await self._report(rig, outcome)

    def awaiting(self) -> list[str]:
        """What each rig's evaluation still waits for, in words."""
        return [text for evaluation in self._rigs.values() if (text := evaluation.awaiting()) is not None]

    async def _report(self, rig: str, outcome: LiveDemoResult) -> None:
        drops = self.drops()
        outcome = dataclasses.replace(outcome, report=msgspec.structs.replace(
            outcome.report, dropped=msgspec.structs.replace(
                outcome.report.dropped, **{kind: drops[kind] for kind in (
                    "inbox", "too_many_rigs", "admission_limited", "rigs_abandoned", "undecodable_new_rigs",
                    "failed")})))
        # Drawing takes a few hundred ms: off the loop, so that arrivals keep being taken in.
        try:
            report = await asyncio.to_thread(self._file, outcome)
        except Exception:  # a figure or a file that cannot be written: the score still goes out
            if not self.failed:
                log.exception("rig %s: its report's files could not be written (further failures are only counted)",
                              rig)
            self.failed += 1
            report = outcome.report
        publisher = self._report_publishers.get(rig)
        if publisher is None:
            # Declared with the rig's first report, not its first payload: a flood of fresh rig names on the
            # frames keys would otherwise cost a publisher (milliseconds) each.
            publisher = self._report_publishers[rig] = self.session.declare_publisher(
                key_for(rig, "report", self.key_prefix), encoding=encodings.JSON)
        publisher.put(encode_message(report))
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
                              decided_at_s=outcome.decided_at_s, named_segments_s=outcome.named_segments_s)
            report = msgspec.structs.replace(report, plot=str(png))
        if report.labels is not None and report.labels.segments_scored:
            confusion_png = plot_confusion(self.output_dir / f"{stem}_confusion.png", report.labels.confusion_table(),
                                           f"{report.rig} {report.demo or ''}: names of the detected segments")
            report = msgspec.structs.replace(report, confusion_plot=str(confusion_png))
        self.output_dir.mkdir(parents=True, exist_ok=True)
        (self.output_dir / f"{stem}.json").write_text(json.dumps(msgspec.to_builtins(report), indent=1),
                                                      encoding="utf-8")
        return report

    def write_summary(self) -> Path | None:
        if self.output_dir is None:
            return None
        self.output_dir.mkdir(parents=True, exist_ok=True)
        summary = self.result.summary()
        if isinstance(labels := summary.get("labels"), dict) and labels["detected_segments_scored"]:
            plot_confusion(self.output_dir / "confusion.png", labels["confusion"],
                           f"names of the detected segments, {summary['demonstrations']} demonstrations")
        path = self.output_dir / "summary.json"
        path.write_text(json.dumps({"summary": summary,
                                    "reports": msgspec.to_builtins(self.result.reports)}, indent=1),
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
    gallery: Gallery | None = None,
) -> LiveEvaluationResult:
    """Evaluate until ``demos`` demonstrations are scored, ``timeout_s`` passes or ``stop`` is set.

    ``ready`` is set once the subscribers are declared: start publishing after that.
    With ``output_dir``, writes each report's JSON and PNG and ``summary.json``. With a ``gallery`` the
    labelled segments are named too, so the names' scores include ``accuracy_true_segments``.
    """
    evaluator = LiveEvaluator(session, rigs=rigs, output_dir=output_dir, hand_marker=hand_marker,
                              sample_rate_hz=sample_rate_hz, tolerance_s=tolerance_s, gallery=gallery)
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
        evaluator.result.awaiting = evaluator.awaiting()
        evaluator.result.dropped = evaluator.drops()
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
    parser.add_argument("--gallery", type=Path, metavar="GALLERY.json",
                        help="also name the labelled segments with this gallery (accuracy_true_segments)")
    add_zenoh_arguments(parser, "connects")


def _gallery(args: argparse.Namespace, rate_hz: float) -> Gallery | None:
    """The ``--gallery`` file, checked (FileFormatError names the file and the problem)."""
    path = getattr(args, "gallery", None)
    return None if path is None else check_rate(read_gallery(path), rate_hz, path)


async def _evaluate_until_done(args: argparse.Namespace, session: zenoh.Session,
                               gallery: Gallery | None) -> LiveEvaluationResult:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    return await run_live_evaluation(
        session, demos=args.demos, timeout_s=args.timeout, stop=stop, rigs=args.rig or ["*"],
        output_dir=args.output, hand_marker=args.hand_marker, tolerance_s=args.tolerance, gallery=gallery)


def main(args: argparse.Namespace) -> int:
    try:
        gallery = _gallery(args, SegmenterParams().rate_hz)
    except FileFormatError as error:
        print(f"vmci evaluator: {error}", file=sys.stderr)
        return 2
    session = open_session(config_from_args(args))
    try:
        result = asyncio.run(_evaluate_until_done(args, session, gallery))
    finally:
        session.close()
    summary = result.summary()
    print(json.dumps(summary, indent=1))
    return 0 if args.demos is None or summary["demonstrations"] == args.demos else 1


def main_live(args: argparse.Namespace) -> int:
    """``vmci evaluate --live``: the evaluator with ``vmci evaluate``'s options.

    Uses ``args.rate`` (segmentation rate), ``args.margin``, ``args.hand_marker``, ``args.gallery``,
    ``args.json`` (the summary and reports, also written to ``out/evaluation``)
    and, when ``args.demos`` names demonstrations, stops after that many are
    scored (else at Ctrl-C); Zenoh options default to connecting to
    ``vmci serve`` on this host.
    """
    try:
        gallery = _gallery(args, args.rate)
    except FileFormatError as error:
        print(f"vmci evaluate: {error}", file=sys.stderr)
        return 2
    output = getattr(args, "output", None) or Path("out/evaluation")
    demos = len(args.demos) if getattr(args, "demos", None) else None
    session = open_session(config_from_args(args))

    async def evaluate() -> LiveEvaluationResult:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(signum, stop.set)
        return await run_live_evaluation(session, demos=demos, stop=stop, output_dir=output,
                                         hand_marker=args.hand_marker, sample_rate_hz=args.rate,
                                         tolerance_s=args.margin, gallery=gallery)

    try:
        result = asyncio.run(evaluate())
    finally:
        session.close()
    text = json.dumps({"summary": result.summary(), "reports": msgspec.to_builtins(result.reports)}, indent=1)
    if getattr(args, "json", None) is not None and str(args.json) != "-":
        Path(args.json).write_text(text + "\n", encoding="utf-8")
    print(text)
    return 0 if demos is None or len(result.reports) == demos else 1


if __name__ == "__main__":
    cli = argparse.ArgumentParser(prog="python -m vmci_services.programs.evaluator", description=__doc__.splitlines()[0])
    add_arguments(cli)
    raise SystemExit(main(cli.parse_args()))
