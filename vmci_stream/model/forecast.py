"""When the open building block ends: a forecast from the speed model's own bell (docs/design.md §5.1).

The speed model of §2 says a segment's hand speed is one bell over the segment's span plus a constant,
``v_k = a1 phi(u_k) + a2 + e`` with ``u = k / (L - 1)`` for a segment of ``L`` samples. While a segment is
open only its first ``n`` samples are known. Each candidate length ``L >= n`` and bell ``q`` explains them
with the first ``n`` values of the ``L``-sample bell, and the model's conjugate evidence of those samples
(the same regression, prior and no-bell rejection as the engine's, §2) weighs the candidates; with the
segment-length prior (geometric, the engine's hazard) that is a posterior over ``L``, hence over where
the bell returns to rest. Before the speed peak the evidence says little about the end; so a forecast is
issued only once the peak has passed.

The segment is the MAP's open one (the engine's newest change point), started at its slowest sample near
that change point: the AR(1) position model sees a movement's smooth onset as rest for a few samples, so
the MAP's boundaries trail the speed minimum (what the read-out's refinement corrects for the events).

The posterior is that of a model whose only noise is the speed's sample-to-sample noise, so its spread is
far narrower than how much labelled ends scatter around a bell's end: the interval is the posterior's
central interval widened about its mean by ``interval_scale``, a factor calibrated on labelled
demonstrations (``vmci evaluate``'s ``forecast`` block reports it leave-one-subject-out).

What was tried, on the 15 shared demos (``vmci evaluate ... --forecast NAME=VALUE``, the report's forecast block,
median error at 0.2 s before the labelled end, subject 1 / subject 2): the engine's three bells (peaks at 1/4, 1/2,
3/4) give a lumpy posterior (0.18 s / 0.09 s); nine peaks from 0.1 to 0.9 smooth it (0.12 s / 0.05 s); seventeen do
worse again (0.17 s / 0.07 s); the MAP's start unrefined costs 0.04 s / 0.03 s. In a prototype, not kept: the
posterior median was worse than its mean, and so were pinning the constant ``a2`` near zero (the constant absorbs
a slow tail that the bell's shape does not have) and shifting the end by the signal path's delay.

Examples
--------
>>> import numpy as np
>>> from vmci_stream.model.evidence import RegressionPrior
>>> from vmci_stream.model.hypotheses import ModelPriors
>>> from vmci_stream.model.engine import VmciSegmenter
>>> priors = ModelPriors(RegressionPrior(100 * np.eye(3), 5.0, np.eye(3)),
...                      RegressionPrior(16 * np.eye(2), 3.0, 0.04 * np.eye(1)))
>>> engine = VmciSegmenter(priors, forecast=ForecastParams().settings(rate_hz=20.0, speed_per_mm_s=1 / 300))
>>> u = np.linspace(0, 1, 31)
>>> speed = 4 * 16 * u**2 * (1 - u)**2  # one 1.5 s minimum-jerk reach, peak 1200 mm/s at 0.75 s
>>> forecasts = []
>>> for k in range(22):
...     _ = engine.update(0.05 * k, np.zeros(3), float(speed[k]))
...     forecasts.append(engine.forecast_end())
>>> forecasts[14] is None, forecasts[21].lower_s < 1.5 < forecasts[21].upper_s
(True, True)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Annotated

import numpy as np
from msgspec import Meta

from vmci_stream.errors import InputError
from vmci_stream.events import EndForecast
from vmci_stream.model.evidence import RegressionPrior, speed_basis_table
from vmci_stream.params import SpeedPeaks, SpeedProfile
from vmci_stream.validated import ValidatedStruct

FORECAST_PEAKS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
"""Where the forecast's bells peak, as fractions of the segment's span: finer than the engine's three, so that
the posterior over the end is not lumpy (see the module docstring)."""

MAX_TABLE_BYTES = 64 << 20
"""The largest bell table a forecast may use: a setting is input, and the table grows with the square of its length
(870 kB at the defaults and 20 Hz)."""

INTERVAL_SCALE = 6.2
"""How much wider than the posterior's central interval the forecast interval is (``ForecastParams``): the
factor that made 80 % of the intervals hold the labelled end on the 15 shared demos, pooled (``vmci evaluate``'s
forecast block gives each subject's coverage with the factor fitted on the other alone)."""


class ForecastParams(ValidatedStruct, frozen=True):
    """When a forecast of the open building block's end is issued, and how (checked when constructed).

    Attributes
    ----------
    peaks
        Where the candidate bells peak, as fractions of the segment's span.
    horizon_s
        The furthest the end may lie beyond the newest sample.
    longest_s
        An open segment longer than this gets no forecast (a reach lasts one or two seconds; the bell tables
        are this long plus the horizon).
    min_peak_speed_mm_s
        The open segment's fastest sample must be at least this fast: a movement, not a tremor at rest.
    peak_age_s
        The fastest sample must be at least this old: the peak has passed.
    start_before_s, start_after_s
        The segment starts at its slowest sample from this long before the MAP's newest change point to this
        long after it (and before the peak).
    probability
        The interval's nominal coverage.
    interval_scale
        The posterior's central interval is widened about its mean by this factor (:data:`INTERVAL_SCALE`).

    Examples
    --------
    >>> settings = ForecastParams(horizon_s=1.0).settings(rate_hz=20.0, speed_per_mm_s=1 / 300)
    >>> settings.horizon, settings.longest, round(settings.min_peak_speed, 3)
    (20, 80, 0.5)
    >>> ForecastParams(probability=1.5)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    msgspec.ValidationError: Expected `float` < 1.0 - at `$.probability`
    """

    peaks: SpeedPeaks = FORECAST_PEAKS
    horizon_s: Annotated[float, Meta(gt=0, le=10)] = 1.5
    longest_s: Annotated[float, Meta(gt=0, le=20)] = 4.0
    min_peak_speed_mm_s: Annotated[float, Meta(ge=0)] = 150.0
    peak_age_s: Annotated[float, Meta(ge=0, le=2)] = 0.1
    start_before_s: Annotated[float, Meta(ge=0, le=2)] = 0.3
    start_after_s: Annotated[float, Meta(ge=0, le=2)] = 0.15
    probability: Annotated[float, Meta(gt=0, lt=1)] = 0.8
    interval_scale: Annotated[float, Meta(ge=1, le=100)] = INTERVAL_SCALE

    def table_bytes(self, rate_hz: float) -> int:
        """Bytes of the bell table these settings need at ``rate_hz`` (one per process, shared by its streams): it
        grows with the square of the samples in ``longest_s + horizon_s``."""
        longest = max(3, int(round(self.longest_s * rate_hz))) + max(1, int(round(self.horizon_s * rate_hz)))
        return 8 * len(self.peaks) * (longest + 1) * longest

    def settings(self, *, rate_hz: float, speed_per_mm_s: float) -> ForecastSettings:
        """These in samples at ``rate_hz``, with speeds in the engine's units (``speed_per_mm_s`` of them per
        mm/s: ``1 / hand_speed_unit_mm_s`` with the physical priors); an InputError when the bell table would
        exceed :data:`MAX_TABLE_BYTES` (at the defaults, above a segmentation rate of about 170 Hz)."""
        if (needed := self.table_bytes(rate_hz)) > MAX_TABLE_BYTES:
            raise InputError(f"the segment-end forecast's bell table would take {needed / 2**20:.0f} MiB at "
                             f"{rate_hz:g} Hz (at most {MAX_TABLE_BYTES >> 20} MiB): fewer peaks, a shorter "
                             "longest_s or horizon_s, or a lower segmentation rate")

        def samples(duration_s: float) -> int:
            return int(round(duration_s * rate_hz))

        return ForecastSettings(
            peaks=self.peaks, horizon=max(1, samples(self.horizon_s)), longest=max(3, samples(self.longest_s)),
            min_peak_speed=self.min_peak_speed_mm_s * speed_per_mm_s, peak_age=samples(self.peak_age_s),
            start_before=samples(self.start_before_s), start_after=samples(self.start_after_s),
            probability=self.probability, interval_scale=self.interval_scale, period_s=1.0 / rate_hz)


DEFAULT_FORECAST = ForecastParams()
"""The defaults, for what needs one of them (a default argument) without constructing it again."""


@dataclass(frozen=True, slots=True)
class ForecastSettings:
    """:class:`ForecastParams` in samples and the engine's speed units (built by :meth:`ForecastParams.settings`)."""

    peaks: tuple[float, ...]
    horizon: int
    longest: int
    min_peak_speed: float
    peak_age: int
    start_before: int
    start_after: int
    probability: float
    interval_scale: float
    period_s: float


def widened(end_s: float, lower_s: float, upper_s: float, *, issued_at_s: float, scale: float) -> tuple[float, float]:
    """The interval ``[lower_s, upper_s]`` about ``end_s`` widened by ``scale`` (>= 1), not reaching back before
    ``issued_at_s``: the segment is open, so its end is not past. It always holds ``end_s``: a posterior with a far
    tail has its mean beyond its 90th percentile. Widening an interval already cut gives the same as cutting the
    widened one: scales compose.

    >>> widened(2.0, 1.75, 2.25, issued_at_s=1.0, scale=2.0)
    (1.5, 2.5)
    >>> widened(2.0, 1.9, 2.2, issued_at_s=1.85, scale=2.0)[0]
    1.85
    """
    return (max(issued_at_s, end_s - scale * max(end_s - lower_s, 0.0)),
            end_s + scale * max(upper_s - end_s, 0.0))


@lru_cache(maxsize=4)
def forecast_bells(longest: int, peaks: tuple[float, ...], profile: SpeedProfile) -> np.ndarray:
    """``phi[q, L, k]`` of every length up to ``longest`` (:func:`~vmci_stream.model.evidence.speed_basis_table`),
    shared read-only by every stream that forecasts with these settings."""
    table = speed_basis_table(longest, peaks, profile)
    table.setflags(write=False)
    return table


@lru_cache(maxsize=4)
def _ones(length: int) -> np.ndarray:
    ones = np.ones(length)
    ones.setflags(write=False)
    return ones


class EndForecaster:
    """The forecast of one stream's open segment, from the engine's speeds (its state: nothing but settings and
    the shared bell table).

    Parameters
    ----------
    settings
        What to forecast with (:meth:`ForecastParams.settings`).
    speed_prior
        The engine's speed-model prior (``D`` 2 x 2, ``S`` 1 x 1).
    hazard
        The engine's segment-length prior ``p``.
    min_segment_samples
        The shortest segment the engine allows: no shorter length is a candidate.
    profile
        The engine's bell shape.
    """

    def __init__(self, settings: ForecastSettings, speed_prior: RegressionPrior, *, hazard: float,
                 min_segment_samples: int, profile: SpeedProfile) -> None:
        self.settings = settings
        self._bells = forecast_bells(settings.longest + settings.horizon, settings.peaks, profile)
        d_inv = speed_prior.D_inv
        self._d11, self._d12, self._d22 = float(d_inv[0, 0]), float(d_inv[0, 1]), float(d_inv[1, 1])
        self._noise = float(speed_prior.S[0, 0])
        self._nu = float(speed_prior.nu)
        self._log_stay = math.log1p(-hazard)
        self._min_len = min_segment_samples
        self._tail = (1.0 - settings.probability) / 2
        self._ones = _ones(self._bells.shape[2])

    def forecast(self, t: int, map_start: int, speed_ring: np.ndarray, time_s: float) -> EndForecast | None:
        """The forecast after sample ``t`` (at stream time ``time_s``), whose MAP segment starts at ``map_start``;
        ``speed_ring`` holds the newest speeds at their index modulo its length. None before the peak has passed
        (or for a segment too long, too slow, or without a bell that explains it)."""
        s = self.settings
        if t + 1 - map_start > min(s.longest, speed_ring.size):
            return None
        size = speed_ring.size
        oldest = max(0, map_start - s.start_before, t + 1 - size)
        # Read, never written: a view of the ring where the samples do not wrap around its end.
        low_slot, high_slot = oldest % size, t % size
        speeds = (speed_ring[low_slot : high_slot + 1] if low_slot <= high_slot
                  else np.concatenate((speed_ring[low_slot:], speed_ring[: high_slot + 1])))
        newest = speeds.size - 1
        since = map_start - oldest
        peak = since + int(speeds[since:].argmax())
        if speeds[peak] < s.min_peak_speed or newest - peak < s.peak_age:
            return None
        # The latest of equally slow samples: the movement starts where the rest before it ends.
        before = speeds[: min(since + s.start_after, peak) + 1]
        start = before.size - 1 - int(before[::-1].argmin())
        speeds = speeds[start:]
        n = speeds.size
        shortest, longest = max(n, self._min_len), min(n + s.horizon, self._bells.shape[1] - 1)
        if n < 3 or longest < shortest:
            return None
        lengths = np.arange(shortest, longest + 1)
        log_p = self._log_posterior(self._bells[:, shortest : longest + 1, :n], speeds, n, lengths)
        top = log_p.max()
        if not math.isfinite(top):
            return None
        weight = np.exp(log_p - top).sum(axis=0)
        weight /= weight.sum()
        mean = float(weight @ lengths)
        # Each length spread evenly over its sample: the quantiles of a continuous end, not of a grid.
        cumulative = np.concatenate(([0.0], np.cumsum(weight)))
        edges = np.concatenate((lengths - 0.5, [lengths[-1] + 0.5]))
        low, high = np.interp((self._tail, 1.0 - self._tail), cumulative, edges)
        first = t - newest + start  # the segment's first sample; its bell returns to rest at first + L - 1

        def at(length: float) -> float:
            return time_s + (first + length - 1 - t) * s.period_s

        end_s = at(mean)
        lower_s, upper_s = widened(end_s, at(float(low)), at(float(high)), issued_at_s=time_s, scale=s.interval_scale)
        return EndForecast(
            sample_index=t, issued_at_s=time_s, segment_start_index=first, segment_start_s=at(1.0),
            peak_s=time_s + (peak - newest) * s.period_s, end_s=end_s, lower_s=lower_s, upper_s=upper_s,
            probability=s.probability)

    def _log_posterior(self, bells: np.ndarray, speeds: np.ndarray, n: int, lengths: np.ndarray) -> np.ndarray:
        """``log p(L, q | speeds)`` up to a constant, for bells ``(Q, lengths, n)``: the speed model's evidence of the
        first n samples of each L-sample bell (terms alike for every candidate left out) and the length prior."""
        hy_phi = bells @ speeds
        sum_phi = bells @ self._ones[:n]  # a product: summing the strided view directly takes three times longer
        sum_phi_sq = np.einsum("qlk,qlk->ql", bells, bells)
        hy_one = float(speeds.sum())
        yy = float(speeds @ speeds)
        a11 = sum_phi_sq + self._d11
        a12 = sum_phi + self._d12
        a22 = n + self._d22
        det = a11 * a22 - a12 * a12
        bump = (a22 * hy_phi - a12 * hy_one) / det
        constant = (a11 * hy_one - a12 * hy_phi) / det
        post = self._noise + yy - (hy_phi * bump + hy_one * constant)
        # A negative bump is no bell (the engine rejects it too); post <= 0 only from rounding: no support.
        valid = (bump > 0) & (post > 0)
        log_p = -0.5 * np.log(det) - (n + self._nu) / 2 * np.log(np.where(valid, post, 1.0))
        log_p += (lengths - 1) * self._log_stay
        return np.where(valid, log_p, -np.inf)
