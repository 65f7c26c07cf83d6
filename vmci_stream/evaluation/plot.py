"""A demonstration's segmentation as a PNG, like the paper's Fig. 8, and the names' confusion matrix.

Top: hand speed over time; bottom: hand position (x, y, z) over time; both
with the true boundaries (dashed) and the detected ones (solid). When the
decision times are given, each detected boundary is joined along the time
axis to a tick where the segmenter decided it, so the decision delay shows.
When the segments were named, each name is written on its segment.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from vmci_stream.errors import MissingExtraError

try:
    import matplotlib
except ModuleNotFoundError as missing:  # matplotlib is the plots extra: a plain install serves without it
    raise MissingExtraError("matplotlib", "plots", "the figures") from missing

matplotlib.use("Agg")  # files only: no display, no GUI toolkit

import matplotlib.pyplot as plt  # noqa: E402


def hand_speed(time_s: np.ndarray, position_mm: np.ndarray, span_s: float = 0.05) -> np.ndarray:
    """Speed in mm/s over ``span_s`` (central differences), one value per frame, NaN across occlusions.

    Over 50 ms, as at the 20 Hz segmentation rate: frame-to-frame differences at 500 Hz would show
    mostly sensor noise (0.5 mm in 2 ms is already 250 mm/s).
    """
    n = len(time_s)
    speed = np.full(n, np.nan)
    if n > 1:
        rate = (n - 1) / (time_s[-1] - time_s[0])
        half = max(1, int(round(span_s * rate / 2)))
        ahead = np.minimum(np.arange(n) + half, n - 1)
        behind = np.maximum(np.arange(n) - half, 0)
        distance = np.linalg.norm(position_mm[ahead] - position_mm[behind], axis=1)
        speed = distance / (time_s[ahead] - time_s[behind])
    return speed


def plot_segmentation(
    path: str | Path,
    time_s: ArrayLike,
    position_mm: ArrayLike,
    true_boundaries_s: Sequence[float],
    detected_boundaries_s: Sequence[float],
    title: str,
    decided_at_s: Sequence[float] | None = None,
    named_segments_s: Sequence[tuple[float, float, str]] = (),
) -> Path:
    """Write the figure to ``path`` (PNG) and return the path; ``decided_at_s[i]`` is when
    ``detected_boundaries_s[i]`` was decided (stream time); ``named_segments_s`` are
    ``(start, end, name)`` of the named segments."""
    path = Path(path)
    times = np.asarray(time_s, dtype=np.float64)
    positions = np.asarray(position_mm, dtype=np.float64).reshape(-1, 3)
    figure, (speed_axes, position_axes) = plt.subplots(2, 1, sharex=True, figsize=(10, 5.5), dpi=100)
    try:
        speed_axes.plot(times, hand_speed(times, positions), color="black", linewidth=0.8)
        speed_axes.set_ylabel("hand speed (mm/s)")
        for axis, colour in zip(range(3), ("tab:blue", "tab:orange", "tab:green")):
            position_axes.plot(times, positions[:, axis], color=colour, linewidth=0.8, label="xyz"[axis])
        position_axes.set_ylabel("hand position (mm)")
        position_axes.set_xlabel("time (s)")
        position_axes.legend(loc="upper right", ncols=3, fontsize="small")
        for axes in (speed_axes, position_axes):
            for i, t in enumerate(true_boundaries_s):
                axes.axvline(t, color="tab:green", linestyle="--", linewidth=1.0,
                             label="true" if axes is speed_axes and i == 0 else None)
            for i, t in enumerate(detected_boundaries_s):
                axes.axvline(t, color="tab:red", linewidth=1.0,
                             label="detected" if axes is speed_axes and i == 0 else None)
        if decided_at_s is not None and len(decided_at_s):
            low, high = speed_axes.get_ylim()
            level = low + 0.04 * (high - low)
            for i, (boundary, decided) in enumerate(zip(detected_boundaries_s, decided_at_s)):
                speed_axes.plot([boundary, decided], [level, level], color="tab:red", linewidth=2.0, alpha=0.5)
                speed_axes.plot([decided], [level], marker="|", markersize=12, color="tab:red",
                                label="decided" if i == 0 else None)
        for start, end, name in named_segments_s:
            # Vertical, at the segment's middle just under the top: names are longer than most segments are wide.
            position_axes.text((start + end) / 2, 0.97, name.replace("_", " "),
                               transform=position_axes.get_xaxis_transform(), rotation=90, ha="center", va="top", fontsize="x-small", color="tab:red")
        if len(true_boundaries_s) or len(detected_boundaries_s):
            speed_axes.legend(loc="upper right", fontsize="small")
        speed_axes.set_title(title)
    except BaseException:
        plt.close(figure)
        raise
    return _save(figure, path)


def plot_confusion(path: str | Path, table: dict[str, dict[str, int]], title: str) -> Path:
    """The confusion matrix (rows: true class, columns: predicted) as a PNG, counts written in the cells."""
    path = Path(path)
    rows = list(table)
    columns = list(next(iter(table.values()))) if table else []
    counts = np.array([[table[r].get(c, 0) for c in columns] for r in rows], dtype=float).reshape(len(rows), -1)
    figure, axes = plt.subplots(figsize=(1.2 + 0.9 * max(len(columns), 1), 1.5 + 0.6 * max(len(rows), 1)), dpi=100)
    try:
        share = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1)
        axes.imshow(share, cmap="Blues", vmin=0, vmax=1, aspect="auto")
        for i in range(len(rows)):
            for j in range(len(columns)):
                if counts[i, j]:
                    axes.text(j, i, f"{int(counts[i, j])}", ha="center", va="center",
                              color="white" if share[i, j] > 0.5 else "black")
        axes.set_xticks(range(len(columns)), [c.replace("_", " ") for c in columns], rotation=45, ha="right",
                        fontsize="small")
        axes.set_yticks(range(len(rows)), [r.replace("_", " ") for r in rows], fontsize="small")
        axes.set_xlabel("named")
        axes.set_ylabel("labelled")
        axes.set_title(title)
    except BaseException:
        plt.close(figure)
        raise
    return _save(figure, path)


def _save(figure: plt.Figure, path: Path) -> Path:
    """Lay out, write as PNG (creating the folder) and close the figure, whatever happens."""
    try:
        figure.tight_layout()
        path.parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(path, format="png")
    finally:
        plt.close(figure)
    return path


def plot_log_probability(path: str | Path, traces: dict, title: str) -> Path:
    """The chains' joint log-probability per sweep (``report["bparhmm"]["log_probability"]``), one line each:
    whether the chains converged is easier seen than read."""
    path = Path(path)
    figure, axes = plt.subplots(figsize=(8, 4.5), dpi=100)
    try:
        chains = np.asarray(traces["chains"], dtype=np.float64)
        for chain, values in enumerate(chains):
            axes.plot(traces["iteration"], values, linewidth=0.8, label=f"chain {chain}")
        # The first sweeps start far below: show the range the chains settle in.
        settled = chains[:, chains.shape[1] // 10:]
        low, high = float(settled.min()), float(chains.max())
        axes.set_ylim(low - 0.1 * (high - low + 1), high + 0.05 * (high - low + 1))
        axes.set_xlabel("Gibbs sweep")
        axes.set_ylabel("joint log-probability")
        axes.set_title(title)
        axes.legend(loc="lower right", fontsize="small")
    except BaseException:
        plt.close(figure)
        raise
    return _save(figure, path)
