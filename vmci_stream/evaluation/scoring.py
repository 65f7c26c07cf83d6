"""The paper's evaluation protocol (pick-and-place, Table 3), exactly as ``shared/reference`` defines it.

Ground truth: every labelled start and end frame, deduplicated and sorted,
mapped to segmentation-rate samples as ``round(F / k) - round(F_0 / k)`` (k the
source frames per sample: 3 from 60 Hz, 12.5 from 250 Hz), last one minus 1. Sequence start and end are not scored.
A detection within the tolerance of a true point is a true positive; pairs
are matched greedily, nearest first, each point at most once.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from vmci_stream.io.labels import LabelSegment, change_point_frames

if TYPE_CHECKING:
    from vmci_stream.wire.messages import DemoScore


@dataclass(frozen=True, slots=True)
class Score:
    tp: int
    fp: int
    fn: int
    precision: float
    recall: float
    f1: float
    matches: tuple[tuple[int, int], ...]


def ground_truth_indices(segments: Sequence[LabelSegment], first_frame: int, decimation: float) -> list[int]:
    """True change points in segmentation-rate samples (including sequence start and end)."""
    frames = change_point_frames(list(segments))
    if not frames:
        return []
    # Python's round() is round-half-even; exact halves cannot occur for k = 3 and integer frames
    # beyond 1.5, and numpy's rint agrees with it, so the protocol's "round to nearest" is met.
    truth = [int(np.rint(f / decimation)) - int(np.rint(first_frame / decimation)) for f in frames]
    truth[-1] -= 1
    return truth


def inner(points: Sequence[int]) -> list[int]:
    """Drop the sequence start and end (the first and last entry)."""
    return list(points[1:-1])


def score_detections(detected: Sequence[int], truth: Sequence[int], tolerance: int) -> Score:
    """Greedy nearest one-to-one matching within ``tolerance`` samples (both lists already inner).

    Examples
    --------
    >>> score_detections([10, 30], [12, 50], tolerance=6).f1
    0.5
    """
    pairs = sorted(
        (abs(d - g), gi, di)
        for gi, g in enumerate(truth)
        for di, d in enumerate(detected)
        if abs(d - g) <= tolerance
    )
    used_truth: set[int] = set()
    used_detected: set[int] = set()
    matches = []
    for _, gi, di in pairs:
        if gi in used_truth or di in used_detected:
            continue
        used_truth.add(gi)
        used_detected.add(di)
        matches.append((detected[di], truth[gi]))
    tp = len(matches)
    fp = len(detected) - tp
    fn = len(truth) - tp
    precision = tp / (tp + fp) if detected else 0.0
    recall = tp / (tp + fn) if truth else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return Score(tp, fp, fn, precision, recall, f1, tuple(matches))


def mean_scores(scores: Sequence[Score | DemoScore]) -> dict[str, float]:
    """Arithmetic mean of the per-demonstration counts and ratios (F1 averaged, not recomputed); of scores
    computed here or received in evaluation reports alike."""
    if not scores:
        return {key: 0.0 for key in ("tp", "fp", "fn", "precision", "recall", "f1")}
    return {key: float(np.mean([getattr(s, key) for s in scores])) for key in ("tp", "fp", "fn", "precision", "recall", "f1")}


def pooled_scores(scores: Sequence[Score | DemoScore]) -> dict[str, float]:
    """Counts summed over the demonstrations, ratios computed from the sums."""
    tp, fp, fn = (sum(getattr(s, key) for s in scores) for key in ("tp", "fp", "fn"))
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"tp": tp, "fp": fp, "fn": fn, "precision": precision, "recall": recall, "f1": f1}


def delay_summary(delays_s: Sequence[float]) -> dict[str, float | None]:
    """Median, 90th percentile and maximum detection delay (None when there is no true positive)."""
    if not delays_s:
        return {"median": None, "p90": None, "max": None}
    values = np.asarray(delays_s, dtype=np.float64)
    return {"median": float(np.median(values)), "p90": float(np.percentile(values, 90)), "max": float(values.max())}


DECISION_DEADLINES_S = (0.25, 0.5, 1.0, 2.0, math.inf)
"""Deadlines of ``f1_at_delay``: a robot controller acts within a fraction of a second, or never."""


def deadline_key(deadline_s: float) -> str:
    """``"0.5"``, ``"1"``, ``"inf"``: the keys of ``f1_at_delay`` in reports."""
    return "inf" if math.isinf(deadline_s) else f"{deadline_s:g}"


def f1_at_delay(
    decisions: Sequence[tuple[int, float]],
    truth: Sequence[int],
    tolerance: int,
    deadlines_s: Sequence[float] = DECISION_DEADLINES_S,
) -> dict[str, float]:
    """F1 when only the change points decided within each deadline count (both lists already inner).

    ``decisions`` are ``(sample_index, delay_s)`` pairs: the final change point and how much
    stream time passed between it and the decision. Later ones are dropped before scoring.

    Examples
    --------
    >>> f1_at_delay([(10, 0.2), (30, 1.5)], [12, 31], tolerance=6, deadlines_s=(0.5, math.inf))
    {'0.5': 0.6666666666666666, 'inf': 1.0}
    """
    return {
        deadline_key(deadline): score_detections([k for k, delay in decisions if delay <= deadline], truth, tolerance).f1
        for deadline in deadlines_s
    }


LABEL_DEADLINES_S = (0.1, 0.15, 0.2, 0.25, 0.3, 0.5, 1.0, math.inf)
"""Deadlines of ``f1_at_deadline``, counted from the human's movement boundary (the label): what a robot
controller that must react within a hand-over's fraction of a second lives by."""


