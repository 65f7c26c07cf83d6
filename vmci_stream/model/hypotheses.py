"""The hypothesis set of online vMCI: every alive (segment start, speed model) pair, as arrays.

A hypothesis says "the newest segment started at sample ``j`` and its speed follows model
``q``". Hypotheses with the same start share one *slot* of sufficient statistics (the
7 x 7 position moment matrix and the speed sums), so a step costs one batched Cholesky over
the distinct starts and one dot product per hypothesis for the speed bells (docs/design.md §2, the model).
Capacity is fixed when the set is made; nothing here grows with the stream.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from vmci_stream.model.evidence import LOG_PI, RegressionPrior, SpeedProfile, log_multivariate_gamma, speed_basis_table
from vmci_stream.model.pcg64 import Pcg64

NEG_INF = -np.inf


def _cholesky_gufunc() -> Callable[[np.ndarray], np.ndarray] | None:
    """The gufunc behind ``np.linalg.cholesky`` (lower factor) under that function's error state, or None
    where this numpy has no such gufunc.

    np.linalg.cholesky is a Python wrapper (array conversion, type checks, errstate, astype) around
    it; called directly for the (S, 2d, 2d) batch of every step, the wrapper was half its cost, and most
    of it when the step runs with cold caches, as it does between a service's messages. It is
    private API: the checks below fall back to the public function where it changed. The gufunc flags
    a matrix that is not positive definite as an invalid operation; np.errstate as a decorator (one
    Python call, where ``with`` makes three) turns that into an exception, as np.linalg's own does.
    """
    try:
        from numpy.linalg import _umath_linalg
    except ImportError:
        return None
    gufunc = getattr(_umath_linalg, "cholesky_lo", None)
    if isinstance(gufunc, np.ufunc) and gufunc.signature == "(m,m)->(m,m)" and "d->d" in gufunc.types:
        return np.errstate(invalid="raise", over="ignore", divide="ignore", under="ignore")(gufunc)
    return None


_cholesky_lower = _cholesky_gufunc()
_SMALLEST_SUBNORMAL = float(np.finfo(np.float64).smallest_subnormal)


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


class StepScores(NamedTuple):
    """The scores of one step, entry i for hypothesis i of the set they were made for: a value, passed from
    :meth:`HypothesisSet.score` to the MAP record, the resampling and the decision rule.

    Pruning the set never changes them: it returns the scores of the hypotheses it keeps as new ones.

    Attributes
    ----------
    viterbi
        ``log P_t(j, q)``, the hypothesis' Viterbi score for its segment ending at the newest sample.
    potential
        The same with the speed evidence taken without the no-bell rejection (a segment still growing is
        often not bell-shaped yet): what resampling weighs hypotheses by.
    """

    viterbi: np.ndarray
    potential: np.ndarray


@lru_cache(maxsize=8)
def speed_tables(
    max_length: int, peaks: tuple[float, ...], profile: SpeedProfile
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bell tables shared by every stream with the same maximum length (read-only).

    ``reversed_phi[n, q, m]`` weights the m-th newest sample of an n-sample segment under bell q,
    so a segment ending now gets ``sum phi * v`` as one dot product with the newest-first speeds;
    length before bell, so that the rows of all bells of one length lie together (one gather per step).
    ``sum_phi[q, n]`` and ``sum_phi_sq[q, n]`` are the sums of the bell and of its square.
    """
    phi = speed_basis_table(max_length, peaks, profile)
    n = np.arange(max_length + 1)
    m = np.arange(max_length)
    source = np.clip(n[:, None] - 1 - m[None, :], 0, max_length - 1)
    reversed_phi = np.take_along_axis(phi, np.broadcast_to(source, phi.shape), axis=2)
    reversed_phi = np.where(m[None, None, :] < n[None, :, None], reversed_phi, 0.0)
    reversed_phi = np.ascontiguousarray(reversed_phi.transpose(1, 0, 2))
    sum_phi = phi.sum(axis=2)
    sum_phi_sq = (phi**2).sum(axis=2)
    for table in (reversed_phi, sum_phi, sum_phi_sq):
        table.setflags(write=False)
    return reversed_phi, sum_phi, sum_phi_sq


