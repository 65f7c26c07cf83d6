"""The published reference implementation's whole-recording preprocessing and priors, and its engine settings.

Not causal: every statistic here looks at the whole recording (docs/design.md §2, the model). Used
by ``segment(..., reference=True)`` to reproduce published numbers, and as the
offline yardstick for the causal online mode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vmci_stream.errors import InputError
from vmci_stream.model.engine import ModelPriors
from vmci_stream.model.evidence import RegressionPrior
from vmci_stream.params import DEFAULT_PARAMS, EngineSettings


@dataclass(frozen=True)
class ReferenceInputs:
    """What the reference inference receives: time, normalised position, scaled speed, priors."""

    time_s: np.ndarray
    position: np.ndarray
    speed_scaled: np.ndarray
    priors: ModelPriors
    hazard: float


def paper_speed(time_s: np.ndarray, hand_position: np.ndarray) -> np.ndarray:
    """The reference's hand speed: ``s_0 = 0``, ``s_k = sqrt(|P_k - P_k-1|^2 / dt)`` (dt inside the root)."""
    dt = time_s[1] - time_s[0]
    speed = np.zeros(len(time_s))
    speed[1:] = np.sqrt(np.sum(np.diff(hand_position, axis=0) ** 2, axis=1) / dt)
    return speed


def reference_inputs(time_s: np.ndarray, hand_position: np.ndarray, with_speed: bool = True) -> ReferenceInputs:
    """Whole-recording normalisation and priors exactly as the reference computes them."""
    time_s = np.asarray(time_s, dtype=np.float64)
    hand_position = np.asarray(hand_position, dtype=np.float64)
    if hand_position.ndim != 2 or hand_position.shape[0] != time_s.shape[0] or time_s.shape[0] < 3:
        raise InputError(f"need at least 3 samples of (time, 3-D position), got {hand_position.shape}")
    if not (np.all(np.isfinite(hand_position)) and np.all(np.isfinite(time_s))):
        raise InputError("the reference preprocessing needs finite positions (no occlusion gaps)")
    speed = paper_speed(time_s, hand_position)
    centred = np.column_stack([c - c.mean() for c in hand_position.T])
    sd = np.array([np.sqrt(np.diff(c).var()) for c in centred.T])
    if np.any(sd == 0):
        raise InputError("a position coordinate never changes: cannot normalise")
    position = centred / sd
    speed_scaled = speed * (position.max() / speed.max())
    gamma = np.diag([np.diff(c).var(ddof=1) for c in position.T])
    position_prior = RegressionPrior(D=100.0 * np.eye(3), nu=5.0, S=gamma)
    speed_prior = None
    if with_speed:
        speed_prior = RegressionPrior(
            D=(speed_scaled.max() / 2) * np.eye(2), nu=3.0, S=np.array([[np.diff(speed_scaled).var(ddof=1)]])
        )
    return ReferenceInputs(time_s, position, speed_scaled, ModelPriors(position_prior, speed_prior), 1.0 / len(time_s))


def reference_settings(hazard: float, max_segment_samples: int, **changes: object) -> EngineSettings:
    """The published implementation's engine settings with this segment-length prior and longest segment.

    The paper's RBF bells in the normalised coordinates (``position_frame="origin"``), a change point final
    when every hypothesis agrees, no shortest segment (length-1 segments merged in the read-out), no
    boundary refinement; the filter (``particles``, ``alpha``, ``seed``) is the product's, which is the
    paper's. ``changes`` replace any of these (checked, as :meth:`EngineSettings.replace` checks).

    Examples
    --------
    >>> settings = reference_settings(0.01, 100, particles=None)
    >>> settings.speed_profile, settings.position_frame, settings.decision_lag, settings.particles
    ('rbf', 'origin', None, None)
    """
    return DEFAULT_PARAMS.engine().replace(**{
        "hazard": hazard, "max_segment_samples": max_segment_samples, "min_segment_samples": 1,
        "speed_profile": "rbf", "position_frame": "origin", "decision_lag": None, "decision_reach": 0,
        "refine_samples": 0, **changes,
    })
