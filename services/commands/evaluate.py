"""``vmci evaluate``: segment labelled demonstrations and score them with the paper protocol."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Callable
from pathlib import Path

import msgspec

from vmci_services.transport.zenoh_config import add_zenoh_arguments
from vmci_stream.errors import InputError
from vmci_stream.evaluation.batch import BatchSettings
from vmci_stream.evaluation.demos import evaluate_demos, format_table
from vmci_stream.evaluation.occlusion import Occlusion
from vmci_stream.evaluation.report import DemoResult, EvaluationProtocol
from vmci_stream.evaluation.sweep import SELECTIONS, parse_sweep, parse_value, run_sweep
from vmci_stream.evaluation.table import format_paper_table, read_reports, run_table
from vmci_stream.labelling.gallery import check_rate, read_gallery
from vmci_stream.model.forecast import ForecastParams
from vmci_stream.params import DEFAULT_PARAMS, SegmenterParams

# The command's defaults are the library's: one home each.
_PROTOCOL = EvaluationProtocol()
_BATCH = BatchSettings()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("demos", nargs="*", type=Path, metavar="DEMO.tsv",
                        help="QTM TSV exports; labels are read from <stem>_manually_segmented.json beside each")
    parser.add_argument("--method", choices=["vmci", "mci", "locmin", "bparhmm", "probs"], default="vmci",
                        help="bparhmm and probs are the paper's batch baselines (offline, slow: minutes)")
    parser.add_argument("--offline", action="store_true",
                        help="whole-recording preprocessing and priors of the published implementation (not causal)")
    parser.add_argument("--rate", type=float, default=DEFAULT_PARAMS.rate_hz, metavar="HZ",
                        help="segmentation rate (default %(default)g)")
    parser.add_argument("--margin", type=float, default=_PROTOCOL.margin_s, metavar="S",
                        help="true-positive margin (default %(default)g s)")
    parser.add_argument("--window", type=float, default=_PROTOCOL.locmin_window_s, metavar="S",
                        help="locMin window (default %(default)g s)")
    parser.add_argument("--hand-marker", default=_PROTOCOL.hand_marker, metavar="NAME",
                        help="the marker segmented as the hand (default '%(default)s'); a name the files do not "
                             "have is refused with the names they have")
    parser.add_argument("--resample-to", type=float, metavar="HZ",
                        help="resample each demonstration (and its labels) to this capture rate before segmenting "
                             "it, e.g. 240 (an integer multiple of the segmentation rate) against 250 (none): what "
                             "the signal path at a rate costs (the report's resampled_to_hz)")
    parser.add_argument("--particles", type=int, default=DEFAULT_PARAMS.particles,
                        help="particles N; 0 keeps all (exact MAP) (default %(default)s)")
    parser.add_argument("--seed", type=int, default=DEFAULT_PARAMS.seed,
                        help="the particle filter's seed, and the occlusions' (default %(default)s)")
    parser.add_argument("--occlude", metavar="FRACTION:MIN_S:MAX_S",
                        help="hide the hand in bursts before segmenting: FRACTION of each demonstration's frames, in "
                             "bursts of MIN_S to MAX_S seconds drawn from --seed (e.g. 0.05:0.1:0.3); vmci and mci")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="set a segmenter parameter (JSON value or plain string), e.g. decision_lag_s=null "
                             "(the agreement rule), priors=warmup, speed_profile=rbf, position_frame=origin; repeatable")
    parser.add_argument("--sweep", action="append", default=[], metavar="NAME=V1,V2,...",
                        help="evaluate every combination of these parameter values (repeatable) and choose one by "
                             "leave-one-subject-out: the report's 'sweep'")
    parser.add_argument("--select", default="f1", choices=SELECTIONS,
                        help="with --sweep: what the choice maximises, mean F1 or F1 within B s of the labelled "
                             "boundary (default %(default)s)")
    parser.add_argument("--forecast", action="append", default=[], metavar="NAME=VALUE",
                        help="set a parameter of the segment-end forecast scored in the report's 'forecast' block "
                             "(vmci_stream.model.forecast.ForecastParams), e.g. peaks=[0.25,0.5,0.75]; repeatable")
    parser.add_argument("--tentative", action="store_true",
                        help="also announce tentative change points and report how early they come")
    parser.add_argument("--compare-exact", action="store_true",
                        help="also run with the filter off and report whether the filter kept the exact MAP")
    parser.add_argument("--gallery", type=Path, metavar="GALLERY.json",
                        help="also name each building block (1-NN against this gallery, from `vmci gallery`) and "
                             "score the names: the report's 'labels'")
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the full report as JSON ('-' for stdout)")
    batch = parser.add_argument_group("batch baselines (--method bparhmm|probs, --table)")
    batch.add_argument("--bparhmm-iterations", type=int, default=_BATCH.bparhmm_iterations, metavar="N",
                       help="Gibbs sweeps per BP-AR-HMM chain (default %(default)s, the paper's)")
    batch.add_argument("--chains", type=int, default=_BATCH.chains, metavar="N",
                       help="BP-AR-HMM chains (default %(default)s)")
    batch.add_argument("--probs-iterations", type=int, default=_BATCH.probs_iterations, metavar="N",
                       help="ProbS EM iterations at most (default %(default)s, the paper's)")
    batch.add_argument("--traces", type=Path, metavar="PNG",
                       help="with --method bparhmm: write the chains' log-probability traces as a figure")
    batch.add_argument("--table", action="store_true",
                       help="run every method and print the paper's Table 3 beside ours (--json: all reports)")
    batch.add_argument("--reuse", type=Path, action="append", default=[], metavar="REPORT.json",
                       help="with --table: take a method's row from this earlier --json report (or table) of the "
                            "same demos instead of running it again; repeatable, a later one wins")
    live = parser.add_argument_group("live (--live: score the segment events of a running `vmci serve` over Zenoh)")
    live.add_argument("--live", action="store_true", help="score events arriving over Zenoh instead of segmenting")
    live.add_argument("--output", type=Path, help="folder of the per-demo JSON + PNG reports (default out/evaluation)")
    add_zenoh_arguments(parser, "connects")


def parse_params(assignments: list[str]) -> dict[str, object]:
    """``NAME=VALUE`` pairs; VALUE is read as JSON when it parses, else taken as a string."""
    values: dict[str, object] = {}
    for assignment in assignments:
        name, sep, text = assignment.partition("=")
        if not sep or not name:
            raise InputError(f"--param wants NAME=VALUE, got {assignment!r}")
        values[name] = parse_value(text)
    return values


def _progress(i: int, total: int, result: DemoResult) -> None:
    print(f"[{i}/{total}] {result.name}: F1 {result.score.f1:.3f} ({result.seconds:.2f} s)", file=sys.stderr, flush=True)


def _log(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _plot_traces(args: argparse.Namespace, report: dict) -> None:
    from vmci_stream.evaluation.plot import plot_log_probability  # matplotlib only where a figure is drawn

    plot_log_probability(args.traces, report["bparhmm"]["log_probability"],
                         f"BP-AR-HMM: {args.chains} chains, {args.bparhmm_iterations} sweeps, "
                         f"{len(args.demos)} demonstrations (seed {args.seed})")
    print(f"wrote {args.traces}", file=sys.stderr)


def _table(args: argparse.Namespace, protocol: EvaluationProtocol, batch: BatchSettings) -> int:
    reuse = [report for path in args.reuse for report in read_reports(path)]
    table = run_table(args.demos, protocol=protocol, batch=batch, progress=_progress, log=_log, reuse=reuse)
    if args.traces is not None:
        _plot_traces(args, next(report for report in table["reports"] if report["method"] == "bparhmm"))
    return _write(args, table, format_paper_table)


def _sweep(args: argparse.Namespace, protocol: EvaluationProtocol, base: dict[str, object]) -> int:
    if args.method not in ("vmci", "mci") or args.compare_exact or args.gallery is not None:
        print("vmci evaluate: --sweep runs --method vmci or mci, without --compare-exact or --gallery",
              file=sys.stderr)
        return 2
    # Every point is checked before the first runs: a bad value late in the grid must not cost the ones before.
    # A combination the rules between settings refuse (a decision lag below the shortest segment) is skipped.
    grid, points, skipped = [], [], []
    for overrides in parse_sweep(args.sweep):
        try:
            points.append(msgspec.convert({**base, **overrides}, SegmenterParams))
            grid.append(overrides)
        except msgspec.ValidationError as error:
            skipped.append({"params": overrides, "reason": str(error)})
            print(f"vmci evaluate: --sweep skips {overrides}: {error}", file=sys.stderr)
    if not grid:
        print("vmci evaluate: --sweep has no valid combination", file=sys.stderr)
        return 2

    def evaluate(overrides: dict[str, object]) -> dict:
        params = points[grid.index(overrides)]
        return evaluate_demos(args.demos, args.method, online=not args.offline,
                              protocol=dataclasses.replace(protocol, params=params))

    def progress(i: int, total: int, overrides: dict[str, object], point: dict) -> None:
        print(f"[{i}/{total}] {overrides}: {args.select} {point['all']:.3f}", file=sys.stderr, flush=True)

    return _write(args, {"sweep": {**run_sweep(grid, evaluate, args.select, progress), "skipped": skipped}},
                  _format_sweep)


def _format_sweep(result: dict) -> str:
    sweep = result["sweep"]
    lines = [f"{point['params']}: {sweep['select']} {point['all']:.3f} "
             + " ".join(f"{s} {v:.3f}" for s, v in point["subjects"].items()) for point in sweep["grid"]]
    lines.append(f"best on all: {sweep['best']} ({sweep['best_score']:.3f})")
    lines += [f"held out {s}: chosen {e['chosen']} on the others ({e['others']:.3f}), {e['held_out']:.3f} on {s}"
              for s, e in sweep["leave_one_subject_out"].items()]
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    if args.live:
        from vmci_services.programs.evaluator import main_live

        return main_live(args)
    if not args.demos:
        print("vmci evaluate: give at least one DEMO.tsv", file=sys.stderr)
        return 2
    if args.traces is not None and args.method != "bparhmm" and not args.table:
        print("vmci evaluate: --traces needs --method bparhmm or --table", file=sys.stderr)
        return 2
    if args.reuse and not args.table:
        print("vmci evaluate: --reuse needs --table", file=sys.stderr)
        return 2
    if args.traces is not None:  # where matplotlib is absent, say so now rather than after the sweeps
        import vmci_stream.evaluation.plot  # noqa: F401
    try:
        # What constructing one does (ValidatedStruct): convert checks every field, --param's JSON values too.
        flags = {"particles": args.particles or None, "seed": args.seed, "rate_hz": args.rate,
                 "tentative": args.tentative}
        params = msgspec.convert({**flags, **parse_params(args.param)}, SegmenterParams)
        occlusion = None if args.occlude is None else Occlusion.parse(args.occlude)
        forecast = msgspec.convert(parse_params(args.forecast), ForecastParams)
        protocol = EvaluationProtocol(params, args.hand_marker, args.margin, args.window, occlusion, args.seed,
                                      forecast=forecast)
        gallery = None if args.gallery is None else check_rate(read_gallery(args.gallery), params.rate_hz, args.gallery)
        batch = BatchSettings(seed=args.seed, bparhmm_iterations=args.bparhmm_iterations, chains=args.chains,
                              probs_iterations=args.probs_iterations)
        if args.table:
            if args.resample_to is not None:
                raise InputError("--resample-to is for one method's evaluation, not --table")
            return _table(args, protocol, batch)
        if args.sweep:
            return _sweep(args, protocol, {**flags, **parse_params(args.param)})
        report = evaluate_demos(args.demos, args.method, online=not args.offline,
                                protocol=protocol, progress=_progress,
                                compare_exact=args.compare_exact, gallery=gallery, batch=batch, log=_log,
                                resample_to_hz=args.resample_to)
        if args.traces is not None:
            _plot_traces(args, report)
    except (InputError, KeyError, OSError, ValueError) as error:
        # A KeyError's text is its argument quoted: the message alone reads as the others do.
        print(f"vmci evaluate: {error.args[0] if isinstance(error, KeyError) else error}", file=sys.stderr)
        return 2
    return _write(args, report, format_table)


def _write(args: argparse.Namespace, result: dict, formatted: Callable[[dict], str]) -> int:
    """The result as JSON on stdout (``--json -``), or as a table on stdout and JSON in ``--json PATH``."""
    if args.json is not None and str(args.json) == "-":
        json.dump(result, sys.stdout, indent=1)
        print()
        return 0
    print(formatted(result))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1))
        print(f"wrote {args.json}", file=sys.stderr)
    return 0
