"""``vmci bench``: per-sample time and state memory of the online segmenter; ``--stream``/``--qualisys``
measure the Zenoh service path and the Qualisys bridge; ``--footprint`` what ``vmci serve`` costs a small
computer (memory, start-up, CPU), beside the code of another checkout with ``--baseline``."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from vmci_services.transport.zenoh_config import add_batch_hold_argument

DEFAULT_DATASET = Path(__file__).resolve().parents[2].parent / "shared" / "datasets" / "pick_and_place"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the result as JSON")
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET, help="folder of QTM TSV demos")
    parser.add_argument("--hours", type=float, default=1.0, help="length of the simulated stream (default 1 h)")
    parser.add_argument("--stream", action="store_true", help="500 Hz through Zenoh: latency, drops, rigs per process")
    parser.add_argument("--qualisys", action="store_true", help="60 s at 500 Hz through the QTM emulator and bridge")
    parser.add_argument("--footprint", action="store_true",
                        help="vmci serve's start-up, RSS and CPU idle and with 1 and 8 rigs, and the engine step")
    parser.add_argument("--baseline", metavar="PYTHON",
                        help="with --footprint or --stream: also measure the vmci_services of this interpreter (e.g. "
                             "an older checkout's .venv/bin/python) in the same run")
    parser.add_argument("--seconds", type=float, default=60.0,
                        help="with --footprint: seconds of each 1-rig and 8-rig run (default 60)")
    add_batch_hold_argument(parser)  # with --footprint: this code's rigs (the baseline's send each frame alone)
    parser.add_argument("--wrap", default="", metavar="COMMAND",
                        help="with --footprint: run vmci serve under this command, which must exec it, e.g. "
                             "'taskset -c 1' or 'systemd-run --scope -p MemoryMax=80M -p CPUQuota=10%%'")


def _progress(name: str, stream_s: float) -> None:
    print(f"  {name}: {stream_s / 60:.1f} min of stream", file=sys.stderr, flush=True)


def _baseline_stream_bench(python: str) -> dict:
    """``vmci bench --stream`` of another interpreter's code, right after this code's, for same-run ratios."""
    print(f"  stream bench: now the baseline, {python}", file=sys.stderr, flush=True)
    with tempfile.TemporaryDirectory() as folder:
        result = Path(folder) / "stream.json"
        subprocess.run([python, "-m", "vmci_services.cli", "bench", "--stream", "--json", str(result)], check=True,
                       stdout=subprocess.DEVNULL, cwd=folder)
        return json.loads(result.read_text())


def main(args: argparse.Namespace) -> int:
    if args.hours <= 0:
        print("vmci bench: --hours must be positive", file=sys.stderr)
        return 2
    if args.baseline is not None and not Path(args.baseline).is_file():
        print(f"vmci bench: no interpreter {args.baseline} (--baseline)", file=sys.stderr)
        return 2
    if args.footprint:
        from vmci_services.harness.footprint_bench import run_footprint_bench

        if args.seconds <= 0:
            print("vmci bench: --seconds must be positive", file=sys.stderr)
            return 2
        result = run_footprint_bench(dataset=args.dataset, baseline=args.baseline, seconds=args.seconds, wrap=args.wrap,
                                     batch_hold_s=args.batch_hold,
                                     progress=lambda line: print(f"  footprint: {line}", file=sys.stderr, flush=True))
    elif args.stream:
        from vmci_services.harness.stream_bench import main_bench as stream_main

        result = stream_main()
        if args.baseline is not None:
            result = {"this": result, "baseline": _baseline_stream_bench(args.baseline)}
    elif args.qualisys:
        from vmci_services.harness.qualisys_bench import main_bench as qualisys_main

        result = qualisys_main()
    else:
        from vmci_stream.bench.segmenter import run_engine_bench

        if not args.dataset.is_dir():
            print(f"vmci bench: no dataset folder {args.dataset} (use --dataset)", file=sys.stderr)
            return 2
        result = run_engine_bench(args.dataset, hours=args.hours, progress=_progress)
    text = json.dumps(result, indent=1)
    print(text)
    if args.json is not None:
        args.json.write_text(text)
    return 0
