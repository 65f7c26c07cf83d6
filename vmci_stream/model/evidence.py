"""Conjugate model evidence of vMCI's two segment models, vectorised over many segments.

Both models are Bayesian linear regressions ``Y = H B + E`` with a matrix-normal
prior ``B ~ MN(0, D, Sigma)`` and ``Sigma ~ IW(nu, S)``; their log marginal
likelihood depends on the segment only through the sufficient statistics
``H'H``, ``H'Y``, ``Y'Y`` and ``n`` (docs/design.md §2, the model):

    log p(Y) = -(n d / 2) log(pi) + (d / 2)(log|M| - log|D|)
               + (nu / 2) log|S| - ((n + nu) / 2) log|S + Y'PY|
               + log Gamma_d((n + nu) / 2) - log Gamma_d(nu / 2)
    M = (H'H + D^-1)^-1,   Y'PY = Y'Y - (H'Y)' M (H'Y)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import overload

import numpy as np

from vmci_stream.params import SpeedPeaks, SpeedProfile
from vmci_stream.validated import checked

LOG_PI = float(np.log(np.pi))

# math.lgamma rather than scipy.special.gammaln: importing scipy.special costs the serving path
# about half a second and tens of MB, and the evidence needs lgamma only on tables built once.
_lgamma = np.frompyfunc(math.lgamma, 1, 1)


@overload
def log_multivariate_gamma(a: float, d: int) -> float: ...
@overload
def log_multivariate_gamma(a: np.ndarray, d: int) -> np.ndarray: ...
def log_multivariate_gamma(a: float | np.ndarray, d: int) -> float | np.ndarray:
    """``log Gamma_d(a) = d(d-1)/4 log(pi) + sum_i lgamma(a + (1 - i)/2)``."""
    a = np.asarray(a, dtype=np.float64)
    return d * (d - 1) / 4 * LOG_PI + sum(np.asarray(_lgamma(a + (1 - i) / 2), dtype=np.float64) for i in range(1, d + 1))


@dataclass(frozen=True)
class RegressionPrior:
    """Matrix-normal / inverse-Wishart prior of one segment model (``D`` m x m, ``S`` d x d)."""

    D: np.ndarray
    nu: float
    S: np.ndarray

    def __post_init__(self) -> None:
        D, S = np.atleast_2d(self.D).astype(np.float64), np.atleast_2d(self.S).astype(np.float64)
        for name, matrix in (("D", D), ("S", S)):
            if matrix.shape[0] != matrix.shape[1] or not np.all(np.isfinite(matrix)):
                raise ValueError(f"prior {name} must be a finite square matrix, got {matrix!r}")
            if np.any(np.linalg.eigvalsh(matrix) <= 0):
                raise ValueError(f"prior {name} must be positive definite, got {matrix!r}")
        d = S.shape[0]
        if not self.nu > d - 1:
            raise ValueError(f"prior nu must exceed d - 1 = {d - 1}, got {self.nu}")
        object.__setattr__(self, "D", D)
        object.__setattr__(self, "S", S)

    @property
    def d(self) -> int:
        return self.S.shape[0]

    @property
    def D_inv(self) -> np.ndarray:
        return np.linalg.inv(self.D)

    def constant(self) -> float:
        """Terms of the evidence that do not depend on the segment."""
        d = self.d
        return float(
            -d / 2 * np.linalg.slogdet(self.D)[1]
            + self.nu / 2 * np.linalg.slogdet(self.S)[1]
            - log_multivariate_gamma(self.nu / 2, d)
        )


def reference_log_evidence(
    prior: RegressionPrior,
    HH: np.ndarray,
    HY: np.ndarray,
    YY: np.ndarray,
    n: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Log marginal likelihood and posterior mean weights of many segments at once: the slow reference.

    Straight from the equation (a solve and two ``slogdet`` per segment). The engine does not
    call it: :class:`~vmci_stream.model.hypotheses.HypothesisSet` gets the same numbers from one
    Cholesky factor of each start's joint moment matrix and running sums, and the tests check
    that fast path against this function (and this function against the published implementation).

    Parameters
    ----------
    prior
        The model's prior.
    HH, HY, YY
        Sufficient statistics with leading batch axes: ``(..., m, m)``, ``(..., m, d)``, ``(..., d, d)``.
    n
        Segment lengths, shape ``(...)``.

    Returns
    -------
    log_p, weights
        ``log p(Y)`` of shape ``(...)`` and the posterior mean ``M H'Y`` of shape ``(..., m, d)``.

    Examples
    --------
    >>> import numpy as np
    >>> prior = RegressionPrior(D=np.eye(1), nu=3.0, S=np.eye(1))
    >>> H = np.ones((4, 1)); Y = np.array([[1.0], [1.2], [0.9], [1.1]])
    >>> log_p, w = reference_log_evidence(prior, H.T @ H, H.T @ Y, Y.T @ Y, np.array(4))
    >>> round(float(w[0, 0]), 3)
    0.84
    """
    d = prior.d
    A = HH + prior.D_inv
    weights = np.linalg.solve(A, HY)
    YPY = YY - np.swapaxes(HY, -1, -2) @ weights
    log_det_A = np.linalg.slogdet(A)[1]
    log_det_post = np.linalg.slogdet(prior.S + YPY)[1]
    n = np.asarray(n, dtype=np.float64)
    log_p = (
        -n * d / 2 * LOG_PI
        - d / 2 * log_det_A
        - (n + prior.nu) / 2 * log_det_post
        + log_multivariate_gamma((n + prior.nu) / 2, d)
        + prior.constant()
    )
    return log_p, weights


