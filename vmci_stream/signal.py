"""Signal path from source frames to segmentation-rate samples (design §4).

Every stage keeps its own bounded state, so frames can be pushed one at a time
at the source rate (up to 500 Hz) and the output equals what the same stage
gives on the whole recording at once.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from scipy import signal as scipy_signal

from vmci_stream.errors import InputError

DownsampleMode = Literal["filter", "pick"]


def decimation_factor(source_rate_hz: float, target_rate_hz: float) -> int:
    """Integer ratio of the two rates; other ratios are refused rather than resampled silently."""
    if not (np.isfinite(source_rate_hz) and source_rate_hz > 0):
        raise InputError(f"source rate must be a positive number of Hz, got {source_rate_hz}")
    ratio = source_rate_hz / target_rate_hz
    factor = int(round(ratio))
    if factor < 1 or abs(ratio - factor) > 1e-6 * ratio:
        raise InputError(
            f"source rate {source_rate_hz:g} Hz is not an integer multiple of the segmentation rate {target_rate_hz:g} Hz"
        )
    return factor


class Downsampler:
    """Anti-aliasing low-pass + decimation with state across frames, or plain decimation.

    ``mode="filter"``: a causal 2nd-order Butterworth low-pass at 0.4 x the target
    rate (8 Hz for 20 Hz), run with ``sosfilt`` and its state ``zi``, then every
    ``factor``-th frame, starting with the first. ``mode="pick"`` keeps every
    ``factor``-th frame unfiltered: the paper protocol's rows 0, 3, 6, ...

    Examples
    --------
    >>> down = Downsampler(60.0, 20.0, mode="pick")
    >>> [down.push(np.array([float(k), 0.0, 0.0])) is not None for k in range(4)]
    [True, False, False, True]
    """

    def __init__(self, source_rate_hz: float, target_rate_hz: float, mode: DownsampleMode = "filter") -> None:
        self.factor = decimation_factor(source_rate_hz, target_rate_hz)
        self.mode = mode
        if mode not in ("filter", "pick"):
            raise ValueError(f"downsample mode must be 'filter' or 'pick', got {mode!r}")
        self._sos = None
        if mode == "filter" and self.factor > 1:
            self._sos = scipy_signal.butter(2, 0.4 * target_rate_hz, fs=source_rate_hz, output="sos")
        self._zi: np.ndarray | None = None
        self._phase = 0

    @property
    def state_bytes(self) -> int:
        return 0 if self._zi is None else int(self._zi.nbytes)

    def push(self, hand_position: np.ndarray) -> np.ndarray | None:
        """One source frame in; the filtered position when a segmentation-rate sample is due, else None."""
        value = hand_position
        if self._sos is not None:
            if self._zi is None:
                # Start in steady state at the first frame, so the filter does not ring up from zero.
                self._zi = scipy_signal.sosfilt_zi(self._sos)[:, :, None] * hand_position[None, None, :]
            out, self._zi = scipy_signal.sosfilt(self._sos, hand_position[None, :], axis=0, zi=self._zi)
            value = out[0]
        due = self._phase == 0
        self._phase = (self._phase + 1) % self.factor
        return value if due else None
