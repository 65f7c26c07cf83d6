"""Fearnhead & Liu's online Viterbi recursion, exact and plain: every (j, q) at every step, no filter.

The equations of docs/design.md §2 (the model), with samples counted from 0 (``y_{j+1:t}`` is samples
``j .. t-1``, so ``P_t^MAP`` is the best segmentation of the first t samples that ends a segment at t)::

    log P_t(j, q) = (t - j - 1) log(1 - p) + log p(y_{j+1:t} | q) + log(1/Q) + log P_j^MAP
    log P_t^MAP   = max_{j,q} log P_t(j, q) + log p

The engine's two limits on a segment's length restrict j: ``min_length <= t - j <= max_length``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from vmci_stream.model.evidence import reference_log_evidence
from vmci_stream.model.hypotheses import ModelPriors


class MapStep(NamedTuple):
    """``log P_t^MAP`` and its maximiser (j, q), q counted from 0."""

    log_map: float
    start: int
    model: int


def log_evidence(priors: ModelPriors, bells: np.ndarray, positions: np.ndarray, speeds: np.ndarray,
                 starts: range, t: int, goal_frame: bool) -> np.ndarray:
    """``log p(y_{j+1:t} | q)`` of every j in ``starts`` (rows) and q (columns), from each segment's design
    matrices: AR(1) positions (centred on the newest sample when ``goal_frame``) plus speeds on bell q,
    ``bells[q, n, :n]``; a negative bell weight is -inf. One call of the equation for all segments."""
    Q = bells.shape[0] if priors.speed is not None else 1
    goal = positions[t - 1] if goal_frame else np.zeros(positions.shape[1])
    regressors = np.vstack([positions[:1], positions[:-1]]) - goal
    lengths = np.array([t - j for j in starts])
    H = [regressors[j:t] for j in starts]
    Y = [positions[j:t] - goal for j in starts]
    log_p, _ = reference_log_evidence(priors.position, np.array([h.T @ h for h in H]),
                                      np.array([h.T @ y for h, y in zip(H, Y)]), np.array([y.T @ y for y in Y]),
                                      lengths)
    if priors.speed is None:
        return log_p[:, None]
    Hv = [[np.column_stack([bells[q, t - j, : t - j], np.ones(t - j)]) for q in range(Q)] for j in starts]
    Yv = [speeds[j:t, None] for j in starts]
    log_v, weights = reference_log_evidence(
        priors.speed, np.array([[h.T @ h for h in row] for row in Hv]),
        np.array([[h.T @ y for h in row] for row, y in zip(Hv, Yv)]),
        np.array([[y.T @ y] * Q for y in Yv]), np.repeat(lengths[:, None], Q, axis=1))
    return np.where(weights[..., 0, 0] >= 0, log_p[:, None] + log_v, -math.inf)


def viterbi_map(priors: ModelPriors, bells: np.ndarray, positions: np.ndarray, speeds: np.ndarray, *, hazard: float,
                min_length: int, max_length: int, goal_frame: bool) -> list[MapStep]:
    """``P_t^MAP`` for t = 0 .. T. ``log P_0^MAP = log(1/Q)``, as in the published implementation; ties, and
    a step where every (j, q) is -inf, go to the smallest j, then the smallest q."""
    Q = bells.shape[0] if priors.speed is not None else 1
    steps = [MapStep(math.log(1 / Q), 0, 0)]
    for t in range(1, len(positions) + 1):
        starts = range(max(0, t - max_length), t - min_length + 1)
        best = MapStep(-math.inf, starts.start, 0)
        if starts:
            evidence = log_evidence(priors, bells, positions, speeds, starts, t, goal_frame)
            for j, row in zip(starts, evidence.tolist()):
                for q in range(Q):
                    log_p = (t - j - 1) * math.log(1 - hazard) + row[q] + math.log(1 / Q) + steps[j].log_map
                    if log_p > best.log_map:
                        best = MapStep(log_p, j, q)
        steps.append(best._replace(log_map=best.log_map + math.log(hazard)))
    return steps


def traceback(steps: list[MapStep]) -> list[int]:
    """The change points of the MAP segmentation of all samples, after the first and before the end, ascending."""
    change_points = []
    c = steps[-1].start
    while c > 0:
        change_points.append(c)
        c = steps[c].start
    return change_points[::-1]