# The rows of HypothesisSet's per-hypothesis table: its slot, its model q and its row n Q + q of the bell tables.
_SLOT = 0
_MODEL = 1
_BELL_ROW = 2
_HYPOTHESIS_ROWS = 3

# The rows of bell_evidence_table: adj(A) by columns (the one that multiplies H'phi y, then the one that multiplies
# H'1 y, two rows each: one per posterior weight, so that both weights are two products of row pairs), then
# the per-(length, bell) terms of the evidence.
_ADJ_A_BY_HY_PHI = slice(0, 2)
_ADJ_A_BY_HY_ONE = slice(2, 4)
_DET_A = 4
_LOG_DET_TERM = 5
_HALF_N_PLUS_NU = 6
_LOG_GAMMA = 7
_BELL_ROWS = 8


@lru_cache(maxsize=8)
def bell_evidence_table(
    max_length: int, peaks: tuple[float, ...], profile: SpeedProfile, speed_D_inv: tuple[float, float, float],
    nu: float,
) -> np.ndarray:
    """Everything of the bell model's evidence that depends only on (segment length, bell), shared read-only.

    Column ``n Q + q`` (the layout of :func:`speed_tables`' ``reversed_phi``) holds, for bell q and an n-sample
    segment, with ``a11, a12, a22`` the posterior precision ``A = H'H + D^-1`` of bump weight and constant:
    the adjugate of A, ``a22, -a12`` (``_ADJ_A_BY_HY_PHI``) and ``-a12, a11`` (``_ADJ_A_BY_HY_ONE``; posterior
    weights ``adj(A) H'y / |A|``), ``|A|`` (``_DET_A``), ``-n/2 log(pi) - log|A|/2`` (``_LOG_DET_TERM``),
    ``(n + nu)/2`` (``_HALF_N_PLUS_NU``) and ``log Gamma((n + nu)/2)`` (``_LOG_GAMMA``); ``speed_D_inv`` is
    ``D^-1``'s entries ``(0, 0), (0, 1), (1, 1)``. The same arithmetic in the same order as a step would do it,
    so the scores are bit for bit those of computing them per hypothesis.
    """
    _, sum_phi, sum_phi_sq = speed_tables(max_length, peaks, profile)
    lengths = np.arange(max_length + 1)
    a11 = sum_phi_sq + speed_D_inv[0]
    a12 = sum_phi + speed_D_inv[1]
    a22 = np.broadcast_to(lengths + speed_D_inv[2], a11.shape)
    det = a11 * a22 - a12 * a12
    rows = np.empty((_BELL_ROWS, *a11.shape))
    rows[_ADJ_A_BY_HY_PHI] = a22, -a12
    rows[_ADJ_A_BY_HY_ONE] = -a12, a11
    rows[_DET_A] = det
    with np.errstate(invalid="ignore", divide="ignore"):
        rows[_LOG_DET_TERM] = -lengths / 2 * LOG_PI - 0.5 * np.log(det)
    rows[_HALF_N_PLUS_NU] = (lengths + nu) / 2
    rows[_LOG_GAMMA] = log_multivariate_gamma((lengths + nu) / 2, 1)
    table = rows.transpose(0, 2, 1).reshape(_BELL_ROWS, -1)
    table.setflags(write=False)
    return table


@lru_cache(maxsize=8)
def position_evidence_table(max_length: int, d: int, nu: float) -> np.ndarray:
    """What the position model's evidence takes from the segment length n alone, shared read-only.

    Column n holds ``-n d/2 log(pi)``, ``n + nu``, ``log Gamma_d((n + nu)/2)`` and ``n - 1`` (the
    segment-length prior's exponent): one gather of the slots' lengths gives each as a contiguous row.
    """
    lengths = np.arange(max_length + 1)
    n = lengths.astype(np.float64)
    table = np.stack([-n * d / 2 * LOG_PI, lengths + nu, log_multivariate_gamma((lengths + nu) / 2, d), lengths - 1.0])
    table.setflags(write=False)
    return table


