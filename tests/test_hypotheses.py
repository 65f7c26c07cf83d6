"""The hypothesis set's fast paths (log-dets, bell tables, the speed ring, pruning by slices) against the plain ones."""

from __future__ import annotations

import copy
import pickle
import warnings

import numpy as np
import pytest

from evidence_reference import assert_potentials_equal_the_formula
from vmci_stream.model.evidence import RegressionPrior, speed_basis_table
from vmci_stream.model import hypotheses
from vmci_stream.model.hypotheses import HypothesisSet, ModelPriors, StepScores, _mniw_half_log_dets

PRIORS = ModelPriors(RegressionPrior(100 * np.eye(3), 5.0, np.diag([1.0, 2.0, 0.5])),
                     RegressionPrior(4 * np.eye(2), 3.0, 0.3 * np.eye(1)))


def _joint(rng: np.random.Generator, batch: int, scale: float = 1.0) -> np.ndarray:
    samples = rng.normal(0, scale, (batch, 20, 6))
    return samples.transpose(0, 2, 1) @ samples + np.diag([0.01] * 3 + [1.0] * 3)


def _numpy_half_log_dets(joint: np.ndarray) -> np.ndarray:
    log_det_A = np.linalg.slogdet(joint[:, :3, :3])[1]
    return np.column_stack([log_det_A, np.linalg.slogdet(joint)[1] - log_det_A]) / 2


@pytest.mark.parametrize("scale", [1.0, 1e-6, 1e4])
def test_half_log_dets_equal_numpy_linalg(scale):
    """Well-conditioned and near-singular batches (tiny or huge moments beside the prior) alike."""
    joint = _joint(np.random.default_rng(1), 12, scale)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        halves = _mniw_half_log_dets(joint, 3)
    np.testing.assert_allclose(halves, _numpy_half_log_dets(joint), rtol=1e-9, atol=1e-9)
    # Bit for bit the halves of the Cholesky factor's log-diagonal sums.
    log_diagonal = np.log(np.diagonal(np.linalg.cholesky(joint), axis1=1, axis2=2))
    assert np.array_equal(halves, np.column_stack([log_diagonal[:, :3].sum(axis=1), log_diagonal[:, 3:].sum(axis=1)]))


def test_an_indefinite_joint_matrix_gets_no_support_and_no_warning():
    joint = _joint(np.random.default_rng(2), 5)
    joint[3, 4, 4] = -50.0  # the Schur block is indefinite: that segment has no support
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        halves = _mniw_half_log_dets(joint, 3)
    assert halves[3, 1] == np.inf and np.isfinite(halves[3, 0])
    others = [0, 1, 2, 4]
    np.testing.assert_allclose(halves[others], _numpy_half_log_dets(joint[others]), rtol=1e-9)


@pytest.mark.parametrize("caller_errors", ["warn", "raise"])
def test_the_cholesky_gufunc_gives_np_linalg_cholesky_bit_for_bit_and_it_stands_in(monkeypatch, caller_errors):
    """The step calls numpy's private Cholesky gufunc: the same factor as the public function, the same
    half log-dets with it and without it (a numpy without it), an indefinite matrix included, whatever
    the caller's floating-point error state, and no warning."""
    assert hypotheses._cholesky_lower is not None  # this numpy has it: the fast path is what the engine runs
    joint = _joint(np.random.default_rng(3), 7)
    assert np.array_equal(hypotheses._cholesky_lower(joint), np.linalg.cholesky(joint))
    indefinite = joint.copy()
    indefinite[2, 5, 5] = -50.0
    with warnings.catch_warnings(), np.errstate(all=caller_errors):
        warnings.simplefilter("error")
        fast = [_mniw_half_log_dets(j, 3) for j in (joint, indefinite)]
        assert set(np.geterr().values()) == {caller_errors}  # the caller's error state is back, after either
        monkeypatch.setattr(hypotheses, "_cholesky_lower", None)
        public = [_mniw_half_log_dets(j, 3) for j in (joint, indefinite)]
    assert fast[1][2, 1] == np.inf
    for ours, theirs in zip(fast, public):
        assert np.array_equal(ours, theirs)


