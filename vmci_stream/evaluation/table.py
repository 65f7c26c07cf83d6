"""The paper's Table 3 (pick-and-place) beside ours: every method the project has, on the same demonstrations.

The paper's values are its mean F1 per method (Senger et al. 2014 / Gutzeit et al., Table 3, as quoted in
the project's issue 13). Its TP and FP columns are not quoted there, so they are printed as ``-``
instead of being guessed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from vmci_stream.errors import FileFormatError
from vmci_stream.evaluation.batch import BatchSettings
from vmci_stream.evaluation.demos import Method, evaluate_demos
from vmci_stream.evaluation.report import DemoResult, EvaluationProtocol
from vmci_stream.io.files import read_json_file

MAX_REPORT_BYTES = 16 << 20
"""The largest earlier report read (``vmci evaluate --table --reuse``): one of two demonstrations is 4 kB."""
_ROW_FIELDS = ("f1", "tp", "fp", "fn", "precision", "recall")


@dataclass(frozen=True)
class TableRow:
    """One method as ``vmci evaluate`` runs it, and what the paper reports for it."""

    label: str
    method: Method
    online: bool
    command: str
    paper_f1: float | None


TABLE_3: tuple[TableRow, ...] = (
    TableRow("vMCI, online and causal", "vmci", True, "vmci evaluate DEMOS", 0.67),
    TableRow("vMCI, published (offline)", "vmci", False, "vmci evaluate --offline DEMOS", 0.67),
    TableRow("MCI, online", "mci", True, "vmci evaluate --method mci DEMOS", 0.60),
    TableRow("MCI, published (offline)", "mci", False, "vmci evaluate --offline --method mci DEMOS", 0.60),
    TableRow("locMin 0.2 s", "locmin", True, "vmci evaluate --method locmin DEMOS", 0.79),
    TableRow("BP-AR-HMM", "bparhmm", False, "vmci evaluate --method bparhmm DEMOS", 0.52),
    TableRow("ProbS", "probs", False, "vmci evaluate --method probs DEMOS", 0.32),
)


def run_table(
    tsv_paths: Sequence[str | Path],
    *,
    protocol: EvaluationProtocol = EvaluationProtocol(),
    batch: BatchSettings = BatchSettings(),
    progress: Callable[[int, int, DemoResult], None] | None = None,
    log: Callable[[str], None] | None = None,
    reuse: Sequence[dict] = (),
) -> dict:
    """Every row of ``TABLE_3`` on the demonstrations; ``{"rows": [...], "reports": [...]}``.

    A report in ``reuse`` (of ``vmci evaluate --json``) stands for its row when its method, its online
    flag and its demonstrations are the row's, so a 20-minute batch run need not be repeated; of several,
    the last one given.
    """
    names = [Path(path).stem for path in tsv_paths]
    rows, reports = [], []
    for row in TABLE_3:
        earlier = [r for r in reuse if r["method"] == row.method and r["online"] == row.online
                   and [demo["name"] for demo in r["demos"]] == names]
        if log is not None:
            log(f"table: {row.label}" + (" (from an earlier report)" if earlier else ""))
        report = earlier[-1] if earlier else evaluate_demos(
            tsv_paths, row.method, online=row.online, protocol=protocol, progress=progress,
            batch=batch, log=log)
        mean = report["mean"]
        rows.append({"method": row.label, "command": row.command, "paper_f1": row.paper_f1,
                     "f1": mean["f1"], "tp": mean["tp"], "fp": mean["fp"], "fn": mean["fn"],
                     "precision": mean["precision"], "recall": mean["recall"], "seconds": report["seconds"],
                     "reused": bool(earlier)})
        reports.append(report)
    return {"demos": [str(path) for path in tsv_paths], "rows": rows, "reports": reports}


def read_reports(path: str | Path) -> list[dict]:
    """The reports of an earlier ``vmci evaluate --json`` (a report, or a table of them) for ``run_table``'s
    ``reuse``: read within :data:`MAX_REPORT_BYTES`, and each checked for what a row takes from it, so that
    any other JSON is a :class:`FileFormatError` naming the file, not a TypeError halfway through a table."""
    loaded = read_json_file(path, "report", MAX_REPORT_BYTES)
    reports = loaded["reports"] if isinstance(loaded, dict) and "reports" in loaded else [loaded]
    if not isinstance(reports, list) or not all(_is_report(report) for report in reports):
        raise FileFormatError(path, "not a report of `vmci evaluate --json` (method, online, demos with their "
                                    f"names, seconds, and a mean of {', '.join(_ROW_FIELDS)})")
    return reports


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _is_report(report: object) -> bool:
    if not isinstance(report, dict):
        return False
    demos, mean = report.get("demos"), report.get("mean")
    return (isinstance(report.get("method"), str) and isinstance(report.get("online"), bool)
            and isinstance(demos, list) and all(isinstance(demo, dict) and isinstance(demo.get("name"), str)
                                                for demo in demos)
            and _is_number(report.get("seconds"))
            and isinstance(mean, dict) and all(_is_number(mean.get(field)) for field in _ROW_FIELDS))


def format_paper_table(table: dict) -> str:
    """The rows side by side: mean F1, TP, FP per method, the paper's value beside ours."""
    lines = [f"{'method':<28} {'paper F1':>8} {'F1':>6} {'TP':>5} {'FP':>5} {'FN':>5} {'P':>6} {'R':>6} {'s':>7}"]
    for row in table["rows"]:
        paper = "-" if row["paper_f1"] is None else f"{row['paper_f1']:.2f}"
        lines.append(f"{row['method']:<28} {paper:>8} {row['f1']:>6.3f} {row['tp']:>5.2f} {row['fp']:>5.2f} "
                     f"{row['fn']:>5.2f} {row['precision']:>6.3f} {row['recall']:>6.3f} {row['seconds']:>7.1f}")
    lines.append(f"mean per demonstration over {len(table['demos'])} demonstrations; the paper's TP and FP: -"
                 " (not quoted)")
    return "\n".join(lines)
