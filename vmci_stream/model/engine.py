"""Online vMCI: Fearnhead & Liu's change-point Viterbi recursion with a bounded particle set.

One :class:`VmciSegmenter` per stream. It takes samples at the segmentation rate
(normalised hand position and hand speed), keeps at most ``particles``
hypotheses (last change point ``j``, speed centre ``q``) as arrays, and returns
the change points that became final with each sample (design §3).

State is bounded by construction: the particle arrays have a fixed capacity,
the speed ring buffer and the back-pointer ring hold ``max_segment_samples``
entries, and nothing else grows with the stream.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from vmci_stream.errors import InputError
from vmci_stream.events import ChangePoint
from vmci_stream.model.evidence import (
    LOG_PI,
    PAPER_PEAKS,
    RegressionPrior,
    SpeedProfile,
    log_multivariate_gamma,
    speed_basis_table,
)

NEG_INF = -np.inf


@dataclass(frozen=True)
class ModelPriors:
    """Priors of the two segment models; ``speed=None`` is MCI (position model only)."""

    position: RegressionPrior
    speed: RegressionPrior | None

    def __post_init__(self) -> None:
        if self.position.D.shape[0] != self.position.d:
            raise ValueError("the AR(1) position model needs D of the same size as S (d x d)")
        if self.speed is not None and (self.speed.D.shape != (2, 2) or self.speed.d != 1):
            raise ValueError("the speed model needs D of shape (2, 2) and S of shape (1, 1)")


@lru_cache(maxsize=8)
def speed_tables(
    max_length: int, peaks: tuple[float, ...], profile: SpeedProfile
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RBF tables shared by every stream with the same maximum length (read-only).

    ``reversed_phi[q, n, m]`` weights the m-th newest sample of an n-sample segment,
    so a segment ending now gets ``sum phi * v`` as one dot product with the newest-first speeds.
    """
    phi = speed_basis_table(max_length, peaks, profile)
    n = np.arange(max_length + 1)
    m = np.arange(max_length)
    source = np.clip(n[:, None] - 1 - m[None, :], 0, max_length - 1)
    reversed_phi = np.take_along_axis(phi, np.broadcast_to(source, phi.shape), axis=2)
    reversed_phi = np.where(m[None, None, :] < n[None, :, None], reversed_phi, 0.0)
    for table in (reversed_phi,):
        table.setflags(write=False)
    sum_phi = phi.sum(axis=2)
    sum_phi_sq = (phi**2).sum(axis=2)
    return reversed_phi, sum_phi, sum_phi_sq


