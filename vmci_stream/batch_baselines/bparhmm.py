"""BP-AR-HMM: the beta-process autoregressive HMM of Fox et al., the paper's batch baseline (offline only).

Model (Fox, Sudderth, Jordan & Willsky, NIPS 2009; Fox, Hughes, Sudderth & Jordan, Ann. Appl. Stat. 2014).
Several time series ``y^(i)`` share a library of AR(1) behaviours ``theta_k = (A_k, Sigma_k)``; series ``i``
uses the behaviours of its binary feature vector ``f_i``:

- features: the finite beta-Bernoulli approximation of the beta process with ``K`` (``max_behaviours``)
  atoms, ``b_k ~ Beta(alpha / K, 1)``, ``f_ik ~ Bernoulli(b_k)`` (``b_k`` marginalised);
- transitions: ``eta_jk^(i) ~ Gamma(gamma + kappa delta_jk, 1)``, ``pi_j^(i) = eta_j^(i) * f_i / sum(...)``
  (the sticky, feature-constrained transition distribution); the first state uniform over ``f_i``;
- emissions: ``y_t = A_{z_t} y_{t-1} + e_t``, ``e_t ~ N(0, Sigma_{z_t})``, with the matrix-normal
  inverse-Wishart prior ``A_k | Sigma_k ~ MN(M = 0, Sigma_k, V^-1)``, ``Sigma_k ~ IW(nu_0, S_0)``.

Hyper-parameters as Fox et al. suggest for motion capture: ``nu_0 = d + 2``, ``S_0 = 0.75`` times the
empirical covariance of the first differences, ``M = 0``, ``V = 10 I``.

Sampler, per sweep, for all chains and series at once:

1. ``z | f, eta, theta``: forward filtering, backward sampling over the active behaviours, vectorised
   over chains x series (one numpy step per time step, not per series);
2. ``theta | z``: the conjugate MNIW posterior of each behaviour's assigned samples;
3. ``eta | z, f``: the active part of each row from its Dirichlet posterior ``Dir(gamma + kappa delta +
   n_j)``, times a Gamma scale from the prior (the likelihood does not see the scale); the rest from the
   prior;
4. ``f_ik | z_i, eta_i, f_-ik``: exact Gibbs given ``z`` (a behaviour the series uses stays on).

Simplifications (said here because they change what the chains can reach):

- ``alpha``, ``gamma``, ``kappa`` are fixed (1, 1, 25) instead of resampled under their Gamma hyper-priors;
- ``f`` is sampled given ``z``, not with ``z`` marginalised, and there are no split-merge or
  reversible-jump birth moves; instead a behaviour no sample uses is re-drawn from the MNIW posterior of a
  random 1 s window of the data (a data-driven re-seeding, not a Metropolis-Hastings move: a draw from the
  ``M = 0`` prior would never explain hand positions, which follow ``A`` near the identity);
- the joint log-probability traced per chain is ``log p(y, z | theta, eta, f) + log p(theta_used) +
  log p(f)`` (the Gamma densities of ``eta`` are left out).

Change points are the samples where the state sequence switches behaviour.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from vmci_stream.errors import InputError, MissingExtraError

try:
    from scipy.special import gammaln, multigammaln
except ModuleNotFoundError as missing:  # scipy is the baselines extra: a plain install serves without it
    raise MissingExtraError("scipy", "baselines", "the batch baselines") from missing

ProgressCallback = Callable[[int, int, np.ndarray], None]
"""``progress(iteration, iterations, log_probability_per_chain)``, called every ``progress_every`` sweeps."""


@dataclass(frozen=True)
class BPARHMMResult:
    """The best chain's last sample and every chain's log-probability trace."""

    states: list[np.ndarray]
    """Per series, the behaviour of samples 1 .. T-1 (sample 0 is the first regressor)."""
    change_points: list[list[int]]
    """Per series, ``[0, switches..., T - 1]``."""
    log_probability: np.ndarray
    """chains x (iterations + 1): the joint log-probability before each sweep and after the last."""
    best_chain: int
    features: np.ndarray
    """series x behaviours: the best chain's feature matrix ``f``."""


