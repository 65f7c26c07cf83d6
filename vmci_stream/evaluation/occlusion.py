"""Occlusions in bursts: the hand marker hidden for runs of frames, as when a hand turns away from the cameras.

Real occlusions are not single lost frames spread evenly: a marker stays hidden for a tenth of a second or
more. :class:`Occlusion` says how much of a recording to hide and in bursts of which lengths;
:func:`occlusion_mask` draws the bursts for one recording, reproducibly from a seed (``vmci evaluate
--occlude FRACTION:MIN_S:MAX_S --seed N``), to score a method on what cameras lose.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np

from vmci_stream.errors import InputError

MAX_FRACTION = 0.5
"""Hiding more than half a recording leaves too little to segment to say anything about the method."""


@dataclass(frozen=True)
class Occlusion:
    """Hide ``fraction`` of a recording's frames in bursts whose lengths are uniform in [``min_s``, ``max_s``].

    Examples
    --------
    >>> Occlusion.parse("0.05:0.1:0.3")
    Occlusion(fraction=0.05, min_s=0.1, max_s=0.3)
    >>> Occlusion.parse("0.05:0.3:0.1")
    Traceback (most recent call last):
    ...
    vmci_stream.errors.InputError: occlusion bursts: MIN_S must be positive and at most MAX_S, got 0.3 and 0.1
    """

    fraction: float
    min_s: float
    max_s: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.fraction) and 0 <= self.fraction <= MAX_FRACTION):
            raise InputError(f"occlusion fraction must be in [0, {MAX_FRACTION:g}], got {self.fraction}")
        if not (math.isfinite(self.min_s) and math.isfinite(self.max_s) and 0 < self.min_s <= self.max_s):
            raise InputError(f"occlusion bursts: MIN_S must be positive and at most MAX_S, got {self.min_s} and "
                             f"{self.max_s}")

    @classmethod
    def parse(cls, text: str) -> Occlusion:
        """``FRACTION:MIN_S:MAX_S``, e.g. ``0.05:0.1:0.3``: 5 % of the frames, in bursts of 0.1 to 0.3 s."""
        parts = text.split(":")
        if len(parts) != 3:
            raise InputError(f"occlusion wants FRACTION:MIN_S:MAX_S, e.g. 0.05:0.1:0.3; got {text!r}")
        try:
            fraction, min_s, max_s = (float(part) for part in parts)
        except ValueError:
            raise InputError(f"occlusion wants three numbers FRACTION:MIN_S:MAX_S, got {text!r}") from None
        return cls(fraction, min_s, max_s)

    def as_dict(self, seed: int) -> dict:
        return {"fraction": self.fraction, "min_s": self.min_s, "max_s": self.max_s, "seed": seed}


def occlusion_mask(frames: int, rate_hz: float, occlusion: Occlusion, seed: int, name: str = "") -> np.ndarray:
    """Which of ``frames`` frames at ``rate_hz`` are hidden: bursts drawn until ``occlusion.fraction`` is hidden,
    to within one burst of ``min_s``.

    Bursts never touch each other (each is a separate occlusion) and never cover the first or last frame (a
    recording begins and ends seen). The draw depends on ``seed`` and ``name`` only, so each demonstration of
    a set gets its own bursts and a rerun the same ones.

    Examples
    --------
    >>> mask = occlusion_mask(6000, 500.0, Occlusion(0.05, 0.1, 0.3), seed=0, name="demo")
    >>> round(float(mask.mean()), 2), bool(mask[0] or mask[-1])
    (0.05, False)
    """
    if frames < 0 or not (math.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(f"occlusion needs frames >= 0 and a positive rate, got {frames} frames at {rate_hz} Hz")
    hidden = np.zeros(frames, dtype=bool)
    target = int(round(occlusion.fraction * frames))
    shortest = max(1, int(round(occlusion.min_s * rate_hz)))
    longest = max(shortest, int(round(occlusion.max_s * rate_hz)))
    if target == 0 or frames < shortest + 4:
        return hidden
    rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
    count = 0
    # Rejection sampling of burst positions; the attempts are bounded so that a fraction the recording cannot
    # hold in separate bursts ends short of it rather than looping.
    for _ in range(100 * (target // shortest + 1)):
        if target - count < shortest:  # within one shortest burst of the fraction: no burst shorter than MIN_S
            break
        length = min(int(rng.integers(shortest, longest + 1)), target - count)
        start = int(rng.integers(1, frames - length - 1))
        # one seen frame on either side keeps bursts apart
        if hidden[start - 1:start + length + 1].any():
            continue
        hidden[start:start + length] = True
        count += length
    return hidden