def _drive(T: int, max_len: int, most_kept: int | None,
           seed: int = 0) -> tuple[HypothesisSet, StepScores, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    positions = np.cumsum(rng.normal(0, 1, (T, 3)), axis=0)
    speeds = np.abs(rng.normal(1, 0.5, T))
    hypotheses = HypothesisSet(PRIORS, max_segment_samples=max_len, most_kept=most_kept, peaks=(0.25, 0.5, 0.75),
                               speed_profile="minimum_jerk", rest_model=False, position_frame="goal")
    for t in range(T):
        hypotheses.open_segment(t, 0.0)
        hypotheses.absorb(t, positions[max(t - 1, 0)], positions[t], float(speeds[t]))
        scores = hypotheses.drop_full_segments(t, hypotheses.score(t, log_hazard=0.0, log_stay=0.0))
        scores = hypotheses.resample(scores, most_kept, np.log(1e-20), rng)
    return hypotheses, scores, positions, speeds


def test_evidence_past_the_ring_and_after_dropping_full_segments_equals_the_formula():
    """Longer than L_max: the newest-first speeds wrap around their ring, and full segments are dropped."""
    T, max_len = 31, 10
    hypotheses, scores, positions, speeds = _drive(T, max_len, most_kept=None)
    table = speed_basis_table(max_len, (0.25, 0.5, 0.75), "minimum_jerk")
    assert hypotheses.starts().min() == T - max_len + 1 and hypotheses.n_slots == max_len - 1
    assert_potentials_equal_the_formula(hypotheses, scores, PRIORS, table, positions, speeds, goal=positions[-1])


def test_a_segment_whose_speed_residual_is_not_positive_gets_no_support_and_the_others_keep_their_scores():
    """The step takes log(post) unguarded when every residual is positive; one that is not (rounding) takes
    the guarded path, where that segment gets no support and the rest the same bits."""
    hypotheses, _, positions, speeds = _drive(9, 20, most_kept=None)
    t = 9
    hypotheses.open_segment(t, 0.0)
    hypotheses.absorb(t, positions[-1], positions[-1] + 0.5, 1.0)
    usual = hypotheses.score(t, log_hazard=-1.0, log_stay=-0.1)
    hypotheses.slot_speed[4, 1] = -1e6  # sum v^2 far below what the fit explains: post < 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        guarded = hypotheses.score(t, log_hazard=-1.0, log_stay=-0.1)
    degenerate = hypotheses.slots_of() == 4
    assert degenerate.any()
    for ours, theirs in zip(guarded, usual):
        assert np.all(ours[degenerate] == -np.inf)
        assert np.array_equal(ours[~degenerate], theirs[~degenerate])


def test_each_hypothesis_row_is_its_segment_length_times_the_bells_plus_its_bell():
    """The bell-table row moves on by Q with every sample instead of being computed from the length."""
    hypotheses, _, _, _ = _drive(25, 10, most_kept=4)
    H = hypotheses.n_hypotheses
    lengths = 25 - hypotheses.starts()
    assert np.array_equal(hypotheses.hypothesis_row[:H], lengths * hypotheses.bells + hypotheses.models_of())


@pytest.mark.parametrize("log_alpha", [-1000.0, -20.0])
def test_resampling_below_the_budget_keeps_exactly_the_hypotheses_within_alpha(log_alpha):
    """The usual step skips the mask when the lowest potential is within alpha; either way it keeps
    what the plain rule keeps (-20: some go)."""
    hypotheses, scores, _, _ = _drive(15, 30, most_kept=None)
    scores = hypotheses.keep(np.isfinite(scores.potential), scores)
    plain, before = copy.deepcopy(hypotheses), hypotheses.n_hypotheses
    resampled = hypotheses.resample(scores, 10_000, log_alpha, np.random.default_rng(0))
    kept = plain.keep(scores.potential >= scores.potential.max() + log_alpha, scores)
    assert _state(hypotheses, resampled) == _state(plain, kept)
    assert (hypotheses.n_hypotheses == before) == (log_alpha == -1000.0)


def _state(hypotheses: HypothesisSet, scores: StepScores) -> tuple:
    S, H = hypotheses.n_slots, hypotheses.n_hypotheses
    assert scores.viterbi.shape == scores.potential.shape == (H,)
    return (S, H, hypotheses.slot_start[:S].tolist(), hypotheses.slot_moments[:S].tolist(),
            hypotheses.slot_prior[:S].tolist(), hypotheses.slot_speed[:S].tolist(),
            hypotheses.hypothesis_slot[:H].tolist(), hypotheses.hypothesis_model[:H].tolist(),
            hypotheses.hypothesis_row[:H].tolist(), scores.viterbi.tolist(), scores.potential.tolist())


@pytest.mark.parametrize("dropped", [[0], [3], [2, 3, 7], [11]])
def test_dropping_slots_by_slices_equals_keeping_the_rest(dropped):
    hypotheses, scores, _, _ = _drive(12, 40, most_kept=None)
    # Some slots with fewer hypotheses than models, as after pruning.
    scores = hypotheses.keep(~np.isin(np.arange(hypotheses.n_hypotheses), [1, 5, 6, 20]), scores)
    step = _state(hypotheses, scores)
    by_slices, by_mask = copy.deepcopy(hypotheses), copy.deepcopy(hypotheses)
    sliced = by_slices.drop_slots(dropped, scores)
    masked = by_mask.keep(~np.isin(by_mask.slots_of(), dropped), scores)
    assert _state(by_slices, sliced) == _state(by_mask, masked)
    assert by_slices.n_slots == hypotheses.n_slots - len(dropped)
    assert _state(hypotheses, scores) == step  # the step's scores are a value: pruning returns new ones


def test_a_restored_set_keeps_its_views_on_its_own_arrays():
    """Unpickling copies views: the named views must be bound again to the restored arrays."""
    hypotheses, _, positions, speeds = _drive(8, 20, most_kept=5)
    restored = pickle.loads(pickle.dumps(hypotheses))
    scores: list[StepScores] = []
    for h in (hypotheses, restored):
        h.open_segment(8, 0.0)
        assert h.n_hypotheses <= 5 + h.models
        h.absorb(8, positions[-1], positions[-1] + 0.5, 1.0)
        scores.append(h.score(8, log_hazard=-1.0, log_stay=-0.1))
    assert _state(restored, scores[1]) == _state(hypotheses, scores[0])
    assert np.shares_memory(restored.slot_moments, restored._slots)
    assert np.shares_memory(restored.hypothesis_slot, restored._hypothesis_table)