class BetaProcessARHMM:
    """Beta-process AR(1)-HMM segmentation of several series at once, by Gibbs sampling.

    Parameters
    ----------
    iterations
        Gibbs sweeps per chain (the paper: 5000).
    chains
        Independent chains (the paper: 5); the best (highest final joint log-probability) is read out.
    max_behaviours
        Truncation ``K`` of the beta process.
    alpha, gamma, kappa
        Beta-process mass, transition concentration, sticky self-transition weight.
    prior_precision
        ``V = prior_precision * I`` of the matrix-normal prior on ``A``.
    noise_scale
        ``S_0 = noise_scale * cov(diff(y))``.
    seed
        Seed of the sampler's random numbers: the result is a function of the data and the seed.
    progress_every
        Sweeps between ``progress`` calls.
    progress
        Called as ``progress(sweep, iterations, log_probability_per_chain)`` every ``progress_every``
        sweeps and after the last.

    Examples
    --------
    Two behaviours that rotate the plane in opposite directions, switching at sample 60:

    >>> rng = np.random.default_rng(0)
    >>> def rotation(angle):
    ...     return np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 0.9]])
    >>> y = [np.array([3.0, 0.0, 1.0])]
    >>> for t in range(1, 120):
    ...     y.append(rotation(0.3 if t < 60 else -0.3) @ y[-1] + 0.05 * rng.standard_normal(3))
    >>> result = BetaProcessARHMM(iterations=40, chains=2, seed=0).fit([np.array(y)])
    >>> [abs(k - 60) <= 2 for k in result.change_points[0][1:-1]]
    [True]
    """

    def __init__(
        self,
        iterations: int = 5000,
        chains: int = 5,
        max_behaviours: int = 20,
        alpha: float = 1.0,
        gamma: float = 1.0,
        kappa: float = 25.0,
        prior_precision: float = 10.0,
        noise_scale: float = 0.75,
        seed: int = 0,
        progress_every: int = 100,
        progress: ProgressCallback | None = None,
    ) -> None:
        for name, count in (("iterations", iterations), ("chains", chains), ("max_behaviours", max_behaviours),
                            ("progress_every", progress_every)):
            if not (isinstance(count, int) and count >= 1):
                raise ValueError(f"{name} must be a positive integer, got {count!r}")
        for name, value in (("alpha", alpha), ("gamma", gamma), ("prior_precision", prior_precision),
                            ("noise_scale", noise_scale)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if not (np.isfinite(kappa) and kappa >= 0):
            raise ValueError(f"kappa must be non-negative and finite, got {kappa!r}")
        if not isinstance(seed, int):
            raise ValueError(f"seed must be an integer, got {seed!r}")
        self.iterations = iterations
        self.chains = chains
        self.max_behaviours = max_behaviours
        self.alpha = float(alpha)
        self.gamma = float(gamma)
        self.kappa = float(kappa)
        self.prior_precision = float(prior_precision)
        self.noise_scale = float(noise_scale)
        self.seed = seed
        self.progress_every = progress_every
        self.progress = progress

    def fit(self, series: Sequence[np.ndarray]) -> BPARHMMResult:
        """Sample every chain for ``iterations`` sweeps over ``series`` (each T_i x d, T_i >= 3)."""
        return _Sampler(self, series).run()


class _Sampler:
    """The state of all chains as arrays: chains C, series N, padded length T, behaviours K, dimension d."""

    def __init__(self, model: BetaProcessARHMM, series: Sequence[np.ndarray]) -> None:
        if not series:
            raise InputError("BP-AR-HMM needs at least one series")
        arrays = [np.asarray(y, dtype=np.float64) for y in series]
        d = arrays[0].shape[1] if arrays[0].ndim == 2 else 0
        for i, y in enumerate(arrays):
            if y.ndim != 2 or y.shape[1] != d or y.shape[0] < 3:
                raise InputError(f"series {i}: need T >= 3 samples of the same dimension, got shape {y.shape}")
            if not np.all(np.isfinite(y)):
                raise InputError(f"series {i}: non-finite values")
        self.model = model
        self.rng = np.random.default_rng(model.seed)
        self.d = d
        self.K = model.max_behaviours
        self.C = model.chains
        self.N = len(arrays)
        # AR(1) pairs of all series end to end: regressor X_t = y_{t-1}, target Y_t = y_t.
        self.X = np.concatenate([y[:-1] for y in arrays])
        self.Y = np.concatenate([y[1:] for y in arrays])
        self.lengths = np.array([len(y) - 1 for y in arrays])
        offsets = np.concatenate([[0], np.cumsum(self.lengths)[:-1]])
        self.Tmax = int(self.lengths.max())
        steps = np.arange(self.Tmax)
        self.valid = steps[None, :] < self.lengths[:, None]  # N x Tmax
        self.index = np.where(self.valid, offsets[:, None] + steps[None, :], 0)  # into the concatenation
        self.series_of = np.repeat(np.arange(self.N), self.lengths)
        differences = np.concatenate([np.diff(y, axis=0) for y in arrays])
        self.S0 = model.noise_scale * np.atleast_2d(np.cov(differences.T)) + 1e-9 * np.eye(d)
        self.nu0 = d + 2.0
        self.V = model.prior_precision * np.eye(d)
        # Running sums of the outer products, so any window's statistics cost one subtraction.
        pairs = np.stack([np.einsum("ti,tj->tij", self.X, self.X), np.einsum("ti,tj->tij", self.Y, self.X),
                          np.einsum("ti,tj->tij", self.Y, self.Y)], axis=1)
        self.outer = pairs.reshape(len(self.X), 3 * d * d)
        self.cumulative = np.concatenate([np.zeros((1, 3, d, d)), np.cumsum(pairs, axis=0)])
        window = min(20, int(self.lengths.min()))
        self.window = window
        self.window_starts = np.concatenate([o + np.arange(n - window + 1) for o, n in zip(offsets, self.lengths)])

    # --- initial state -------------------------------------------------------------------------------------

    def initialise(self) -> None:
        """Each chain: every series cut into 1-2 s pieces, each piece a random behaviour; theta fitted to them."""
        C, N, K = self.C, self.N, self.K
        z = np.full((C, N, self.Tmax), -1)
        for c in range(C):
            for i in range(N):
                t = 0
                while t < self.lengths[i]:
                    span = int(self.rng.integers(20, 41))
                    z[c, i, t:min(t + span, self.lengths[i])] = self.rng.integers(K)
                    t += span
        self.z = z
        self.f = np.zeros((C, N, K), dtype=bool)
        for c in range(C):
            for i in range(N):
                self.f[c, i, np.unique(z[c, i, :self.lengths[i]])] = True
        self.sample_theta()
        self.sample_eta()

    # --- the four conditional draws -------------------------------------------------------------------------

    def emission_log_likelihood(self) -> np.ndarray:
        """C x Ttot x K: ``log N(y_t; A_k y_{t-1}, Sigma_k)``."""
        residual = self.Y - self.X @ np.swapaxes(self.A, -1, -2)  # C x K x Ttot x d
        L = np.linalg.cholesky(self.Sigma)
        solved = residual @ np.swapaxes(np.linalg.inv(L), -1, -2)
        log_det = 2 * np.log(np.diagonal(L, axis1=-2, axis2=-1)).sum(-1)
        value = -0.5 * (np.sum(solved**2, axis=-1) + log_det[..., None] + self.d * np.log(2 * np.pi))
        return value.transpose(0, 2, 1)

    def transition_matrix(self) -> np.ndarray:
        """C x N x K x K: ``pi_j`` over the active behaviours (rows of inactive ones are never reached)."""
        weights = self.eta * self.f[:, :, None, :]
        return weights / np.maximum(weights.sum(-1, keepdims=True), 1e-300)

    def sample_states(self, emission: np.ndarray) -> None:
        """Forward filtering, backward sampling, one vectorised step per time step for all chains and series."""
        C, N, K, T = self.C, self.N, self.K, self.Tmax
        B = C * N
        E = emission[:, self.index]  # C x N x T x K
        E = np.where(self.valid[None, :, :, None], E, 0.0).reshape(B, T, K)
        likelihood = np.exp(E - E.max(-1, keepdims=True))
        P = self.transition_matrix().reshape(B, K, K)
        active = self.f.reshape(B, K).astype(np.float64)
        messages = np.empty((B, T, K))
        message = active / active.sum(-1, keepdims=True) * likelihood[:, 0]
        messages[:, 0] = message / message.sum(-1, keepdims=True)
        for t in range(1, T):
            message = (messages[:, t - 1, None, :] @ P)[:, 0] * likelihood[:, t]
            messages[:, t] = message / message.sum(-1, keepdims=True)
        last = np.tile(self.lengths - 1, C)
        z = np.full((B, T), -1)
        following = np.zeros(B, dtype=int)
        uniform = self.rng.random((B, T))
        rows = np.arange(B)
        for t in range(T - 1, -1, -1):
            weights = np.where((t < last)[:, None], messages[:, t] * P[rows, :, following], messages[:, t])
            cumulative = np.cumsum(weights, axis=-1)
            drawn = np.minimum((cumulative < uniform[:, t, None] * cumulative[:, -1:]).sum(-1), K - 1)
            z[:, t] = np.where(t <= last, drawn, -1)
            following = np.where(t <= last, drawn, following)
        self.z = z.reshape(C, N, T)

    def assignments(self) -> np.ndarray:
        """C x Ttot: each concatenated sample's behaviour."""
        return self.z[:, self.valid]

    def sample_theta(self) -> None:
        """``(A_k, Sigma_k)`` from the MNIW posterior of their samples; unused ones from a random window's."""
        C, K, d = self.C, self.K, self.d
        one_hot = (self.assignments()[..., None] == np.arange(K)).astype(np.float64)  # C x Ttot x K
        count = one_hot.sum(1)
        Sxx, Syx, Syy = np.moveaxis((np.swapaxes(one_hot, 1, 2) @ self.outer).reshape(C, K, 3, d, d), 2, 0)
        starts = self.window_starts[self.rng.integers(len(self.window_starts), size=(C, K))]
        window = self.cumulative[starts + self.window] - self.cumulative[starts]  # C x K x 3 x d x d
        unused = (count == 0)[..., None, None]
        Sxx = np.where(unused, window[:, :, 0], Sxx) + self.V
        Syx = np.where(unused, window[:, :, 1], Syx)
        Syy = np.where(unused, window[:, :, 2], Syy)
        n = np.where(count == 0, self.window, count)
        Sxx_inv = np.linalg.inv(Sxx)
        mean = Syx @ Sxx_inv
        scatter = Syy - mean @ np.swapaxes(Syx, -1, -2)
        scale = self.S0 + 0.5 * (scatter + np.swapaxes(scatter, -1, -2))
        self.Sigma = self._inverse_wishart(self.nu0 + n, scale)
        noise = self.rng.standard_normal((C, K, d, d))
        self.A = mean + np.linalg.cholesky(self.Sigma) @ noise @ np.swapaxes(np.linalg.cholesky(Sxx_inv), -1, -2)

    def _inverse_wishart(self, dof: np.ndarray, scale: np.ndarray) -> np.ndarray:
        """Batched ``IW(dof, scale)`` by Bartlett's decomposition of the Wishart ``W(dof, scale^-1)``."""
        d = self.d
        L = np.linalg.cholesky(np.linalg.inv(scale))
        factor = np.tril(self.rng.standard_normal(scale.shape), -1)
        chi = np.sqrt(self.rng.chisquare(dof[..., None] - np.arange(d)))
        factor[..., np.arange(d), np.arange(d)] = chi
        LF = L @ factor
        W = LF @ np.swapaxes(LF, -1, -2)
        return np.linalg.inv(W)

    def transition_counts(self) -> np.ndarray:
        """C x N x K x K: ``n_jk``, transitions from j to k in each series' state sequence."""
        C, N, K = self.C, self.N, self.K
        previous, current = self.z[:, :, :-1], self.z[:, :, 1:]
        both = (previous >= 0) & (current >= 0)
        flat = np.zeros((C, N, K * K))
        c, i, _ = np.nonzero(both)
        np.add.at(flat, (c, i, previous[both] * K + current[both]), 1.0)
        return flat.reshape(C, N, K, K)

    def sample_eta(self) -> None:
        """Transition weights: the active part of each row from its Dirichlet posterior times a prior scale."""
        C, N, K = self.C, self.N, self.K
        prior = self.model.gamma + self.model.kappa * np.eye(K)
        counts = self.transition_counts()
        posterior = self.rng.gamma(prior + counts)
        active = self.f[:, :, None, :]
        direction = posterior * active
        direction = direction / np.maximum(direction.sum(-1, keepdims=True), 1e-300)
        scale = self.rng.gamma(np.maximum((prior * active).sum(-1), 1e-300))[..., None]
        self.eta = np.where(active, direction * scale, self.rng.gamma(prior, size=(C, N, K, K)))

    def sample_features(self) -> None:
        """Each ``f_ik`` in turn from its conditional given ``z_i``, ``eta_i`` and the other features."""
        K, N = self.K, self.N
        counts = self.transition_counts()
        leaving = counts.sum(-1)  # C x N x K: transitions out of each behaviour
        used = np.zeros_like(self.f)
        c, i, t = np.nonzero(self.z >= 0)
        used[c, i, self.z[c, i, t]] = True
        for k in self.rng.permutation(K):
            others = self.f.copy()
            others[:, :, k] = False
            # Row sums over the other active behaviours, for every source row j.
            rest = (self.eta * others[:, :, None, :]).sum(-1)
            with np.errstate(divide="ignore", invalid="ignore"):
                log_ratio = np.where(leaving > 0, leaving * (np.log(rest) - np.log(rest + self.eta[:, :, :, k])),
                                     0.0).sum(-1)
            active_others = others.sum(-1)
            log_ratio += np.log(np.maximum(active_others, 1)) - np.log(active_others + 1)
            # The other series that have behaviour k: the beta-Bernoulli predictive (m + alpha/K) : (N - m).
            shared = self.f[:, :, k].sum(1, keepdims=True) - self.f[:, :, k]
            log_odds = log_ratio + np.log(shared + self.model.alpha / K) - np.log(N - shared)
            on = self.rng.random(log_odds.shape) < 1 / (1 + np.exp(-np.clip(log_odds, -700, 700)))
            self.f[:, :, k] = used[:, :, k] | (on & (active_others > 0)) | (active_others == 0)

    # --- joint log-probability -----------------------------------------------------------------------------

    def log_probability(self, emission: np.ndarray) -> np.ndarray:
        """Per chain: ``log p(y, z | theta, eta, f) + log p(theta_used) + log p(f)``."""
        N, K, d = self.N, self.K, self.d
        z = self.assignments()
        total = np.take_along_axis(emission, z[..., None], axis=-1)[..., 0].sum(-1)
        P = self.transition_matrix()
        counts = self.transition_counts()
        with np.errstate(divide="ignore", invalid="ignore"):
            total += np.where(counts > 0, counts * np.log(P), 0.0).sum((1, 2, 3))
        total -= np.log(self.f.sum(-1)).sum(-1)  # the first state, uniform over the active behaviours
        used = (z[..., None] == np.arange(K)).any(1)
        L = np.linalg.cholesky(self.Sigma)
        log_det_sigma = 2 * np.log(np.diagonal(L, axis1=-2, axis2=-1)).sum(-1)
        Sigma_inv = np.linalg.inv(self.Sigma)
        log_iw = (self.nu0 / 2 * np.linalg.slogdet(self.S0)[1] - self.nu0 * d / 2 * np.log(2)
                  - multigammaln(self.nu0 / 2, d) - (self.nu0 + d + 1) / 2 * log_det_sigma
                  - 0.5 * np.trace(self.S0 @ Sigma_inv, axis1=-2, axis2=-1))
        quadratic = np.trace(self.V @ np.swapaxes(self.A, -1, -2) @ Sigma_inv @ self.A, axis1=-2, axis2=-1)
        log_mn = (-d * d / 2 * np.log(2 * np.pi) - d / 2 * log_det_sigma + d / 2 * np.linalg.slogdet(self.V)[1]
                  - 0.5 * quadratic)
        total += np.where(used, log_iw + log_mn, 0.0).sum(-1)
        a = self.model.alpha / K
        shared = self.f.sum(1)
        total += (np.log(a) + gammaln(shared + a) + gammaln(N - shared + 1) - gammaln(N + 1 + a)).sum(-1)
        return total

    # --- the run ---------------------------------------------------------------------------------------------

    def run(self) -> BPARHMMResult:
        iterations, progress = self.model.iterations, self.model.progress
        self.initialise()
        trace = np.empty((self.C, iterations + 1))
        for sweep in range(iterations):
            emission = self.emission_log_likelihood()
            trace[:, sweep] = self.log_probability(emission)
            self.sample_states(emission)
            self.sample_theta()
            self.sample_eta()
            self.sample_features()
            if progress is not None and ((sweep + 1) % self.model.progress_every == 0 or sweep + 1 == iterations):
                progress(sweep + 1, iterations, trace[:, sweep])
        trace[:, -1] = self.log_probability(self.emission_log_likelihood())
        best = int(np.argmax(trace[:, -1]))
        states = [self.z[best, i, :n].copy() for i, n in enumerate(self.lengths)]
        change_points = [[0, *(int(t) + 1 for t in np.flatnonzero(np.diff(s)) + 1), int(n)]
                         for s, n in zip(states, self.lengths)]
        return BPARHMMResult(states, change_points, trace, best, self.f[best].copy())
