"""ProbS: probabilistic segmentation with a movement-primitive library (Lioutikov et al. 2017), offline only.

After Lioutikov, Neumann, Maeda & Peters, "Learning movement primitive libraries through probabilistic
segmentation", IJRR 2017, as the paper ran it: an over-segmentation by locMin proposes candidate
boundaries; expectation-maximisation then learns a library of ``K`` probabilistic movement primitives
(ProMPs) and, jointly, which candidates are boundaries, for at most 50 iterations.

Formulas used.

- A segment is the samples ``c_a + 1 .. c_b`` between two candidates, as positions relative to sample
  ``c_a`` (every sample of a series belongs to exactly one segment of a segmentation), over the phase
  ``x_t = (t - c_a) / (c_b - c_a)``.
- Primitive ``k`` (a ProMP): per coordinate ``y = Phi(x) w + e``, ``w ~ N(mu_k, Sigma_k)``,
  ``e ~ N(0, sigma^2)``, ``Phi`` ``n_basis`` normalised Gaussian bumps over the phase; its segment
  likelihood is the marginal ``N(y; Phi mu_k, sigma^2 I + Phi Sigma_k Phi')``, computed through Woodbury with
  the sufficient statistics ``Phi'Phi``, ``Phi'y``, ``y'y``; times a log-normal duration term
  ``N(log n; m_k, s_k^2)`` and the library weight ``pi_k``.
- E-step: forward-backward over the candidates (a semi-Markov chain whose segments end at candidates),
  giving the posterior ``gamma(a, b, k)`` of every candidate span and primitive.
- M-step: ``pi_k``, ``mu_k``, ``Sigma_k``, ``sigma^2`` and the duration law from ``gamma``-weighted
  posterior moments of the weights ``w`` (``E[w] = A^-1 (Sigma_k^-1 mu_k + Phi'y / sigma^2)``,
  ``Cov[w] = A^-1``, ``A = Sigma_k^-1 + Phi'Phi / sigma^2``).
- Read-out: the most probable segmentation (Viterbi over the candidates) under the learned library.

Simplifications: the coordinates share one weight covariance ``Sigma_k`` (independent coordinates); the
library size ``K`` is fixed instead of chosen by the model; a segment spans at most ``max_span``
candidate intervals; no time warping beyond the linear phase; the EM starts from the over-segmentation with
a random primitive per piece (seeded), ``restarts`` times, keeping the most likely run; so the result is a
function of the data and the seed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from vmci_stream.errors import InputError, MissingExtraError

try:
    from scipy.special import logsumexp
except ModuleNotFoundError as missing:  # scipy is the baselines extra: a plain install serves without it
    raise MissingExtraError("scipy", "baselines", "the batch baselines") from missing

ProgressCallback = Callable[[int, int, int, float], None]
"""``progress(restart, iteration, max_iterations, log_likelihood)`` after each EM iteration."""


class CandidateSeries(NamedTuple):
    """One series and its candidate boundaries: what ProbS segments (the candidates, e.g. locMin's, propose
    where a segment may end)."""

    positions: np.ndarray
    """T x d."""
    candidates: Sequence[int]
    """Ascending sample indices; 0 and T - 1 are added when missing."""


@dataclass(frozen=True)
class ProbSResult:
    change_points: list[list[int]]
    """Per series, the kept candidates (``[0, ..., T - 1]``)."""
    primitives: list[list[int]]
    """Per series, the primitive of each segment of the read-out."""
    log_likelihood: list[float]
    """The data's log-likelihood under the library, per EM iteration."""
    iterations: int
    weights: np.ndarray
    """``pi_k``."""
    restart_log_likelihoods: list[float]
    """The final log-likelihood of every restart; the best one is read out."""


@dataclass
class _Spans:
    """Every candidate span (a, b) of every series, as flat arrays: series, a, b, and the sufficient statistics."""

    series: np.ndarray
    start: np.ndarray
    end: np.ndarray
    n: np.ndarray
    G: np.ndarray
    h: np.ndarray
    q: np.ndarray