class VmciSegmenter:
    """Online vMCI (or MCI) change-point inference over one stream of segmentation-rate samples.

    Parameters
    ----------
    priors
        Segment-model priors in the units of the samples given to :meth:`update`.
    hazard
        Segment-length prior ``p`` of the geometric law (mean length ``1/p`` samples).
    max_segment_samples
        ``L_max``: longest segment; also the length of the ring buffers.
    particles
        ``N``, most hypotheses kept after each step; ``None`` keeps all (exact MAP).
    alpha
        Relative weight (of the best hypothesis) below which a hypothesis is dropped.
    min_segment_samples
        Shortest segment the MAP may choose (1 reproduces the reference, which merges
        length-1 segments in its read-out; this class does the same merge when it is 1).
    peaks
        Where in the segment each of the ``Q`` speed models peaks (the paper: 1/4, 1/2, 3/4
        of the span); ignored for MCI.
    speed_profile
        ``"rbf"``: the paper's Gaussian bump; ``"minimum_jerk"``: a bell that vanishes at the
        segment's ends (see :func:`~vmci_stream.evidence.speed_basis_table`).
    seed
        Seed of the resampling RNG.
    tentative
        Also announce the current MAP's newest change point as tentative once it has stayed
        within ``min_segment_samples`` of where it first appeared for ``tentative_hold``
        samples. When the settled chain passes it, a final change point within that distance
        confirms it (its final event is the confirmation); otherwise a retracted event
        withdraws it.
    tentative_hold
        Samples a MAP change point must stay put before it is announced as tentative.
    refine_samples
        Report each change point at the slowest sample within this many samples of the MAP
        boundary (0: as inferred). The AR(1) position model sees a movement's smooth onset
        as rest for a few samples, so its boundaries trail the speed minimum that separates
        two building blocks; the inference itself is unchanged.
    position_frame
        ``"origin"``: the AR(1) position model ``p_k = B' p_k-1`` in the coordinates given
        (the reference). ``"goal"``: the same model in coordinates centred on the segment's
        newest sample, ``p_k - g = B' (p_k-1 - g)``: a goal-directed movement converges on
        where it ends, and the fit no longer depends on where the world origin is.

    Examples
    --------
    >>> import numpy as np
    >>> from vmci_stream.model.evidence import RegressionPrior
    >>> priors = ModelPriors(RegressionPrior(100 * np.eye(3), 5.0, np.eye(3)),
    ...                      RegressionPrior(np.eye(2), 3.0, np.eye(1)))
    >>> seg = VmciSegmenter(priors, hazard=0.05, max_segment_samples=60)
    >>> t = np.arange(120) * 0.05
    >>> speed = np.abs(np.sin(np.pi * t / 1.5)) * 3
    >>> position = np.cumsum(speed)[:, None] * np.array([0.1, 0.05, 0.0]) / 3
    >>> found = [cp for k in range(120) for cp in seg.update(t[k], position[k], speed[k])]
    >>> found += seg.finish()
    >>> all(cp.status == "final" for cp in found)
    True
    """

    def __init__(
        self,
        priors: ModelPriors,
        *,
        hazard: float,
        max_segment_samples: int,
        particles: int | None = 100,
        alpha: float = 1e-20,
        min_segment_samples: int = 1,
        peaks: tuple[float, ...] = PAPER_PEAKS,
        speed_profile: SpeedProfile = "rbf",
        seed: int = 0,
        tentative: bool = False,
        tentative_hold: int = 5,
        refine_samples: int = 0,
        position_frame: str = "origin",
    ) -> None:
        if not 0 < hazard < 1:
            raise ValueError(f"hazard must be in (0, 1), got {hazard}")
        if not (isinstance(max_segment_samples, int) and max_segment_samples >= 2):
            raise ValueError(f"max_segment_samples must be an integer >= 2, got {max_segment_samples!r}")
        if particles is not None and not (isinstance(particles, int) and particles >= 1):
            raise ValueError(f"particles must be a positive integer or None, got {particles!r}")
        if not 0 < alpha < 1:
            raise ValueError(f"alpha must be in (0, 1), got {alpha}")
        if not (isinstance(min_segment_samples, int) and 1 <= min_segment_samples < max_segment_samples):
            raise ValueError(
                f"min_segment_samples must be an integer in [1, max_segment_samples), got {min_segment_samples!r}"
            )
        peaks = tuple(float(m) for m in peaks)
        if not peaks or not all(0 < m < 1 for m in peaks):
            raise ValueError(f"peaks must be fractions strictly inside (0, 1), got {peaks!r}")
        if speed_profile not in ("rbf", "minimum_jerk"):
            raise ValueError(f"speed_profile must be 'rbf' or 'minimum_jerk', got {speed_profile!r}")
        if position_frame not in ("origin", "goal"):
            raise ValueError(f"position_frame must be 'origin' or 'goal', got {position_frame!r}")
        self.position_frame = position_frame
        self.priors = priors
        self.d = priors.position.d
        self.centres = len(peaks) if priors.speed is not None else 1
        self.hazard = float(hazard)
        self.max_len = max_segment_samples
        self.particles = particles
        self.alpha = float(alpha)
        self.min_len = min_segment_samples
        self.tentative = tentative
        if not (isinstance(tentative_hold, int) and tentative_hold >= 1):
            raise ValueError(f"tentative_hold must be a positive integer, got {tentative_hold!r}")
        self.tentative_hold = tentative_hold
        if not (isinstance(refine_samples, int) and 0 <= refine_samples < max_segment_samples):
            raise ValueError(f"refine_samples must be an integer in [0, max_segment_samples), got {refine_samples!r}")
        self.refine_samples = refine_samples
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self._log_model_prior = -float(np.log(self.centres))
        self._log_alpha = float(np.log(self.alpha))
        self._log_hazard = float(np.log(self.hazard))
        self._log_stay = float(np.log1p(-self.hazard))
        self._position_D_inv = priors.position.D_inv
        self._position_constant = priors.position.constant()
        lengths = np.arange(self.max_len + 1)
        self._position_gamma = log_multivariate_gamma((lengths + priors.position.nu) / 2, self.d)
        if priors.speed is not None:
            self._reversed_phi, self._sum_phi, self._sum_phi_sq = speed_tables(self.max_len, peaks, speed_profile)
            self._speed_D_inv = priors.speed.D_inv
            self._speed_S = float(priors.speed.S[0, 0])
            self._speed_constant = priors.speed.constant()
            self._speed_gamma = log_multivariate_gamma((lengths + priors.speed.nu) / 2, 1)
        # Distinct segment starts ("slots") carry the statistics shared by their particles.
        slots = self.max_len if particles is None else min(particles + 1, self.max_len)
        capacity = slots * self.centres if particles is None else particles + self.centres
        d = self.d
        self._slot_start = np.zeros(slots, dtype=np.int64)
        self._slot_prior = np.zeros(slots)
        # Position statistics as one moment matrix sum z z' of z = [h, y, 1] (regressor, target, 1):
        # H'H, H'Y, Y'Y are its blocks, and the sums in the last row re-centre them on the goal.
        self._slot_moments = np.zeros((slots, 2 * d + 1, 2 * d + 1))
        self._moment = np.ones(2 * d + 1)
        self._prior_block = np.zeros((2 * d, 2 * d))
        self._prior_block[:d, :d] = priors.position.D_inv
        self._prior_block[d:, d:] = priors.position.S
        self._slot_speed_sum = np.zeros(slots)
        self._slot_speed_sq = np.zeros(slots)
        self._n_slots = 0
        self._part_slot = np.zeros(capacity, dtype=np.int64)
        self._part_q = np.zeros(capacity, dtype=np.int64)
        self._n_parts = 0
        self._speed_ring = np.zeros(self.max_len)
        # Back-pointers cover the unsettled window (at most max_len deep, then forced) plus the
        # start of the oldest segment in it, hence twice max_len.
        window = 2 * self.max_len + 2
        self._bp = np.zeros(window, dtype=np.int64)
        self._bq = np.zeros(window, dtype=np.int64)
        self._log_map = np.full(window, NEG_INF)
        self._posterior = np.zeros(window)
        self._time = np.zeros(window)
        self._window = window
        self._log_map[0] = self._log_model_prior
        self._t = 0
        self._previous_position = np.zeros(d)
        self._last_final = 0
        # A final change point waiting for the length-1 merge; the stream start (0) is held
        # too, so that a first segment of length 1 moves the start rather than adding a boundary.
        self._held: int | None = 0 if self.min_len == 1 else None
        self._start = 0
        self._final_anchor = 0  # the newest final change point as inferred ...
        self._reported_final = 0  # ... and where it was reported (after refinement)
        self._announced: list[int] = []  # tentative change points neither confirmed nor retracted yet
        self._candidate = 0
        self._candidate_steps = 0
        self._finished = False

    # ----------------------------------------------------------------- public
    @property
    def samples_seen(self) -> int:
        return self._t

    @property
    def segmentation_start(self) -> int:
        """First sample of the first segment: 0, or 1 when a length-1 first segment was merged away."""
        return self._start

    @property
    def alive_particles(self) -> int:
        return self._n_parts

    @property
    def state_bytes(self) -> int:
        """Bytes of per-stream state (the shared read-only RBF tables are not counted)."""
        arrays = [value for value in vars(self).values() if isinstance(value, np.ndarray)]
        shared = {id(getattr(self, name, None)) for name in ("_reversed_phi", "_sum_phi", "_sum_phi_sq")}
        return int(sum(a.nbytes for a in arrays if id(a) not in shared))

    def update(self, time_s: float, hand_position: np.ndarray, hand_speed: float = 0.0) -> list[ChangePoint]:
        """Absorb one sample; return the change points that became final (and tentative ones if enabled)."""
        if self._finished:
            raise InputError("update() after finish(): start a new segmenter for a new stream")
        position = np.asarray(hand_position, dtype=np.float64)
        if position.shape != (self.d,):
            raise InputError(f"hand_position must have shape ({self.d},), got {position.shape}")
        if not (np.all(np.isfinite(position)) and np.isfinite(hand_speed) and np.isfinite(time_s)):
            raise InputError(f"non-finite sample at index {self._t}: time {time_s}, position {position}, speed {hand_speed}")
        if self._t > 0 and not time_s > self._time[(self._t - 1) % self._window]:
            raise InputError(f"time must increase: sample {self._t} at {time_s} s is not after the previous one")
        t = self._t
        self._time[t % self._window] = time_s
        self._speed_ring[t % self.max_len] = hand_speed
        self._open_segment(t)
        regressor = position if t == 0 else self._previous_position
        self._absorb(regressor, position, float(hand_speed))
        self._previous_position = position
        scores, n = self._scores(t)
        self._record_map(t, scores, n)
        self._drop_full_segments(n)
        self._resample()
        self._t = t + 1
        emitted = self._settle()
        if self.tentative:
            emitted += self._tentative_change()
        return emitted

    def finish(self) -> list[ChangePoint]:
        """End of stream: the MAP traceback from the last sample makes every remaining change point final."""
        if self._finished:
            return []
        self._finished = True
        if self._t == 0:
            return []
        chain = self._chain(self._t, stop=self._last_final)
        emitted = self._emit([c for c in chain if c > self._last_final], forced=False)
        emitted += self._release_held(end=self._t)
        if self.tentative:
            emitted += self._resolve_announcements(everything=True)
        return emitted

    def map_trace(self) -> tuple[float, int, int]:
        """``(log P^MAP, argmax j, argmax q)`` of the newest step (for checks against the reference)."""
        k = self._t % self._window
        return float(self._log_map[k]), int(self._bp[k]), int(self._bq[k])

    # ---------------------------------------------------------------- the step
    def _open_segment(self, t: int) -> None:
        """Hypotheses for a segment starting at sample t, with prior log P_t^MAP + log(1/Q)."""
        s = self._n_slots
        self._slot_start[s] = t
        self._slot_prior[s] = self._log_map[t % self._window] + self._log_model_prior
        self._slot_moments[s] = 0.0
        self._slot_speed_sum[s] = 0.0
        self._slot_speed_sq[s] = 0.0
        self._n_slots = s + 1
        p = self._n_parts
        self._part_slot[p : p + self.centres] = s
        self._part_q[p : p + self.centres] = np.arange(self.centres)
        self._n_parts = p + self.centres

    def _absorb(self, regressor: np.ndarray, position: np.ndarray, speed: float) -> None:
        s = self._n_slots
        z = self._moment
        z[: self.d] = regressor
        z[self.d : 2 * self.d] = position
        self._slot_moments[:s] += np.outer(z, z)
        self._slot_speed_sum[:s] += speed
        self._slot_speed_sq[:s] += speed * speed

    def _position_evidence(self, n: np.ndarray) -> np.ndarray:
        s = self._n_slots
        prior = self.priors.position
        d = self.d
        moments = self._slot_moments[:s]
        if self.position_frame == "goal":
            # [h - g, y - g] = K z with K = [[I, 0, -g], [0, I, -g]], g the newest sample
            K = np.zeros((2 * d, 2 * d + 1))
            K[:, : 2 * d] = np.eye(2 * d)
            K[:d, -1] = K[d:, -1] = -self._previous_position
            centred = K @ moments @ K.T
        else:
            centred = moments[:, : 2 * d, : 2 * d]
        log_det_A, log_det_post = _mniw_log_dets(centred + self._prior_block, d)
        return (
            -n * d / 2 * LOG_PI
            - d / 2 * log_det_A
            - (n + prior.nu) / 2 * log_det_post
            + self._position_gamma[n.astype(np.int64)]
            + self._position_constant
        )

    def _speed_evidence(self, n_part: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Speed-model log evidence per particle: -inf where the bump weight is negative (no bell),
        and the same without that rejection (a growing segment is often not a bell yet)."""
        P = self._n_parts
        slot = self._part_slot[:P]
        q = self._part_q[:P]
        longest = int(n_part.max())
        newest_first = self._speed_ring[(self._t - np.arange(longest)) % self.max_len]
        hy_phi = self._reversed_phi[q, n_part, :longest] @ newest_first
        hy_one = self._slot_speed_sum[slot]
        a11 = self._sum_phi_sq[q, n_part] + self._speed_D_inv[0, 0]
        a12 = self._sum_phi[q, n_part] + self._speed_D_inv[0, 1]
        a22 = n_part + self._speed_D_inv[1, 1]
        det = a11 * a22 - a12 * a12
        w1 = (a22 * hy_phi - a12 * hy_one) / det
        w2 = (a11 * hy_one - a12 * hy_phi) / det
        ypy = self._slot_speed_sq[slot] - (hy_phi * w1 + hy_one * w2)
        nu = self.priors.speed.nu
        post = self._speed_S + ypy
        with np.errstate(invalid="ignore", divide="ignore"):
            log_p = (
                -n_part / 2 * LOG_PI
                - 0.5 * np.log(det)
                - (n_part + nu) / 2 * np.log(post)
                + self._speed_gamma[n_part]
                + self._speed_constant
            )
        log_p = np.where(post > 0, log_p, NEG_INF)
        return np.where(w1 >= 0, log_p, NEG_INF), log_p

    def _scores(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        P = self._n_parts
        slot = self._part_slot[:P]
        n_slot = (t - self._slot_start[: self._n_slots] + 1).astype(np.float64)
        slot_fit = self._slot_prior[: self._n_slots] + self._position_evidence(n_slot)
        n_part = (t - self._slot_start[slot] + 1)
        scores = slot_fit[slot] + self._log_hazard + (n_part - 1) * self._log_stay
        self._potential = scores
        if self.priors.speed is not None:
            speed, unrejected = self._speed_evidence(n_part)
            self._potential = scores + unrejected
            scores = scores + speed
        return scores, n_part

    def _record_map(self, t: int, scores: np.ndarray, n_part: np.ndarray) -> None:
        eligible = np.where(n_part >= self.min_len, scores, NEG_INF)
        self._scores_now = scores
        best = int(np.argmax(eligible))  # first maximum: smallest start, then smallest centre
        k = (t + 1) % self._window
        top = eligible[best]
        if not np.isfinite(top) and not np.isfinite(self._potential).any():
            # No change point at t+1 is possible (-inf is the exact answer) and no alive hypothesis
            # has any weight left: every later one would inherit -inf. Start afresh from here,
            # from the oldest alive start, as at the stream's first sample.
            best, top = 0, self._log_model_prior
        self._log_map[k] = top
        self._bp[k] = self._slot_start[self._part_slot[best]]
        self._bq[k] = self._part_q[best] + 1
        finite = eligible[np.isfinite(eligible)]
        self._posterior[k] = 1.0 / np.exp(finite - top).sum() if finite.size and np.isfinite(top) else 0.0

    def _keep(self, keep: np.ndarray) -> None:
        """Compact the particle arrays to ``keep`` (order preserved) and drop slots no particle uses."""
        P = self._n_parts
        slot = self._part_slot[:P][keep]
        q = self._part_q[:P][keep]
        self._scores_now = self._scores_now[keep]
        self._potential = self._potential[keep]
        used, remap = np.unique(slot, return_inverse=True)
        s = used.size
        for array in (self._slot_start, self._slot_prior, self._slot_moments, self._slot_speed_sum, self._slot_speed_sq):
            array[:s] = array[used]
        self._n_slots = s
        self._n_parts = slot.size
        self._part_slot[: slot.size] = remap
        self._part_q[: slot.size] = q

    def _drop_full_segments(self, n_part: np.ndarray) -> None:
        full = n_part >= self.max_len
        if full.any():
            self._keep(~full)

    def _resample(self) -> None:
        """Stratified rejection control: drop hypotheses below relative weight alpha, and keep at
        most N, the heaviest outright and the rest by stratified resampling.

        Weights are taken from each hypothesis' *potential*: its score with the speed
        evidence taken without the no-bell rejection. A segment that is still growing
        is often not bell-shaped yet, so its score is -inf for a while even on the
        final MAP path; the reference drops such hypotheses, which is how it loses
        the MAP. Kept hypotheses keep their exact Viterbi scores (no reweighting).
        """
        N = self.particles
        potential = self._potential
        finite = np.isfinite(potential)
        if N is None:  # no filter: the exact MAP recursion
            return
        if not finite.any():  # nothing to weigh by (numerically degenerate): keep the newest hypotheses
            if self._n_parts > N:
                keep = np.zeros(self._n_parts, dtype=bool)
                keep[-N:] = True
                self._keep(keep)
            return
        alive = finite & (potential >= potential[finite].max() + self._log_alpha)
        if alive.sum() <= N:
            if not alive.all():
                self._keep(alive)
            return
        weights = np.where(alive, np.exp(potential - potential[finite].max()), 0.0)
        weights /= weights.sum()
        threshold = _stratified_threshold(weights, N)
        keep = weights >= threshold
        rest = np.flatnonzero(~keep & alive)
        budget = N - int(keep.sum())
        if budget < 0:
            keep[:] = False
            keep[np.argsort(-potential, kind="stable")[:N]] = True
        elif budget > 0 and rest.size:
            # One uniform offset for the whole grid: each hypothesis below the threshold
            # survives iff its cumulative weight crosses a grid point (at most one, as w < c).
            grid = np.floor(np.cumsum(weights[rest]) / threshold + self._rng.random())
            chosen = rest[np.diff(grid, prepend=0.0) >= 1]
            if chosen.size > budget:
                chosen = np.sort(chosen[np.argsort(-potential[chosen], kind="stable")[:budget]])
            keep[chosen] = True
        self._keep(keep)

    # ------------------------------------------------------------ read-out
    def _chain(self, index: int, stop: int) -> list[int]:
        """Change points on the back-pointer chain from ``index`` down to ``stop`` (exclusive), ascending."""
        chain = []
        c = int(self._bp[index % self._window])
        while c > stop:
            chain.append(c)
            c = int(self._bp[c % self._window])
        chain.reverse()
        return chain

    def _settle(self) -> list[ChangePoint]:
        """Emit every change point that all alive hypotheses' chains pass through."""
        floor = self._last_final
        bp, window = self._bp, self._window
        members = set(self._slot_start[: self._n_slots].tolist())
        members.add(self._t)
        newest_first = [-node for node in members]
        heapq.heapify(newest_first)
        # Lowest common ancestor in a tree whose parents are older: keep replacing the newest node by its parent.
        while len(newest_first) > 1:
            newest = -heapq.heappop(newest_first)
            parent = int(bp[newest % window])
            if parent <= floor:
                newest_first = [-floor]
                break
            if parent not in members:
                members.add(parent)
                heapq.heappush(newest_first, -parent)
        common = -newest_first[0]
        emitted: list[ChangePoint] = []
        if common > floor:
            emitted = self._emit(self._chain(common, stop=floor) + [common], forced=False)
        if self._t - self._last_final >= self.max_len:
            emitted += self._force()
        return emitted

    def _force(self) -> list[ChangePoint]:
        """Nothing settled within L_max: make the MAP chain's oldest unsettled change point final."""
        chain = self._chain(self._t, stop=self._last_final)
        if not chain:  # the MAP segment itself starts at the last final change point: nothing to force
            return []
        forced = chain[0]
        starts = self._slot_start[: self._n_slots]
        through = np.zeros(self._n_slots, dtype=bool)
        for i, start in enumerate(starts.tolist()):
            c = start
            while c > forced:
                c = int(self._bp[c % self._window])
            through[i] = c == forced
        self._keep(through[self._part_slot[: self._n_parts]])
        return self._emit([forced], forced=True)

    def _emit(self, change_points: list[int], forced: bool) -> list[ChangePoint]:
        emitted: list[ChangePoint] = []
        for c in change_points:
            self._last_final = c
            if self.min_len > 1:
                emitted.append(self._change_point(c, "final", forced))
                continue
            # Length-1 merge (reference read-out): [.., c-1, c, ..] keeps only c.
            if self._held == self._start and c == self._start + 1:
                self._start = c
            elif self._held is not None and self._held != c - 1 and self._held != self._start:
                emitted.append(self._change_point(self._held, "final", forced))
            self._held = c
        return emitted

    def _release_held(self, end: int) -> list[ChangePoint]:
        held, self._held = self._held, None
        if held is None or held == end - 1 or held == self._start:
            return []
        return [self._change_point(held, "final", False)]

    def _resolve_announcements(self, everything: bool = False) -> list[ChangePoint]:
        """Retract each tentative change point the settled chain has passed without a final one near it."""
        reach = self.min_len
        settled = [a for a in self._announced if everything or a + reach <= self._last_final]
        if not settled:
            return []
        self._announced = [a for a in self._announced if a not in settled]
        finals = set()
        c = self._last_final
        while c > 0 and c >= settled[0] - reach:
            finals.add(c)
            c = int(self._bp[c % self._window])
        return [self._change_point(a, "retracted", False) for a in settled
                if not any(abs(f - a) <= reach for f in finals)]

    def _tentative_change(self) -> list[ChangePoint]:
        emitted = self._resolve_announcements()
        newest = int(self._bp[self._t % self._window])
        reach = self.min_len
        if abs(newest - self._candidate) <= reach:
            self._candidate_steps += 1
        else:
            self._candidate, self._candidate_steps = newest, 1
        if (self._candidate_steps == self.tentative_hold and newest > self._last_final
                and not any(abs(newest - a) <= reach for a in self._announced)):
            emitted.append(self._change_point(newest, "tentative", False))
            self._announced.append(newest)
        return emitted

    def _refined(self, c: int, floor: int) -> int:
        """The slowest sample within ``refine_samples`` of c that is after ``floor`` and still buffered."""
        k = self.refine_samples
        if k == 0 or c == 0:
            return c
        low = max(c - k, floor + 1, self._t - self.max_len)
        high = min(c + k, self._t - 1)
        if high < low:
            return c
        window = np.arange(low, high + 1)
        return int(window[np.argmin(self._speed_ring[window % self.max_len])])

    def _change_point(self, c: int, status: str, forced: bool) -> ChangePoint:
        k = c % self._window
        start = int(self._bp[k])
        # A segment that starts at the newest final change point starts where that one was reported.
        if start == self._final_anchor:
            reported_start = self._reported_final
        else:
            reported_start = self._refined(start, floor=self._reported_final)
        reported = self._refined(c, floor=reported_start)
        if status == "final":
            self._final_anchor, self._reported_final = c, reported
        return ChangePoint(
            status=status,  # type: ignore[arg-type]
            sample_index=reported,
            time_s=float(self._time[reported % self._window]),
            segment_start_index=reported_start,
            segment_start_s=float(self._time[reported_start % self._window]),
            centre=int(self._bq[k]) if self.priors.speed is not None else 0,
            posterior=float(self._posterior[k]),
            emitted_at_s=float(self._time[(self._t - 1) % self._window]),
            forced=forced,
        )


def _mniw_log_dets(joint: np.ndarray, d: int) -> tuple[np.ndarray, np.ndarray]:
    """``log|A|`` and ``log|S + Y'PY|`` from the joint matrix ``[[A, H'Y], [Y'H, S + Y'Y]]`` of a batch.

    ``S + Y'PY`` is the Schur complement of ``A = H'H + D^-1`` in the joint matrix, so one
    Cholesky factor gives both determinants. Where rounding made a block indefinite
    (near-stationary segments cancel ~11 digits) the segment gets no support (+inf).
    """
    try:
        diagonal = np.log(np.diagonal(np.linalg.cholesky(joint), axis1=-2, axis2=-1))
        return 2 * diagonal[:, :d].sum(axis=1), 2 * diagonal[:, d:].sum(axis=1)
    except np.linalg.LinAlgError:
        sign_A, log_det_A = np.linalg.slogdet(joint[:, :d, :d])
        sign_J, log_det_J = np.linalg.slogdet(joint)
        valid = (sign_A > 0) & (sign_J > 0)
        with np.errstate(invalid="ignore"):
            return np.where(valid, log_det_A, 0.0), np.where(valid, log_det_J - log_det_A, np.inf)


def _stratified_threshold(weights: np.ndarray, budget: int) -> float:
    """Fearnhead & Clifford's threshold c with ``sum(min(1, w / c)) = budget``."""
    w = np.sort(weights)[::-1]
    tail = np.cumsum(w[::-1])[::-1]  # tail[k] = sum(w[k:])
    k = np.arange(min(budget, w.size))
    c = tail[k] / (budget - k)
    valid = w[k] < c
    first = int(np.argmax(valid)) if valid.any() else k.size - 1
    return float(c[first])