def rbf_design(time_s: np.ndarray, centre_index: int) -> np.ndarray:
    """Speed-model design matrix ``[exp(-(c - x)^2 / r^2), 1]`` of one segment (docs/design.md §2, the model).

    ``c = x_first + q (x_last - x_first) / 4``, ``r = (x_last - x_first) / 4`` (1 when that is 0).
    """
    span = time_s[-1] - time_s[0]
    centre = time_s[0] + centre_index * span / 4
    width = span / 4 if span != 0 else 1.0
    return np.column_stack([np.exp(-((centre - time_s) ** 2) / width**2), np.ones_like(time_s)])


def speed_basis_table(max_length: int, peaks: Sequence[float], profile: SpeedProfile) -> np.ndarray:
    """``phi[q, n, k]``: the speed model's bell for a segment of ``n`` uniformly spaced samples.

    ``u = k / (n - 1)`` is the position in the segment, ``m = peaks[q]`` where the bell peaks.

    - ``"rbf"`` (the paper): ``exp(-((m - u) / (1/4))^2)``, width a quarter of the span. On a
      uniform grid this does not depend on the sample period, so one table serves every rate.
    - ``"minimum_jerk"``: ``u^a (1 - u)^b`` scaled to peak 1, with ``a = 4m``, ``b = 4(1 - m)``:
      for ``m = 1/2`` the minimum-jerk speed profile ``u^2 (1 - u)^2`` (Flash & Hogan), skewed
      for the other peaks. Unlike the RBF it vanishes at both ends of the segment, as the
      speed of a goal-directed movement does.

    A one-sample segment has ``phi = 1``; entries with ``k >= n`` are 0.

    Examples
    --------
    >>> table = speed_basis_table(5, (0.25, 0.5, 0.75), "minimum_jerk")
    >>> [round(float(v), 3) for v in table[1, 5, :5]]
    [0.0, 0.562, 1.0, 0.562, 0.0]
    """
    # The settings' own rules (vmci_stream.params): the table is public, and may be built without them.
    peaks = checked(tuple(peaks), SpeedPeaks, "speed-model peaks")
    profile = checked(profile, SpeedProfile, "speed profile")
    n = np.arange(max_length + 1)[:, None]
    k = np.arange(max_length)[None, :]
    u = np.clip(k / np.maximum(n - 1, 1), 0.0, 1.0)[None]
    m = np.asarray(peaks, dtype=np.float64)[:, None, None]
    if profile == "rbf":
        phi = np.exp(-(((m - u) * 4.0) ** 2))
    else:
        a, b = 4.0 * m, 4.0 * (1.0 - m)
        phi = u**a * (1.0 - u) ** b / (m**a * (1.0 - m) ** b)
    phi = np.where(n[None] > 1, phi, 1.0)
    return np.where(k[None] < n[None], phi, 0.0)