class HypothesisSet:
    """Alive hypotheses, their shared statistics and their scores of the newest step.

    Parameters
    ----------
    priors
        Segment-model priors in the units of the samples.
    max_segment_samples
        ``L_max``: a hypothesis whose segment reaches this length is dropped; also the length of
        the speed ring buffer.
    most_kept
        ``N``: most hypotheses kept by :meth:`resample`; ``None`` keeps all (the exact MAP).
    peaks, speed_profile
        The speed bells (see :func:`~vmci_stream.model.evidence.speed_basis_table`).
    rest_model
        Also consider, for every start, a rest segment: speed constant near zero, no bell.
    position_frame
        ``"origin"``: AR(1) in the coordinates given; ``"goal"``: centred on the newest sample.

    :meth:`score` returns the step's :class:`StepScores`; every method that prunes hypotheses takes them and
    returns those of the hypotheses it keeps, so that scores and hypotheses stay aligned.

    Slots are ordered by start (oldest first) and hypotheses by (slot, model): a new slot is the
    newest and its hypotheses go last, and pruning preserves the order. The step relies on it
    (the oldest slot is the longest segment; the slots long enough to end are a prefix).
    A step is a fixed sequence of numpy calls on arrays of tens of entries, so its cost is
    the number of calls: per-(length, bell) constants come from one table row per hypothesis,
    and each kind of per-slot statistic lives in one array.
    """

    def __init__(
        self,
        priors: ModelPriors,
        *,
        max_segment_samples: int,
        most_kept: int | None,
        peaks: tuple[float, ...],
        speed_profile: SpeedProfile,
        rest_model: bool,
        position_frame: str,
    ) -> None:
        self.priors = priors
        self.d = d = priors.position.d
        self.max_len = max_segment_samples
        self.bells = len(peaks) if priors.speed is not None else 0
        self.rest_model = rest_model and priors.speed is not None
        self.models = max(1, self.bells + int(self.rest_model))
        self.log_model_prior = -float(np.log(self.models))
        self.position_frame = position_frame
        lengths = np.arange(self.max_len + 1)
        # Constants of the step as 0-d arrays: a ufunc takes one for two thirds of what converting a Python float
        # on every call costs it, and the arithmetic is the same.
        self._position_constant = np.array(priors.position.constant())
        self._d = np.array(float(d))
        self._position_columns = position_evidence_table(self.max_len, d, float(priors.position.nu))
        # [h - g, y - g] = K z with K = [[I, 0, -g], [0, I, -g]], g the newest sample: only the last column
        # changes from step to step. K' is kept as an array of its own: matmul is twice as fast on it.
        self._centring = np.zeros((2 * d, 2 * d + 1))
        self._centring[:, : 2 * d] = np.eye(2 * d)
        self._centring_T = self._centring.T.copy()
        self._prior_block = np.zeros((2 * d, 2 * d))
        self._prior_block[:d, :d] = priors.position.D_inv
        self._prior_block[d:, d:] = priors.position.S
        if priors.speed is not None:
            reversed_phi, _, _ = speed_tables(self.max_len, peaks, speed_profile)
            # Row n Q + q: bell q of an n-sample segment (a view: the table is shared).
            self._phi_rows = reversed_phi.reshape(-1, self.max_len)
            self._speed_D_inv = priors.speed.D_inv
            self._speed_S = np.array(priors.speed.S[0, 0])
            self._speed_nu = priors.speed.nu
            self._speed_constant = np.array(priors.speed.constant())
            self._zero = np.array(0.0)
            self._speed_gamma = log_multivariate_gamma((lengths + priors.speed.nu) / 2, 1)
            self._bell_columns = bell_evidence_table(
                self.max_len, peaks, speed_profile,
                (float(self._speed_D_inv[0, 0]), float(self._speed_D_inv[0, 1]), float(self._speed_D_inv[1, 1])),
                float(priors.speed.nu))
            # The rest model is the speed regression on the constant alone, with the bell model's prior on it.
            rest_D = float(priors.speed.D[1, 1])
            self._rest_D_inv = 1.0 / rest_D
            self._rest_constant = float(-0.5 * np.log(rest_D) + priors.speed.nu / 2 * np.log(self._speed_S)
                                        - log_multivariate_gamma(priors.speed.nu / 2, 1))
        slots = self.max_len if most_kept is None else min(most_kept + 1, self.max_len)
        capacity = slots * self.models if most_kept is None else most_kept + self.models
        self.slot_start = np.zeros(slots, dtype=np.int64)
        # Per slot, one row: the position statistics as one moment matrix sum z z' of z = [h, y, 1] (regressor,
        # target, 1; H'H, H'Y, Y'Y are its blocks, and the sums in the last row re-centre them on the goal), then
        # the slot's prior, sum v and sum v^2. One row per slot makes a sample one addition and pruning one gather.
        self._moment_size = (2 * d + 1) ** 2
        self._slots = np.zeros((slots, self._moment_size + 3))
        self.n_slots = 0
        # Slot, model and bell-table row (n Q + q, n its segment's length) of each hypothesis as the rows of one
        # array: pruning gathers all at once, and a sample moves every row on by Q in one addition.
        self._hypothesis_table = np.zeros((_HYPOTHESIS_ROWS, capacity), dtype=np.int64)
        self.n_hypotheses = 0
        # A new slot's hypotheses: one per model, at bell-table row q (length 0: absorb makes it 1); open_segment
        # writes their slot.
        self._new_hypotheses = np.zeros((_HYPOTHESIS_ROWS, self.models), dtype=np.int64)
        models = np.arange(self.models)
        self._new_hypotheses[_MODEL] = models
        # The rest model takes the (unused) constants of the last bell from the table, as n Q + Q - 1.
        self._new_hypotheses[_BELL_ROW] = np.minimum(models, self.bells - 1) if self.rest_model else models
        self.speed_ring = np.zeros(self.max_len)
        # The speeds newest first: each is written twice, at w and w + L, so that the newest L of them are
        # always the contiguous slice [w, w + L) (w steps down by one per sample).
        self._newest_first = np.zeros(2 * self.max_len)
        # What a sample adds to every slot's row (z z', 0, v, v^2).
        self._increment = np.zeros(self._moment_size + 3)
        self._moment = np.ones(2 * d + 1)
        self._renumber = np.zeros(slots, dtype=np.int64)
        self._slot_numbers = np.arange(slots)
        self._bind_views()

    def _bind_views(self) -> None:
        """Named views of the state arrays (made again after unpickling, which copies views)."""
        d, size = self.d, self._moment_size
        self.slot_moments = self._slots[:, :size].reshape(-1, 2 * d + 1, 2 * d + 1)
        self.slot_prior = self._slots[:, size]
        self.slot_speed = self._slots[:, size + 1 : size + 3]
        self.hypothesis_slot = self._hypothesis_table[_SLOT]
        self.hypothesis_model = self._hypothesis_table[_MODEL]
        self.hypothesis_row = self._hypothesis_table[_BELL_ROW]
        # -g in K's last column and K''s last row, as (2, d): one write each per sample.
        self._goal_column = self._centring[:, -1].reshape(2, d)
        self._goal_row = self._centring_T[-1].reshape(2, d)
        self._moment_column = self._moment[:, None]
        self._moment_increment = self._increment[:size].reshape(2 * d + 1, 2 * d + 1)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for view in ("slot_moments", "slot_prior", "slot_speed", "hypothesis_slot", "hypothesis_model",
                     "hypothesis_row", "_goal_column", "_goal_row", "_moment_column", "_moment_increment"):
            del state[view]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind_views()

    @property
    def state_bytes(self) -> int:
        arrays = [self.slot_start, self._slots, self._hypothesis_table, self._new_hypotheses, self.speed_ring,
                  self._newest_first, self._increment, self._renumber, self._slot_numbers,
                  self._moment, self._centring, self._centring_T, self._prior_block,
                  self.priors.position.D, self.priors.position.S]
        if self.priors.speed is not None:
            arrays += [self._speed_D_inv, self._speed_gamma, self.priors.speed.D, self.priors.speed.S]
        return int(sum(a.nbytes for a in arrays))

    def starts(self) -> np.ndarray:
        """Segment start of every alive hypothesis."""
        return self.slot_start[self.slots_of()]

    def models_of(self) -> np.ndarray:
        """Speed model of every alive hypothesis."""
        return self.hypothesis_model[: self.n_hypotheses]

    def slots_of(self) -> np.ndarray:
        """Slot of every alive hypothesis (ascending: a slot's hypotheses are contiguous)."""
        return self.hypothesis_slot[: self.n_hypotheses]

    # ------------------------------------------------------------ the step
    def open_segment(self, t: int, log_prior: float) -> None:
        """One hypothesis per model for a segment starting at sample t, with prior ``log P_t^MAP + log(1/Q)``."""
        s = self.n_slots
        self.slot_start[s] = t
        row = self._slots[s]
        row[:] = 0.0
        row[self._moment_size] = log_prior + self.log_model_prior
        self.n_slots = s + 1
        h = self.n_hypotheses
        new = self._new_hypotheses
        new[_SLOT] = s
        self._hypothesis_table[:, h : h + self.models] = new
        self.n_hypotheses = h + self.models

    def absorb(self, t: int, regressor: np.ndarray, position: np.ndarray, speed: float) -> None:
        """Add sample t to the statistics of every alive segment."""
        s = self.n_slots
        d = self.d
        z = self._moment
        z[:d] = regressor
        z[d : 2 * d] = position
        np.negative(position, out=self._goal_row)
        self._goal_column[...] = self._goal_row  # a copy costs half a second negation
        np.multiply(self._moment_column, z, out=self._moment_increment)
        increment = self._increment
        size = self._moment_size
        increment[size + 1] = speed
        increment[size + 2] = speed * speed
        self._slots[:s] += increment
        if self.bells:
            self.hypothesis_row[: self.n_hypotheses] += self.bells
        L = self.max_len
        self.speed_ring[t % L] = speed
        w = L - 1 - t % L
        self._newest_first[w] = self._newest_first[w + L] = speed

    def score(self, t: int, log_hazard: float, log_stay: float) -> StepScores:
        """Viterbi score and potential of every hypothesis for its segment ending at t.

        One function (the position evidence per slot, then the speed evidence per hypothesis): at
        tens of entries per array every numpy call costs about the same, so what counts is how many.
        """
        S, H, d = self.n_slots, self.n_hypotheses, self.d
        slot_length = t + 1 - self.slot_start[:S]
        moments = self.slot_moments[:S]
        if self.position_frame == "goal":
            joint = self._centring @ moments @ self._centring_T
            joint += self._prior_block
        else:
            joint = moments[:, : 2 * d, : 2 * d] + self._prior_block
        half_log_det_A, half_log_det_post = _mniw_half_log_dets(joint, d).T
        pi_term, n_nu, gamma, stay = self._position_columns.take(slot_length, axis=1)
        # (d/2) log|A| = d (log|A| / 2) and ((n + nu)/2) log|.| = (n + nu) (log|.| / 2) bit for bit: halving is exact.
        position = pi_term - self._d * half_log_det_A
        position -= np.multiply(n_nu, half_log_det_post, out=n_nu)
        position += gamma
        position += self._position_constant
        slot_score = np.add(self.slot_prior[:S], position, out=position)
        slot_score += log_hazard
        slot_score += np.multiply(stay, log_stay, out=stay)
        slot = self.hypothesis_slot[:H]
        scores = slot_score.take(slot)
        if self.priors.speed is None:  # MCI: no bell to reject, so the potential is the Viterbi score
            return StepScores(scores, scores)
        row = self.hypothesis_row[:H]
        longest = int(slot_length[0])
        w = self.max_len - 1 - t % self.max_len
        hy_phi = self._phi_rows[row, :longest] @ self._newest_first[w : w + longest]
        hy_one, yy = self.slot_speed[:S].take(slot, axis=0).T
        table = self._bell_columns.take(row, axis=1)
        # Both posterior weights at once, (a22 hy_phi - a12 hy_one, a11 hy_one - a12 hy_phi) / |A|, as rows.
        weights = table[_ADJ_A_BY_HY_PHI] * hy_phi
        weights += np.multiply(table[_ADJ_A_BY_HY_ONE], hy_one, out=table[_ADJ_A_BY_HY_ONE])
        w1, w2 = np.divide(weights, table[_DET_A], out=weights)
        post = self._speed_S + yy
        post -= np.add(np.multiply(hy_phi, w1, out=hy_phi), hy_one * w2, out=hy_phi)
        if np.minimum.reduce(post) > 0:  # the usual step: log(post) needs no guard
            log_p = np.log(post, out=post)
        else:
            # No floating-point warnings and no errstate: max(post, smallest subnormal) is post wherever post > 0;
            # where it is not, +inf in place of its log gives the segment no support (-inf) below.
            log_p = np.log(np.maximum(post, _SMALLEST_SUBNORMAL))
            log_p[~(post > 0)] = np.inf
        log_p *= table[_HALF_N_PLUS_NU]
        log_p = np.subtract(table[_LOG_DET_TERM], log_p, out=log_p)
        log_p += table[_LOG_GAMMA]
        log_p += self._speed_constant
        bell = w1 >= self._zero  # a negative bump weight is no bell
        if self.rest_model:
            rest = self.hypothesis_model[:H] == self.bells
            n = slot_length.take(slot)
            a = n + self._rest_D_inv
            rest_log_p = self._speed_log_evidence(n, a, self._speed_S + yy - hy_one * hy_one / a, self._rest_constant)
            log_p = np.where(rest, rest_log_p, log_p)
            bell |= rest
        return StepScores(np.add(scores, np.where(bell, log_p, NEG_INF)), np.add(scores, log_p))

    def _speed_log_evidence(self, n: np.ndarray, det: np.ndarray, post: np.ndarray, constant: float) -> np.ndarray:
        nu = self._speed_nu
        with np.errstate(invalid="ignore", divide="ignore"):
            log_p = (-n / 2 * LOG_PI - 0.5 * np.log(det) - (n + nu) / 2 * np.log(post)
                     + self._speed_gamma[n] + constant)
        return np.where(post > 0, log_p, NEG_INF)

    # ------------------------------------------------------------ pruning
    def keep(self, keep: np.ndarray, scores: StepScores) -> StepScores:
        """Keep the hypotheses where ``keep`` is true (order preserved); drop slots no hypothesis uses.

        Returns the kept hypotheses' ``scores``.
        """
        if not keep.size or keep[keep.argmin()]:  # all kept (argmin: a fraction of all()'s cost). Every slot
            return scores  # is always in use by some hypothesis, so keeping all changes nothing.
        index = keep.nonzero()[0]
        slot = self.hypothesis_slot.take(index)
        # hypothesis_slot never decreases (a new slot is the highest and its hypotheses go last; keeping preserves
        # the order), so the slots still used are where a run of equal slots starts: np.unique without its sort.
        first_of_run = np.empty(index.size, dtype=bool)
        first_of_run[:1] = True
        np.not_equal(slot[1:], slot[:-1], out=first_of_run[1:])
        self._compact(index, slot[first_of_run])
        viterbi, potential = scores
        return StepScores(viterbi[index], potential[index])

    def drop_slots(self, slots: list[int], scores: StepScores) -> StepScores:
        """Drop the slots ``slots`` (ascending) with all their hypotheses; returns the rest's ``scores``.

        A slot's hypotheses are contiguous, so each slot goes by shifting what follows it down by
        slices: cheaper than the gathers of a general compaction for the one or two slots that
        the decision rule drops in a typical step.
        """
        table, slot_start, rows = self._hypothesis_table, self.slot_start, self._slots
        viterbi, potential = scores
        for slot in reversed(slots):
            S, H = self.n_slots, self.n_hypotheses
            slot_of = table[_SLOT, :H].tolist()
            first = slot_of.index(slot)
            end = H - slot_of.count(slot)
            stop = first + H - end
            table[:, first:end] = table[:, stop:H]
            table[_SLOT, first:end] -= 1
            viterbi = np.concatenate((viterbi[:first], viterbi[stop:]))
            potential = np.concatenate((potential[:first], potential[stop:]))
            slot_start[slot : S - 1] = slot_start[slot + 1 : S]
            rows[slot : S - 1] = rows[slot + 1 : S]
            self.n_slots, self.n_hypotheses = S - 1, end
        return StepScores(viterbi, potential)

    def _compact(self, index: np.ndarray, used: np.ndarray) -> None:
        """Move the hypotheses ``index`` and the slots ``used`` (both ascending) to the front, renumbering slots."""
        n, s = index.size, used.size
        kept = self._hypothesis_table.take(index, axis=1)
        if s < self.n_slots:  # some slot lost its last hypothesis: close the gaps
            self.slot_start[:s] = self.slot_start.take(used)
            self._slots[:s] = self._slots.take(used, axis=0)
            renumber = self._renumber
            renumber[used] = self._slot_numbers[:s]
            kept[_SLOT] = renumber.take(kept[_SLOT])
        self.n_slots = s
        self.n_hypotheses = n
        self._hypothesis_table[:, :n] = kept

    def drop_full_segments(self, t: int, scores: StepScores) -> StepScores:
        """Drop the hypotheses whose segment reached ``L_max`` at sample t; returns the rest's ``scores``."""
        if self.n_slots and t + 1 - self.slot_start[0] >= self.max_len:  # only the oldest slot can be (one a step)
            return self.drop_slots([0], scores)
        return scores

    def resample(self, scores: StepScores, most_kept: int | None, log_alpha: float, rng: Pcg64) -> StepScores:
        """Stratified rejection control: drop hypotheses below relative weight alpha, and keep at
        most N, the heaviest outright and the rest by stratified resampling; returns the kept ones' ``scores``.

        Weights are the *potentials*, so that a segment on the final MAP path that is not a
        bell yet is not dropped for it (the reference's filter does, and loses the MAP there).
        Kept hypotheses keep their exact Viterbi scores (no reweighting).
        """
        N = most_kept
        potential = scores.potential
        if N is None:  # no filter: the exact MAP recursion
            return scores
        top = float(potential[potential.argmax()]) if self.n_hypotheses else NEG_INF
        if self.n_hypotheses <= N and math.isfinite(top):
            # The usual step: the best potential is finite, so the rest are finite or -inf (no NaN: argmax would
            # have found it); nothing to resample, only the hypotheses below relative weight alpha go (when the
            # lowest is not, none: one reduction instead of the mask keep would test).
            threshold = top + log_alpha
            if not np.minimum.reduce(potential) >= threshold:
                return self.keep(potential >= threshold, scores)
            return scores
        finite = np.isfinite(potential)
        if not finite.any():  # nothing to weigh by (numerically degenerate): keep the newest hypotheses
            if self.n_hypotheses > N:
                keep = np.zeros(self.n_hypotheses, dtype=bool)
                keep[-N:] = True
                return self.keep(keep, scores)
            return scores
        alive = finite & (potential >= potential[finite].max() + log_alpha)
        if alive.sum() <= N:
            return self.keep(alive, scores)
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
            grid = np.floor(np.cumsum(weights[rest]) / threshold + rng.random())
            chosen = rest[np.diff(grid, prepend=0.0) >= 1]
            if chosen.size > budget:
                chosen = np.sort(chosen[np.argsort(-potential[chosen], kind="stable")[:budget]])
            keep[chosen] = True
        return self.keep(keep, scores)