class ProbabilisticSegmentation:
    """Segmentation and a ProMP library learned together by EM over candidate boundaries.

    Parameters
    ----------
    primitives
        Library size ``K``.
    n_basis
        Gaussian bumps of each ProMP over the phase.
    max_iterations
        EM iterations at most (the paper: 50).
    tolerance
        Stop when the log-likelihood grows by less than this many nats in an iteration.
    max_span
        Candidate intervals one segment may span.
    restarts
        EM runs from different random starts; the one with the highest log-likelihood is kept (EM finds
        local optima: one primitive may take strokes of two kinds).
    seed
        Seed of the initial primitive assignment.
    progress
        Called as ``progress(restart, iteration, max_iterations, log_likelihood)`` after each EM iteration.

    Examples
    --------
    Two strokes, "out along x" and "out along y", in an irregular order, with a spurious candidate inside
    every stroke:

    >>> rng = np.random.default_rng(0)
    >>> phase = np.linspace(0, 1, 21)[1:]
    >>> bell = 10 * phase**3 - 15 * phase**4 + 6 * phase**5
    >>> path = [np.zeros(3)]
    >>> for axis in "xyyxyxxy":
    ...     path.extend(path[-1] + np.outer(bell, [4.0, 0, 0] if axis == "x" else [0, 4.0, 0]))
    >>> path = np.array(path) + 0.01 * rng.standard_normal((161, 3))
    >>> spurious = [20 * j + int(rng.integers(5, 15)) for j in range(8)]
    >>> candidates = sorted({0, 160, *range(20, 160, 20), *spurious})
    >>> result = ProbabilisticSegmentation(primitives=2, seed=0).fit([CandidateSeries(path, candidates)])
    >>> result.change_points[0]
    [0, 20, 40, 60, 80, 100, 120, 140, 160]
    >>> result.primitives[0] == [result.primitives[0][0 if axis == "x" else 1] for axis in "xyyxyxxy"]
    True
    """

    def __init__(
        self,
        primitives: int = 5,
        n_basis: int = 5,
        max_iterations: int = 50,
        tolerance: float = 1e-3,
        max_span: int = 8,
        restarts: int = 3,
        seed: int = 0,
        progress: ProgressCallback | None = None,
    ) -> None:
        for name, value in (("primitives", primitives), ("n_basis", n_basis), ("max_iterations", max_iterations),
                            ("max_span", max_span), ("restarts", restarts)):
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not (np.isfinite(tolerance) and tolerance >= 0):
            raise ValueError(f"tolerance must be non-negative and finite, got {tolerance!r}")
        if not isinstance(seed, int):
            raise ValueError(f"seed must be an integer, got {seed!r}")
        self.primitives = primitives
        self.n_basis = n_basis
        self.max_iterations = max_iterations
        self.tolerance = float(tolerance)
        self.max_span = max_span
        self.restarts = restarts
        self.seed = seed
        self.progress = progress

    # --- the model's pieces ------------------------------------------------------------------------------

    def basis(self, phase: np.ndarray) -> np.ndarray:
        """Normalised Gaussian bumps over the phase, ``len(phase) x n_basis``."""
        centres = np.linspace(0.0, 1.0, self.n_basis)
        width = 1.0 / max(self.n_basis - 1, 1)
        bumps = np.exp(-0.5 * ((phase[:, None] - centres[None, :]) / width) ** 2)
        return bumps / bumps.sum(1, keepdims=True)

    def _spans(self, series: Sequence[np.ndarray], candidates: Sequence[Sequence[int]]) -> _Spans:
        rows: dict[str, list] = {key: [] for key in ("series", "start", "end", "n", "G", "h", "q")}
        for i, (y, points) in enumerate(zip(series, candidates)):
            for a in range(len(points) - 1):
                for b in range(a + 1, min(a + self.max_span, len(points) - 1) + 1):
                    first, last = points[a], points[b]
                    relative = y[first + 1:last + 1] - y[first]
                    Phi = self.basis(np.arange(1, last - first + 1) / (last - first))
                    for key, value in (("series", i), ("start", a), ("end", b), ("n", last - first),
                                       ("G", Phi.T @ Phi), ("h", Phi.T @ relative), ("q", np.sum(relative**2, 0))):
                        rows[key].append(value)
        return _Spans(*(np.array(rows[key]) for key in ("series", "start", "end", "n", "G", "h", "q")))

    @staticmethod
    def _weight_posterior(spans: _Spans, mu: np.ndarray, Sigma: np.ndarray,
                          noise: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per span and primitive: ``A^-1`` (S x K x B x B), ``E[w]`` (S x K x B x d), and ``log|A|``."""
        Lambda = np.linalg.inv(Sigma)  # K x B x B
        A = Lambda[None] + spans.G[:, None] / noise
        A_inv = np.linalg.inv(A)
        mean = A_inv @ (Lambda @ mu + spans.h[:, None] / noise)
        return A_inv, mean, np.linalg.slogdet(A)[1]

    def _span_log_likelihood(self, spans: _Spans, params: dict) -> np.ndarray:
        """S x K: ``log pi_k + log N(y; Phi mu_k, sigma^2 I + Phi Sigma_k Phi') + log N(log n; m_k, s_k^2)``."""
        mu, Sigma, noise = params["mu"], params["Sigma"], params["noise"]
        A_inv, _, log_det_A = self._weight_posterior(spans, mu, Sigma, noise)
        d = spans.h.shape[-1]
        G = spans.G[:, None]
        rr = (spans.q[:, None] - 2 * np.einsum("sbd,kbd->skd", spans.h, mu)
              + np.einsum("kbd,sbc,kcd->skd", mu, spans.G, mu))  # |y - Phi mu|^2 per coordinate
        projected = spans.h[:, None] - G @ mu[None]  # Phi'r
        correction = np.einsum("skbd,skbc,skcd->skd", projected, A_inv, projected)
        quadratic = (rr / noise - correction / noise**2).sum(-1)
        log_det = d * (spans.n[:, None] * np.log(noise) + np.linalg.slogdet(Sigma)[1][None] + log_det_A)
        log_likelihood = -0.5 * (quadratic + log_det + d * spans.n[:, None] * np.log(2 * np.pi))
        log_n = np.log(spans.n)[:, None]
        duration = -0.5 * ((log_n - params["m"]) ** 2 / params["s2"] + np.log(2 * np.pi * params["s2"]))
        return log_likelihood + duration + np.log(params["pi"])[None]

    def _maximise(self, spans: _Spans, responsibility: np.ndarray, params: dict) -> dict:
        """The M-step: every parameter from the ``gamma``-weighted posterior moments."""
        B = self.n_basis
        d = spans.h.shape[-1]
        A_inv, mean, _ = self._weight_posterior(spans, params["mu"], params["Sigma"], params["noise"])
        weight = responsibility + 1e-12
        total = weight.sum(0)  # K
        mu = np.einsum("sk,skbd->kbd", weight, mean) / total[:, None, None]
        deviation = mean - mu[None]
        spread = np.einsum("skbd,skcd->skbc", deviation, deviation) / d
        Sigma = np.einsum("sk,skbc->kbc", weight, A_inv + spread) / total[:, None, None] + 1e-6 * np.eye(B)
        residual = (spans.q[:, None] - 2 * np.einsum("sbd,skbd->skd", spans.h, mean)
                    + np.einsum("skbd,sbc,skcd->skd", mean, spans.G, mean)).sum(-1)
        residual += d * np.einsum("sbc,skcb->sk", spans.G, A_inv)
        noise = max(float((weight * residual).sum() / (d * (weight * spans.n[:, None]).sum())), 1e-6)
        log_n = np.log(spans.n)[:, None]
        m = (weight * log_n).sum(0) / total
        s2 = np.maximum((weight * (log_n - m) ** 2).sum(0) / total, 0.05)
        return {"mu": mu, "Sigma": Sigma, "noise": noise, "m": m, "s2": s2, "pi": total / total.sum()}

    # --- inference over candidate boundaries ---------------------------------------------------------------

    @staticmethod
    def _by_series(spans: _Spans, count: int) -> list[np.ndarray]:
        return [np.flatnonzero(spans.series == i) for i in range(count)]

    def _expectation(self, spans: _Spans, score: np.ndarray, groups: list[np.ndarray],
                     lengths: list[int]) -> tuple[np.ndarray, float]:
        """Forward-backward over the candidates: the posterior of each (span, primitive), and log p(y)."""
        responsibility = np.zeros_like(score)
        total = 0.0
        for rows, M in zip(groups, lengths):
            span_score = logsumexp(score[rows], axis=1)
            start, end = spans.start[rows], spans.end[rows]
            forward = np.full(M, -np.inf)
            forward[0] = 0.0
            for b in range(1, M):
                into = end == b
                forward[b] = logsumexp(forward[start[into]] + span_score[into])
            backward = np.full(M, -np.inf)
            backward[-1] = 0.0
            for a in range(M - 2, -1, -1):
                out = start == a
                backward[a] = logsumexp(backward[end[out]] + span_score[out])
            evidence = forward[-1]
            total += evidence
            responsibility[rows] = np.exp(forward[start][:, None] + score[rows] + backward[end][:, None] - evidence)
        return responsibility, total

    def _most_probable(self, spans: _Spans, score: np.ndarray, rows: np.ndarray, M: int) -> list[tuple[int, int]]:
        """Viterbi over the candidates: the best (candidate index, primitive) ends, in order."""
        best_k = score[rows].argmax(1)
        span_score = score[rows].max(1)
        start, end = spans.start[rows], spans.end[rows]
        value = np.full(M, -np.inf)
        value[0] = 0.0
        came_from = np.zeros(M, dtype=int)
        for b in range(1, M):
            into = np.flatnonzero(end == b)
            options = value[start[into]] + span_score[into]
            choice = into[int(np.argmax(options))]
            value[b], came_from[b] = options.max(), choice
        path = []
        b = M - 1
        while b > 0:
            choice = came_from[b]
            path.append((b, int(best_k[choice])))
            b = int(start[choice])
        return path[::-1]

    def fit(self, series: Sequence[CandidateSeries]) -> ProbSResult:
        """Learn the library and the segmentation of ``series`` (each T_i x d) from their candidate boundaries.

        Each candidate list is ascending and starts at 0 and ends at T_i - 1 (added when missing).
        """
        if not series:
            raise InputError("ProbS needs at least one series")
        arrays = [np.asarray(y, dtype=np.float64) for y, _ in series]
        points_per_series = []
        for i, (y, (_, points)) in enumerate(zip(arrays, series)):
            if y.ndim != 2 or y.shape[0] < 2 or not np.all(np.isfinite(y)):
                raise InputError(f"series {i}: need T >= 2 finite samples, got shape {y.shape}")
            points = sorted({0, len(y) - 1, *(int(k) for k in points)})
            if points[0] < 0 or points[-1] > len(y) - 1:
                raise InputError(f"series {i}: candidates outside 0 .. {len(y) - 1}")
            points_per_series.append(points)
        rng = np.random.default_rng(self.seed)
        spans = self._spans(arrays, points_per_series)
        groups = self._by_series(spans, len(arrays))
        lengths = [len(points) for points in points_per_series]
        runs = [self._run_em(spans, groups, lengths, arrays[0].shape[1], rng, restart)
                for restart in range(self.restarts)]
        params, history, iteration = max(runs, key=lambda run: run[1][-1])
        score = self._span_log_likelihood(spans, params)
        change_points, primitives = [], []
        for rows, M, points in zip(groups, lengths, points_per_series):
            path = self._most_probable(spans, score, rows, M)
            change_points.append([0, *(points[b] for b, _ in path)])
            primitives.append([k for _, k in path])
        return ProbSResult(change_points, primitives, history, iteration, params["pi"],
                           [run[1][-1] for run in runs])

    def _run_em(self, spans: _Spans, groups: list[np.ndarray], lengths: list[int], d: int,
                rng: np.random.Generator, restart: int) -> tuple[dict, list[float], int]:
        """One EM run from a random start; its parameters, log-likelihood per iteration, iterations."""
        K, B = self.primitives, self.n_basis
        # Start: the over-segmentation itself, each piece a random primitive, fitted from broad priors.
        responsibility = np.zeros((len(spans.n), K))
        pieces = np.flatnonzero(spans.end - spans.start == 1)
        responsibility[pieces, rng.integers(K, size=len(pieces))] = 1.0
        params = {"mu": np.zeros((K, B, d)), "Sigma": np.tile(10.0 * np.eye(B), (K, 1, 1)), "noise": 1.0}
        params = self._maximise(spans, responsibility, params)
        history: list[float] = []
        iteration = 0
        for iteration in range(1, self.max_iterations + 1):
            score = self._span_log_likelihood(spans, params)
            responsibility, log_likelihood = self._expectation(spans, score, groups, lengths)
            history.append(float(log_likelihood))
            if self.progress is not None:
                self.progress(restart, iteration, self.max_iterations, float(log_likelihood))
            params = self._maximise(spans, responsibility, params)
            if len(history) > 1 and history[-1] - history[-2] < self.tolerance:
                break
        return params, history, iteration
