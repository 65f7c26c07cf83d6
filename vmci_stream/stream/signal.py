"""Signal path from source frames to segmentation-rate samples (docs/design.md §4, signal path).

Every stage keeps its own bounded state, so frames can be pushed one at a time
at the source rate (up to 500 Hz) and the output equals what the same stage
gives on the whole recording at once.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from vmci_stream.errors import InputError
from vmci_stream.params import DownsampleMode

MAX_SOURCE_RATE_HZ = 100_000.0
"""Ten times any motion-capture camera's frame rate; far above it the anti-aliasing filter's design degrades
(its initial state is a singular system at 1e12 Hz), so such a rate is refused as corrupt input."""


def decimation_factor(source_rate_hz: float, target_rate_hz: float) -> int:
    """Integer ratio of the two rates; other ratios are refused rather than resampled silently."""
    if not (np.isfinite(source_rate_hz) and 0 < source_rate_hz <= MAX_SOURCE_RATE_HZ):
        raise InputError(f"source rate must be a positive number of Hz up to {MAX_SOURCE_RATE_HZ:g}, "
                         f"got {source_rate_hz}")
    ratio = source_rate_hz / target_rate_hz
    factor = int(round(ratio))
    if factor < 1 or abs(ratio - factor) > 1e-6 * ratio:
        raise InputError(
            f"source rate {source_rate_hz:g} Hz is not an integer multiple of the segmentation rate {target_rate_hz:g} Hz"
        )
    return factor


def butterworth_low_pass(cutoff_hz: float, rate_hz: float) -> tuple[float, float, float, float, float]:
    """Second-order Butterworth low-pass ``(b0, b1, b2, a1, a2)`` (``a0 = 1``), by the pre-warped bilinear transform.

    The closed form of ``scipy.signal.butter(2, cutoff_hz, fs=rate_hz)``, without importing scipy on the
    serving path (its import costs about a second and tens of MB on a small computer).

    Examples
    --------
    >>> b0, b1, b2, a1, a2 = butterworth_low_pass(8.0, 60.0)
    >>> round((b0 + b1 + b2) / (1 + a1 + a2), 12)  # unit gain at DC
    1.0
    """
    if not (0 < cutoff_hz < rate_hz / 2):
        raise InputError(f"low-pass cut-off {cutoff_hz:g} Hz must lie between 0 and half the rate {rate_hz:g} Hz")
    k = math.tan(math.pi * cutoff_hz / rate_hz)
    k2 = k * k
    norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k2)
    b0 = k2 * norm
    return b0, 2.0 * b0, b0, 2.0 * (k2 - 1.0) * norm, (1.0 - math.sqrt(2.0) * k + k2) * norm


def step_steady_state(b0: float, b1: float, b2: float, a1: float, a2: float) -> tuple[float, float]:
    """State ``(z1, z2)`` of the transposed direct form II biquad after a unit step has settled.

    The closed form of ``scipy.signal.sosfilt_zi`` for one section: with ``y = H(1)`` the DC gain,
    ``y = b0 + z1`` and ``z2 = b2 - a2 y``.
    """
    dc_gain = (b0 + b1 + b2) / (1.0 + a1 + a2)
    return dc_gain - b0, b2 - a2 * dc_gain


class Downsampler:
    """Anti-aliasing low-pass + decimation with state across frames, or plain decimation.

    ``mode="filter"``: a causal 2nd-order Butterworth low-pass at 0.4 x the target
    rate (8 Hz for 20 Hz), one biquad in transposed direct form II (scipy's
    ``sosfilt`` recurrence) whose state carries over from frame to frame, then
    every ``factor``-th frame, starting with the first. ``mode="pick"`` keeps every
    ``factor``-th frame unfiltered: the paper protocol's rows 0, 3, 6, ...

    The biquad runs on Python floats: for one 3-D frame that is ~10x cheaper than a
    numpy/scipy call, and at 500 Hz per rig this is the cost of every frame.

    Examples
    --------
    >>> down = Downsampler(60.0, 20.0, mode="pick")
    >>> [down.push((float(k), 0.0, 0.0)) is not None for k in range(4)]
    [True, False, False, True]
    """

    def __init__(self, source_rate_hz: float, target_rate_hz: float, mode: DownsampleMode = "filter", *,
                 phase: int = 0) -> None:
        self.factor = decimation_factor(source_rate_hz, target_rate_hz)
        if not (isinstance(phase, int) and 0 <= phase < self.factor):
            raise ValueError(f"phase must be an integer in [0, {self.factor}), got {phase!r}")
        if mode not in ("filter", "pick"):
            raise ValueError(f"downsample mode must be 'filter' or 'pick', got {mode!r}")
        self.mode = mode
        self._filtered = mode == "filter" and self.factor > 1
        if self._filtered:
            self._b0, self._b1, self._b2, self._a1, self._a2 = butterworth_low_pass(0.4 * target_rate_hz, source_rate_hz)
            self._zi = step_steady_state(self._b0, self._b1, self._b2, self._a1, self._a2)
        # The filter's two delay lines, one value per coordinate each; None before the first frame.
        self._z: tuple[list[float], list[float]] | None = None
        self._phase = phase

    @property
    def phase(self) -> int:
        """Where the next frame falls in the cycle of ``factor`` frames: 0 when it is sampled."""
        return self._phase

    @property
    def state_bytes(self) -> int:
        return 0 if self._z is None else 6 * 8

    def push(self, hand_position: Sequence[float]) -> np.ndarray | None:
        """One source frame in; the (filtered) position when a segmentation-rate sample is due, else None."""
        out: Sequence[float] = hand_position
        if self._filtered:
            if self._z is None:
                # Start in steady state at the first frame, so the filter does not ring up from zero.
                self._z = [self._zi[0] * x for x in hand_position], [self._zi[1] * x for x in hand_position]
            b0, b1, b2, a1, a2, (z1, z2) = self._b0, self._b1, self._b2, self._a1, self._a2, self._z
            filtered = []
            for c, x in enumerate(hand_position):
                y = b0 * x + z1[c]
                z1[c] = b1 * x - a1 * y + z2[c]
                z2[c] = b2 * x - a2 * y
                filtered.append(y)
            out = filtered
        due = self._phase == 0
        self._phase = (self._phase + 1) % self.factor
        return np.array(out, dtype=np.float64) if due else None