def _mniw_half_log_dets(joint: np.ndarray, d: int) -> np.ndarray:
    """``log|A| / 2`` and ``log|S + Y'PY| / 2`` (columns) from the joint matrix ``[[A, H'Y], [Y'H, S + Y'Y]]``
    of each of a batch.

    ``S + Y'PY`` is the Schur complement of ``A = H'H + D^-1`` in the joint matrix, so one
    Cholesky factor gives both determinants: the sums of the logs of its diagonal's two halves.
    Where rounding made a block indefinite (near-stationary segments cancel ~11 digits) the
    segment gets no support (+inf).
    """
    try:
        factor = np.linalg.cholesky(joint) if _cholesky_lower is None else _cholesky_lower(joint)
    except (FloatingPointError, np.linalg.LinAlgError):
        sign_A, log_det_A = np.linalg.slogdet(joint[:, :d, :d])
        sign_J, log_det_J = np.linalg.slogdet(joint)
        valid = (sign_A > 0) & (sign_J > 0)
        with np.errstate(invalid="ignore"):
            return np.column_stack([np.where(valid, 0.5 * log_det_A, 0.0),
                                    np.where(valid, 0.5 * (log_det_J - log_det_A), np.inf)])
    # The diagonal's two halves as the rows of an (n, 2, d) array: one reduction for both (ndarray.sum's own).
    return np.add.reduce(np.log(factor.diagonal(0, 1, 2)).reshape(-1, 2, d), axis=2)


def _stratified_threshold(weights: np.ndarray, budget: int) -> float:
    """Fearnhead & Clifford's threshold c with ``sum(min(1, w / c)) = budget``."""
    w = np.sort(weights)[::-1]
    tail = np.cumsum(w[::-1])[::-1]  # tail[k] = sum(w[k:])
    k = np.arange(min(budget, w.size))
    c = tail[k] / (budget - k)
    valid = w[k] < c
    first = int(np.argmax(valid)) if valid.any() else k.size - 1
    return float(c[first])