def after_boundary_s(decisions: Sequence[tuple[int, float]], truth: Sequence[int], tolerance: int,
                     rate_hz: float) -> list[tuple[int, float, bool]]:
    """Each decision ``(sample_index, delay_s)`` (``delay_s`` from its reported boundary to its emission) as
    ``(sample_index, seconds, matched)``: how long after the labelled boundary it matches (the protocol's
    matching) it was emitted, or, matching none, after its own reported boundary.

    Examples
    --------
    A boundary reported 2 samples (0.1 s at 20 Hz) after the label, and decided 0.2 s after that:

    >>> after_boundary_s([(12, 0.2), (40, 0.1)], [10], tolerance=6, rate_hz=20.0)
    [(12, 0.30000000000000004, True), (40, 0.1, False)]
    """
    matched = dict(score_detections([k for k, _ in decisions], truth, tolerance).matches)
    return [(k, (k - matched.get(k, k)) / rate_hz + delay, k in matched) for k, delay in decisions]


def f1_at_deadline(decisions: Sequence[tuple[int, float]], truth: Sequence[int], tolerance: int, rate_hz: float,
                   deadlines_s: Sequence[float] = LABEL_DEADLINES_S) -> dict[str, float]:
    """F1 when only the change points emitted within each deadline of the labelled boundary they match (of
    their own reported boundary, matching none) count (both lists already inner).

    Examples
    --------
    >>> f1_at_deadline([(12, 0.2)], [10], tolerance=6, rate_hz=20.0, deadlines_s=(0.25, 0.3, math.inf))
    {'0.25': 0.0, '0.3': 1.0, 'inf': 1.0}
    """
    timed = after_boundary_s(decisions, truth, tolerance, rate_hz)
    # A nanosecond's grace: a delay of samples over the rate plus seconds is a sum of floats (2/20 + 0.2).
    return {
        deadline_key(deadline): score_detections([k for k, seconds, _ in timed if seconds <= deadline + 1e-9],
                                                 truth, tolerance).f1
        for deadline in deadlines_s
    }


def label_delays_s(decisions: Sequence[tuple[int, float]], truth: Sequence[int], tolerance: int,
                   rate_hz: float) -> list[float]:
    """Emission time minus the matched label's time, for each decision that matches a label."""
    return [seconds for _, seconds, matched in after_boundary_s(decisions, truth, tolerance, rate_hz) if matched]
