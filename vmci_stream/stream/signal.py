"""Signal path from source frames to segmentation-rate samples (docs/design.md §4, signal path).

Every stage keeps its own bounded state, so frames can be pushed one at a time
at the source rate (up to 500 Hz) and the output equals what the same stage
gives on the whole recording at once.

Any source rate at or above the segmentation rate is taken: the segmentation-rate
samples are the instants ``m / rate_hz`` after the stream's first frame, which fall on
frames when the ratio of the rates is an integer (500 Hz to 20 Hz: every 25th frame) and
between two frames otherwise (250 Hz: every 12.5th). An instant between two frames is
given by the frame just before it, extrapolated along the filtered signal, so that no
sample waits for a later frame. The ratio is kept as a fraction ``p / q`` and the next
instant as an integer count of ``1 / q`` frames, so that the grid never drifts however
long the stream runs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from fractions import Fraction

import numpy as np

from vmci_stream.errors import InputError
from vmci_stream.params import DownsampleMode

MAX_SOURCE_RATE_HZ = 100_000.0
"""Ten times any motion-capture camera's frame rate; far above it the anti-aliasing filter's design degrades
(its initial state is a singular system at 1e12 Hz), so such a rate is refused as corrupt input."""
MAX_RATIO_DENOMINATOR = 1000
"""The finest fraction of a frame the sampling instants are placed on: 29.97 Hz or 119.88 Hz are exact
(119.88 / 20 = 2997 / 500), and any other ratio is within one part in a million of its fraction."""
_INTEGER_TOLERANCE = 1e-6
"""A ratio this close (relatively) to an integer is that integer: a clock's rounding (59.99999 Hz) keeps the
frames the sampled ones."""


def rate_ratio(source_rate_hz: float, target_rate_hz: float) -> Fraction:
    """Source frames per segmentation-rate sample, as the fraction the sampling grid is counted in.

    Examples
    --------
    >>> rate_ratio(500.0, 20.0), rate_ratio(250.0, 20.0), rate_ratio(119.88, 20.0)
    (Fraction(25, 1), Fraction(25, 2), Fraction(2997, 500))
    >>> rate_ratio(0.0, 20.0)
    Traceback (most recent call last):
    ...
    vmci_stream.errors.InputError: source rate must be a positive number of Hz up to 100000, got 0
    """
    if not (math.isfinite(source_rate_hz) and 0 < source_rate_hz <= MAX_SOURCE_RATE_HZ):
        raise InputError(f"source rate must be a positive number of Hz up to {MAX_SOURCE_RATE_HZ:g}, "
                         f"got {source_rate_hz:g}")
    if source_rate_hz < target_rate_hz:
        raise InputError(f"source rate {source_rate_hz:g} Hz is below the segmentation rate {target_rate_hz:g} Hz: "
                         "frames are downsampled, never invented")
    ratio = source_rate_hz / target_rate_hz
    if abs(ratio - round(ratio)) <= _INTEGER_TOLERANCE * ratio:
        return Fraction(round(ratio))
    return Fraction(ratio).limit_denominator(MAX_RATIO_DENOMINATOR)


def decimation_factor(source_rate_hz: float, target_rate_hz: float) -> float:
    """Source frames per segmentation-rate sample (3.0 from 60 Hz to 20 Hz, 12.5 from 250 Hz): the ``k`` of the
    paper protocol's frame-to-sample map ``round(F / k) - round(F_0 / k)``."""
    return float(rate_ratio(source_rate_hz, target_rate_hz))


def sample_positions(ratio: Fraction, samples: int) -> np.ndarray:
    """Where the first ``samples`` segmentation-rate samples fall, in source frames from the stream's first
    (integers when the ratio is one)."""
    return np.arange(samples) * ratio.numerator / ratio.denominator


def sample_times(time_s: np.ndarray, ratio: Fraction, samples: int) -> np.ndarray:
    """The times of the first ``samples`` samples of a recording of frames ``time_s`` (two at least) without long
    gaps: the frames' own times on an integer ratio, else each instant's, between (or, for the last, after) the
    frames around it."""
    if ratio.denominator == 1:
        return time_s[:: ratio.numerator][:samples]
    positions = sample_positions(ratio, samples)
    before = np.minimum(np.floor(positions).astype(np.int64), time_s.size - 2)
    return time_s[before] + (positions - before) * (time_s[before + 1] - time_s[before])


