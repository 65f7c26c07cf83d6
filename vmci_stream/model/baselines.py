"""The locMin baseline: a change point wherever the hand speed is the minimum of a centred window."""

from __future__ import annotations

import numpy as np

from vmci_stream.errors import InputError


def local_minima(hand_speed: np.ndarray, half_window: int) -> list[int]:
    """Indices k where ``speed[k] <= min(speed[k-h .. k+h])`` (truncated at the ends), runs collapsed to their first.

    Examples
    --------
    >>> local_minima(np.array([0.0, 1, 2, 1, 0.5, 1, 2, 2]), half_window=2)
    [0, 4]
    """
    speed = np.asarray(hand_speed, dtype=np.float64)
    if speed.ndim != 1:
        raise InputError(f"hand_speed must be one-dimensional, got shape {speed.shape}")
    if half_window < 0:
        raise InputError(f"half_window must be >= 0, got {half_window}")
    n = speed.size
    padded = np.concatenate([np.full(half_window, np.inf), speed, np.full(half_window, np.inf)])
    windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * half_window + 1)
    hits = np.flatnonzero(speed <= windows.min(axis=1)) if n else np.array([], dtype=int)
    return [int(k) for i, k in enumerate(hits) if i == 0 or hits[i - 1] != k - 1]


class LocalMinimumDetector:
    """Online locMin: a hit at k is known once the ``half_window`` samples after it have arrived.

    Examples
    --------
    >>> detector = LocalMinimumDetector(half_window=2)
    >>> [k for v in [0.0, 1, 2, 1, 0.5, 1, 2, 2] for k in detector.update(v)] + detector.finish()
    [0, 4]
    """

    def __init__(self, half_window: int) -> None:
        if not (isinstance(half_window, int) and half_window >= 0):
            raise ValueError(f"half_window must be a non-negative integer, got {half_window!r}")
        self.half_window = half_window
        self._recent = np.full(2 * half_window + 1, np.inf)
        self._t = 0
        self._last_hit = -2

    @property
    def state_bytes(self) -> int:
        return self._recent.nbytes + 16

    def _decide(self, k: int) -> list[int]:
        centre = self._recent[self.half_window]
        hit = bool(centre <= self._recent.min())
        previous, self._last_hit = self._last_hit, (k if hit else self._last_hit)
        return [k] if hit and previous != k - 1 else []

    def update(self, hand_speed: float) -> list[int]:
        if not np.isfinite(hand_speed):
            raise InputError(f"non-finite hand speed at sample {self._t}: {hand_speed}")
        self._recent = np.roll(self._recent, -1)
        self._recent[-1] = hand_speed
        self._t += 1
        k = self._t - 1 - self.half_window
        return self._decide(k) if k >= 0 else []

    def feed(self, hand_speed: float) -> list[int]:
        """:meth:`update`, as every online segmenter takes a sample (vmci_stream.segmenters)."""
        return self.update(hand_speed)

    def finish(self) -> list[int]:
        hits = []
        for _ in range(min(self.half_window, self._t)):
            self._recent = np.roll(self._recent, -1)
            self._recent[-1] = np.inf
            self._t += 1
            hits += self._decide(self._t - 1 - self.half_window)
        return hits
