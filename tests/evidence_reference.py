"""The check shared by the evidence tests: every hypothesis' potential against the equation on its segment."""

from __future__ import annotations

import numpy as np
import pytest

from vmci_stream.model.evidence import reference_log_evidence
from vmci_stream.model.hypotheses import HypothesisSet, ModelPriors, StepScores


def assert_potentials_equal_the_formula(hypotheses: HypothesisSet, scores: StepScores, priors: ModelPriors,
                                        table: np.ndarray, positions: np.ndarray, speeds: np.ndarray,
                                        goal: np.ndarray) -> None:
    """After ``T = len(positions)`` samples, each alive hypothesis' potential (in ``scores``, the step's) is its
    model prior plus the reference evidence of its segment's positions (AR(1), centred on ``goal``) and speeds
    (bell ``table``)."""
    T = len(positions)
    regressors = np.vstack([positions[:1], positions[:-1]])
    for start, model, potential in zip(hypotheses.starts(), hypotheses.models_of(), scores.potential):
        n = T - int(start)
        H, Y = regressors[start:] - goal, positions[start:] - goal
        position, _ = reference_log_evidence(priors.position, H.T @ H, H.T @ Y, Y.T @ Y, np.array(n))
        Hv = np.column_stack([table[model, n, :n], np.ones(n)])
        Yv = speeds[start:, None]
        speed, _ = reference_log_evidence(priors.speed, Hv.T @ Hv, Hv.T @ Yv, Yv.T @ Yv, np.array(n))
        assert potential == pytest.approx(hypotheses.log_model_prior + float(position) + float(speed), abs=1e-7)
