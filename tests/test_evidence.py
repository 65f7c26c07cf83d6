"""Segment evidences against the golden values read out of the reference implementation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evidence_reference import assert_potentials_equal_the_formula
from vmci_stream.model.evidence import RegressionPrior, rbf_design, reference_log_evidence, speed_basis_table
from vmci_stream.model.hypotheses import HypothesisSet, ModelPriors


@pytest.fixture(scope="module")
def cases(reference_dir):
    return json.loads((reference_dir / "evidence_cases.json").read_text())["demos"]


def _priors(hyper: dict) -> tuple[RegressionPrior, RegressionPrior]:
    position = RegressionPrior(np.array(hyper["position"]["D"]), hyper["position"]["nu"], np.array(hyper["position"]["gamma"]))
    speed = RegressionPrior(np.array(hyper["velocity"]["D"]), hyper["velocity"]["nu"], np.array(hyper["velocity"]["gamma"]))
    return position, speed


def _design(position: np.ndarray, j: int, t: int) -> tuple[np.ndarray, np.ndarray]:
    targets = position[j:t]
    regressors = position[j - 1 : t - 1] if j > 0 else np.vstack([position[:1], position[: t - 1]])
    return regressors, targets


@pytest.mark.parametrize("demo", ["subject2_run1", "subject1_run6", "subject2_run4"])
def test_evidences_match_the_reference(cases, demo):
    data = cases[demo]
    x = np.array(data["inputs"]["x"])
    position = np.array(data["inputs"]["position"])
    speed = np.array(data["inputs"]["speed_scaled"])
    position_prior, speed_prior = _priors(data["hyperparameters"])
    for case in data["cases"]:
        j, t, q = case["j"], case["t"], case["q"]
        H, Y = _design(position, j, t)
        log_p, beta = reference_log_evidence(position_prior, H.T @ H, H.T @ Y, Y.T @ Y, np.array(t - j))
        # 1e-6 absolute: the tolerance of the ill-conditioned position model.
        assert abs(float(log_p) - case["exact_log_evidence_position"]) < 1e-6
        assert np.allclose(beta, case["beta_position"], atol=1e-9, rtol=1e-9)
        Hv = rbf_design(x[j:t], q)
        Yv = speed[j:t, None]
        log_v, alpha = reference_log_evidence(speed_prior, Hv.T @ Hv, Hv.T @ Yv, Yv.T @ Yv, np.array(t - j))
        expected = case["log_evidence_velocity_unrejected"]
        # 1e-10 plus the 12-significant-digit rounding of the stored value.
        assert abs(float(log_v) - expected) <= 1e-10 + 1e-11 * abs(expected)
        assert np.allclose(alpha[:, 0], case["alpha_velocity"], atol=1e-9, rtol=1e-9)
        assert (alpha[0, 0] < 0) == case["velocity_rejected"]


def test_evidence_is_vectorised_over_segments(cases):
    data = cases["subject2_run1"]
    position = np.array(data["inputs"]["position"])
    position_prior, _ = _priors(data["hyperparameters"])
    segments = [(c["j"], c["t"]) for c in data["cases"][::3]]
    stats = [(_design(position, j, t)) for j, t in segments]
    HH = np.stack([H.T @ H for H, _ in stats])
    HY = np.stack([H.T @ Y for H, Y in stats])
    YY = np.stack([Y.T @ Y for _, Y in stats])
    n = np.array([t - j for j, t in segments])
    batched, _ = reference_log_evidence(position_prior, HH, HY, YY, n)
    expected = [c["exact_log_evidence_position"] for c in data["cases"][::3]]
    assert np.allclose(batched, expected, atol=1e-6, rtol=0)


def test_basis_table_equals_design_on_a_uniform_grid():
    table = speed_basis_table(12, (0.25, 0.5, 0.75), "rbf")  # the paper's bells
    for n in (1, 2, 5, 12):
        x = 3.0 + 0.05 * np.arange(n)
        for q in (1, 2, 3):
            assert np.allclose(table[q - 1, n, :n], rbf_design(x, q)[:, 0], atol=1e-12)
            assert np.all(table[q - 1, n, n:] == 0)


@pytest.mark.parametrize("bad", [
    dict(D=-np.eye(2), nu=3.0, S=np.eye(1)),
    dict(D=np.eye(2), nu=0.5, S=np.eye(2)),
    dict(D=np.ones((2, 3)), nu=3.0, S=np.eye(1)),
    dict(D=np.eye(2), nu=3.0, S=np.array([[np.nan]])),
])
def test_improper_priors_are_refused(bad):
    with pytest.raises(ValueError, match="prior"):
        RegressionPrior(**bad)


def test_minimum_jerk_bells_vanish_at_the_ends_and_peak_where_asked():
    table = speed_basis_table(41, peaks=(0.25, 0.5, 0.75), profile="minimum_jerk")
    for q, peak in enumerate((0.25, 0.5, 0.75)):
        bell = table[q, 41, :41]
        assert bell[0] == 0 and bell[-1] == 0
        assert np.argmax(bell) == round(peak * 40) and bell.max() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="peaks"):
        speed_basis_table(5, peaks=(0.0,), profile="minimum_jerk")


@pytest.mark.parametrize("position_frame", ["origin", "goal"])
def test_engine_fast_path_equals_the_reference_formula(position_frame):
    """HypothesisSet's evidence (one Cholesky of the moment matrix, running sums, bell tables)
    equals the equation evaluated on each segment's design matrices."""
    rng = np.random.default_rng(0)
    T = 30
    positions = np.cumsum(rng.normal(0, 1, (T, 3)), axis=0)
    speeds = np.abs(rng.normal(1, 0.5, T))
    priors = ModelPriors(RegressionPrior(100 * np.eye(3), 5.0, np.diag([1.0, 2.0, 0.5])),
                         RegressionPrior(4 * np.eye(2), 3.0, 0.3 * np.eye(1)))
    peaks = (0.25, 0.5, 0.75)
    hypotheses = HypothesisSet(priors, max_segment_samples=40, most_kept=None, peaks=peaks,
                               speed_profile="minimum_jerk", rest_model=False, position_frame=position_frame)
    for t in range(T):
        hypotheses.open_segment(t, 0.0)
        hypotheses.absorb(t, positions[max(t - 1, 0)], positions[t], float(speeds[t]))
        scores = hypotheses.score(t, log_hazard=0.0, log_stay=0.0)
    table = speed_basis_table(40, peaks, "minimum_jerk")
    goal = positions[-1] if position_frame == "goal" else np.zeros(3)
    assert_potentials_equal_the_formula(hypotheses, scores, priors, table, positions, speeds, goal)
