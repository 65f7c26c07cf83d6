"""The latest segmentation-rate hand positions of a stream, so that a closed segment can be looked at again.

A labeller names a building block once its final change point arrives, up to
``decision_lag_s + boundary_refine_s`` after it ended, so it needs the hand
positions of the whole segment then. The history keeps the newest
``capacity`` samples in one preallocated array (a ring): bounded memory, one
row write per sample.
"""

from __future__ import annotations

import numpy as np


class SampleHistory:
    """The newest ``capacity`` segmentation-rate samples (filtered hand positions in mm), by stream sample index.

    Parameters
    ----------
    capacity
        Samples kept; older ones are overwritten.

    Examples
    --------
    >>> history = SampleHistory(3)
    >>> for k in range(5):
    ...     history.append(np.array([k, 0.0, 0.0]))
    >>> history.oldest_index, history.samples
    (2, 5)
    >>> history.span(0, 4)[:, 0].tolist()  # what is still held of samples 0..4
    [2.0, 3.0, 4.0]
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 2:
            raise ValueError(f"a sample history needs a capacity of at least 2, got {capacity}")
        self.capacity = int(capacity)
        self._ring = np.zeros((self.capacity, 3), dtype=np.float64)
        self.samples = 0
        """Samples appended so far: the next sample's stream index."""

    @property
    def oldest_index(self) -> int:
        return max(0, self.samples - self.capacity)

    @property
    def state_bytes(self) -> int:
        return self._ring.nbytes + 16

    def append(self, position_mm: np.ndarray) -> None:
        self._ring[self.samples % self.capacity] = position_mm
        self.samples += 1

    def span(self, start_index: int, end_index: int) -> np.ndarray:
        """Positions of samples ``start_index..end_index`` inclusive, as far as they are still held (a copy)."""
        start = max(start_index, self.oldest_index)
        end = min(end_index, self.samples - 1)
        if end < start:
            return np.empty((0, 3))
        rows = np.arange(start, end + 1) % self.capacity
        return self._ring[rows]
