"""What a building block looks like to the classifier: its hand trajectory relative to its start, resampled."""

from __future__ import annotations

import numpy as np

DEFAULT_POINTS = 2
"""Points per resampled trajectory. Two is the start (the origin) and the end: the displacement to the
movement's goal; chosen by measurement against 16 (docs/benchmarks.md, "Naming building blocks")."""


def trajectory_features(positions_mm: np.ndarray, points: int = DEFAULT_POINTS) -> np.ndarray:
    """The segment's hand positions relative to its first one, resampled to ``points`` instants evenly
    spaced from its start to its end (linear interpolation), in mm: ``points x 3``.

    Relative to the start, because a building block is the same movement wherever it begins; resampled
    over its own duration, because the same movement is slower or faster from one person to the next.

    Examples
    --------
    >>> reach = np.array([[100.0, 0, 0], [110, 0, 0], [130, 0, 0], [160, 0, 0], [200, 0, 0]])
    >>> trajectory_features(reach, points=3)[:, 0].tolist()
    [0.0, 30.0, 100.0]
    """
    positions_mm = np.asarray(positions_mm, dtype=np.float64)
    if positions_mm.ndim != 2 or positions_mm.shape[1] != 3 or len(positions_mm) < 2:
        raise ValueError(f"a segment needs at least 2 hand positions of 3 coordinates, got {positions_mm.shape}")
    if points < 2:
        raise ValueError(f"a resampled trajectory needs at least 2 points (start and end), got {points}")
    relative = positions_mm - positions_mm[0]
    where = np.linspace(0.0, len(relative) - 1.0, points)
    below = np.minimum(np.floor(where).astype(np.intp), len(relative) - 2)
    weight = (where - below)[:, None]
    return (1.0 - weight) * relative[below] + weight * relative[below + 1]
