"""Distances between resampled trajectories (``points x 3``, mm): Euclidean and dynamic time warping.

Both are vectorised over the gallery: one query against every example at once,
since a gallery is small (K examples per class) and a call per example would cost
more in Python overhead than in arithmetic.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

Distance = Literal["euclidean", "dtw"]
DISTANCES: tuple[Distance, ...] = ("euclidean", "dtw")


def euclidean_distances(query: np.ndarray, examples: np.ndarray) -> np.ndarray:
    """RMS distance (mm) between corresponding points: ``examples`` is ``G x points x 3``, the result ``G``.

    Examples
    --------
    >>> a = np.zeros((2, 3)); b = np.array([[[0.0, 0, 0], [3, 4, 0]]])
    >>> euclidean_distances(a, b).tolist()
    [3.5355339059327378]
    """
    return np.sqrt(np.mean(np.sum((examples - query) ** 2, axis=2), axis=1))


def dtw_distances(query: np.ndarray, examples: np.ndarray) -> np.ndarray:
    """Dynamic time warping (mm): the cheapest monotone alignment of the points, summed point distances
    along it divided by the number of points of both (so it compares with :func:`euclidean_distances`).

    Row by row over the query's points, every example at once. Within a row the recursion
    ``D[i, j] = c[i, j] + min(D[i-1, j-1], D[i-1, j], D[i, j-1])`` has a horizontal chain; it is solved in
    closed form: with ``t[j] = c[i, j] + min(D[i-1, j-1], D[i-1, j])`` and ``C`` the running sum of row
    ``c[i]``, ``D[i, j] = C[j] + min over k <= j of (t[k] - C[k])``.

    Examples
    --------
    >>> line = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    >>> late = np.array([[[0.0, 0, 0], [0, 0, 0], [1, 0, 0], [3, 0, 0]]])  # the same line, started late
    >>> float(dtw_distances(line, late)[0]) < float(euclidean_distances(line, late)[0])
    True
    """
    # |a - b|^2 = |a|^2 + |b|^2 - 2 a.b: one matrix product instead of a G x n x m x 3 difference array
    # (five times slower here); rounding can leave tiny negatives, hence the floor at 0.
    squared = (np.sum(query**2, axis=1)[None, :, None] + np.sum(examples**2, axis=2)[:, None, :]
               - 2.0 * (query @ np.swapaxes(examples, 1, 2)))  # G x n (query) x m (example)
    cost = np.sqrt(np.maximum(squared, 0.0))
    running = np.cumsum(cost, axis=2)
    groups, n, m = cost.shape
    # previous[:, j + 1] is D[i - 1, j]; previous[:, 0] is the border: 0 before the first row, inf after.
    previous = np.full((groups, m + 1), np.inf)
    previous[:, 0] = 0.0
    step = np.empty((groups, m))
    for i in range(n):
        np.minimum(previous[:, :-1], previous[:, 1:], out=step)
        step += cost[:, i]
        step -= running[:, i]
        np.minimum.accumulate(step, axis=1, out=previous[:, 1:])
        previous[:, 1:] += running[:, i]
        previous[:, 0] = np.inf
    return previous[:, m] / (n + m)


def distances(name: Distance, query: np.ndarray, examples: np.ndarray) -> np.ndarray:
    """The named distance from ``query`` to each of ``examples``."""
    if name == "euclidean":
        return euclidean_distances(query, examples)
    if name == "dtw":
        return dtw_distances(query, examples)
    raise ValueError(f"unknown distance {name!r}: one of {', '.join(DISTANCES)}")