def sampled_frames(ratio: Fraction, frames: int) -> np.ndarray:
    """Index of the frame that gives each sampling instant within ``frames`` frames: the last at or before it
    (every ``k``-th frame on an integer ratio), the paper protocol's plain decimation at any rate.

    >>> sampled_frames(Fraction(25, 2), 40).tolist()
    [0, 12, 25, 37]
    """
    q, p = ratio.denominator, ratio.numerator
    count = (frames * q - 1) // p + 1 if frames > 0 else 0
    return np.arange(count) * p // q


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
    """Anti-aliasing low-pass + sampling at the segmentation rate with state across frames, or plain decimation.

    ``mode="filter"``: a causal 2nd-order Butterworth low-pass at 0.4 x the target
    rate (8 Hz for 20 Hz), one biquad in transposed direct form II (scipy's
    ``sosfilt`` recurrence) whose state carries over from frame to frame, then the
    filtered signal at each sampling instant ``m / target`` after the first frame: the
    frame's own value where the instant falls on a frame (every ``k``-th frame on an
    integer ratio), else the last filtered frame before the instant, extrapolated to it
    along the line through the frame before that one. The sample is given by the frame
    at or before its instant, never a later one: it waits for nothing, as on an integer
    ratio. The filter is the same at any ratio, so is the anti-aliasing; the
    extrapolation reaches less than a frame ahead (8 ms at 125 Hz) along a path
    low-passed at 0.4 x the target, so it misses the filtered path by a fraction of a
    millimetre (a hand at 1 m/s turning within a frame). ``mode="pick"`` keeps the frame at or before each instant
    unfiltered: on an integer ratio the paper protocol's rows 0, 3, 6, ...

    The state is the filter's two delay lines, the previous frame and an integer below
    the ratio's numerator (where the next instant lies): bounded however long the stream.
    The biquad runs on Python floats: for one 3-D frame that is ~10x cheaper than a
    numpy/scipy call, and at 500 Hz per rig this is the cost of every frame.

    Examples
    --------
    >>> down = Downsampler(60.0, 20.0, mode="pick")
    >>> [down.push((float(k), 0.0, 0.0)) is not None for k in range(4)]
    [True, False, False, True]
    >>> down = Downsampler(50.0, 20.0)  # instants every 2.5 frames: 0, 2.5 (given by frame 2), 5
    >>> [(k, down.lead_frames) for k in range(6) if down.push((1.0, 2.0, 3.0)) is not None]
    [(0, 0.0), (2, 0.5), (5, 0.0)]
    """

    def __init__(self, source_rate_hz: float, target_rate_hz: float, mode: DownsampleMode = "filter") -> None:
        self.ratio = rate_ratio(source_rate_hz, target_rate_hz)
        if mode not in ("filter", "pick"):
            raise ValueError(f"downsample mode must be 'filter' or 'pick', got {mode!r}")
        self.mode = mode
        self._p, self._q = self.ratio.numerator, self.ratio.denominator
        self._filtered = mode == "filter" and self.ratio > 1
        if self._filtered:
            self._b0, self._b1, self._b2, self._a1, self._a2 = butterworth_low_pass(0.4 * target_rate_hz, source_rate_hz)
            self._zi = step_steady_state(self._b0, self._b1, self._b2, self._a1, self._a2)
        # The filter's two delay lines, one value per coordinate each; None before the first frame.
        self._z: tuple[list[float], list[float]] | None = None
        self._previous: Sequence[float] | None = None
        """The previous frame's (filtered) position: with the latest, the line an instant after it lies on."""
        self._next = self._q
        """Where the next sampling instant lies after the latest frame pushed, in 1/q frames: the first frame
        (one frame after none) is sampled."""
        self.lead_frames = 0.0
        """How far the latest sample's instant lies after the frame that gave it, in frames (0 on a frame)."""

    @property
    def frames_per_sample(self) -> float:
        return float(self.ratio)

    @property
    def state_bytes(self) -> int:
        return 0 if self._previous is None else (9 if self._filtered else 3) * 8

    def skip(self, frames: int) -> None:
        """``frames`` frames the stream does not have (a long gap): the sampling grid moves on by them without a
        sample, and the filter starts afresh at the next frame (the movement across the gap is unknown)."""
        if frames < 0:
            raise ValueError(f"cannot skip a negative number of frames: {frames}")
        after = self._next - frames * self._q
        if after < self._q:  # the instants before the next frame, within the gap, are passed over
            after += -((after - self._q) // self._p) * self._p
        self._next = after
        self._z = None
        self._previous = None

    def push(self, hand_position: Sequence[float]) -> np.ndarray | None:
        """One source frame in; the (filtered) position when a segmentation-rate instant has come, else None."""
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
        previous = self._previous
        self._previous = out
        due = self._next - self._q  # the next instant after this frame, in 1/q frames
        if due >= self._q:  # beyond the next frame: that one (or a later) gives it
            self._next = due
            return None
        self._next = due + self._p
        if due == 0 or not self._filtered or previous is None:
            # On this frame; or the frame itself (plain decimation); or the first frame after a start, where the
            # filter started in steady state, as if the stream had stood still at this frame before it.
            self.lead_frames = 0.0 if due == 0 or not self._filtered else due / self._q
            return np.array(out, dtype=np.float64)
        lead = due / self._q
        self.lead_frames = lead
        return np.array([y + lead * (y - y0) for y, y0 in zip(out, previous)], dtype=np.float64)
