"""Online vMCI: Fearnhead & Liu's change-point Viterbi recursion with a bounded set of hypotheses.

One :class:`VmciSegmenter` per stream. It takes samples at the segmentation rate
(normalised hand position and hand speed) and returns the change points that became
final with each sample (docs/design.md §3, online and fixed memory). It is a facade over four components
with one job each:

- :class:`~vmci_stream.model.hypotheses.HypothesisSet`: the alive hypotheses (last change
  point, speed model) as arrays, their evidence, and their resampling (the filter);
- :class:`~vmci_stream.model.backpointers.BackPointerWindow`: per sample, where the MAP's
  last segment started (chains, common ancestors);
- :class:`~vmci_stream.model.decision.DecisionRule`: which change points are final;
- :class:`~vmci_stream.model.readout.ChangePointReadout`: the events (final, tentative,
  retracted), boundary refinement and the reference's length-1 merge.

State is bounded by construction: the hypothesis arrays have a fixed capacity, the speed
ring and the back-pointer ring hold ``max_segment_samples`` and ``2 max_segment_samples + 2``
entries, and nothing else grows with the stream.
"""

from __future__ import annotations

import math

import numpy as np

from vmci_stream.errors import InputError
from vmci_stream.events import ChangePoint, EndForecast
from vmci_stream.model.backpointers import BackPointerWindow
from vmci_stream.model.decision import Decision, DecisionRule
from vmci_stream.model.forecast import EndForecaster, ForecastSettings
from vmci_stream.model.hypotheses import HypothesisSet, ModelPriors, StepScores, speed_tables
from vmci_stream.model.pcg64 import Pcg64
from vmci_stream.model.readout import ChangePointReadout
from vmci_stream.params import DEFAULT_ENGINE, EngineSettings

__all__ = ["ModelPriors", "VmciSegmenter", "speed_tables"]

NEG_INF = -np.inf


class VmciSegmenter:
    """Online vMCI (or MCI) change-point inference over one stream of segmentation-rate samples.

    Parameters
    ----------
    priors
        Segment-model priors in the units of the samples given to :meth:`update`; without a speed
        prior (``priors.speed`` None) the segmenter is MCI.
    settings
        What it runs with, in samples (:class:`~vmci_stream.params.EngineSettings`, which says what each
        setting does; checked when it was built): by default the product's, ``SegmenterParams().engine()``
        (at 20 Hz); the published implementation's are :func:`~vmci_stream.model.reference.reference_settings`.
    forecast
        With settings (:meth:`~vmci_stream.model.forecast.ForecastParams.settings`), :meth:`forecast_end` forecasts
        the open segment's end after each step (vMCI only); it reads the state and changes nothing in it.

    Examples
    --------
    >>> import numpy as np
    >>> from vmci_stream.model.evidence import RegressionPrior
    >>> priors = ModelPriors(RegressionPrior(100 * np.eye(3), 5.0, np.eye(3)),
    ...                      RegressionPrior(np.eye(2), 3.0, np.eye(1)))
    >>> seg = VmciSegmenter(priors)  # the product's settings at 20 Hz
    >>> t = np.arange(120) * 0.05
    >>> speed = np.abs(np.sin(np.pi * t / 1.5)) * 3
    >>> position = np.cumsum(speed)[:, None] * np.array([0.1, 0.05, 0.0]) / 3
    >>> found = [cp for k in range(120) for cp in seg.update(t[k], position[k], speed[k])]
    >>> found += seg.finish()
    >>> all(cp.status == "final" for cp in found)
    True
    """

    def __init__(self, priors: ModelPriors, settings: EngineSettings = DEFAULT_ENGINE, *,
                 forecast: ForecastSettings | None = None) -> None:
        # No checks here: EngineSettings checked every value and every rule between them when it was built,
        # and the priors checked themselves (RegressionPrior); the step below needs nothing else of them.
        self.settings = settings
        self.priors = priors
        self.d = priors.position.d
        self.hazard = float(settings.hazard)
        self.max_len = settings.max_segment_samples
        self.particles = settings.particles
        self.alpha = float(settings.alpha)
        self.min_len = settings.min_segment_samples
        self.seed = settings.seed
        self._rng = Pcg64(settings.seed)  # numpy's default_rng(seed), without importing numpy.random
        self._log_alpha = float(np.log(self.alpha))
        self._log_hazard = float(np.log(self.hazard))
        self._log_stay = float(np.log1p(-self.hazard))
        self._hypotheses = HypothesisSet(
            priors, max_segment_samples=self.max_len, most_kept=settings.particles, peaks=settings.peaks,
            speed_profile=settings.speed_profile, rest_model=settings.rest_model,
            position_frame=settings.position_frame,
        )
        # Back-pointers cover the undecided window (at most max_len deep, then forced) plus the
        # start of the oldest segment in it, hence twice max_len.
        self._backpointers = BackPointerWindow(2 * self.max_len + 2)
        self._backpointers.log_map[0] = self._hypotheses.log_model_prior
        self._decision = DecisionRule(
            max_segment_samples=self.max_len, lag=settings.decision_lag, epsilon=settings.decision_epsilon,
            reach=settings.decision_reach,
        )
        self._readout = ChangePointReadout(
            self._backpointers, self._hypotheses.speed_ring, min_segment_samples=self.min_len,
            refine_samples=settings.refine_samples, bells=self._hypotheses.bells, tentative=settings.tentative,
            tentative_hold=settings.tentative_hold,
        )
        self._forecaster: EndForecaster | None = None
        if forecast is not None:
            if priors.speed is None:
                raise InputError("forecasting a segment's end needs the speed model (vMCI, not MCI)")
            self._forecaster = EndForecaster(forecast, priors.speed, hazard=self.hazard,
                                             min_segment_samples=self.min_len, profile=settings.speed_profile)
        self._t = 0
        self._previous_position = np.zeros(self.d)
        self._finished = False

    # ----------------------------------------------------------------- public
    @property
    def segmentation_start(self) -> int:
        """First sample of the first segment: 0, or 1 when a length-1 first segment was merged away."""
        return self._readout.start

    @property
    def alive_particles(self) -> int:
        """Alive hypotheses (the filter's word in the name: services and their messages report it)."""
        return self._hypotheses.n_hypotheses

    @property
    def state_bytes(self) -> int:
        """Bytes of per-stream state (the shared read-only bell tables are not counted)."""
        return (self._hypotheses.state_bytes + self._backpointers.state_bytes + self._readout.state_bytes
                + self._previous_position.nbytes)

    def update(self, time_s: float, hand_position: np.ndarray, hand_speed: float = 0.0) -> list[ChangePoint]:
        """Absorb one sample; return the change points that became final (and tentative ones if enabled).

        The caller's array is copied: a caller may reuse one buffer for every sample.
        """
        if self._finished:
            raise InputError("update() after finish(): start a new segmenter for a new stream")
        position = np.array(hand_position, dtype=np.float64)
        if position.shape != (self.d,):
            raise InputError(f"hand_position must have shape ({self.d},), got {position.shape}")
        # math on the d scalars: a fraction of numpy's per-call cost on an array this small.
        if not (all(map(math.isfinite, position.tolist())) and math.isfinite(hand_speed) and math.isfinite(time_s)):
            raise InputError(f"non-finite sample at index {self._t}: time {time_s}, position {position}, speed {hand_speed}")
        backpointers = self._backpointers
        if self._t > 0 and not time_s > backpointers.time_s[(self._t - 1) % backpointers.window]:
            raise InputError(f"time must increase: sample {self._t} at {time_s} s is not after the previous one")
        t = self._t
        hypotheses = self._hypotheses
        backpointers.time_s[t % backpointers.window] = float(time_s)
        hypotheses.open_segment(t, backpointers.log_map[t % backpointers.window])
        hypotheses.absorb(t, position if t == 0 else self._previous_position, position, float(hand_speed))
        self._previous_position = position
        scores = hypotheses.score(t, self._log_hazard, self._log_stay)
        self._record_map(t, scores)
        scores = hypotheses.drop_full_segments(t, scores)
        scores = hypotheses.resample(scores, self.particles, self._log_alpha, self._rng)
        self._t = t + 1
        decided = self._decision.decide(self._t, hypotheses, backpointers, scores)
        emitted = self._read(decided.decisions)
        if self._readout.tentative:
            emitted += self._readout.announce(self._t, decided.floor)
        return emitted

    def feed(self, sample: tuple[float, np.ndarray, float]) -> list[ChangePoint]:
        """:meth:`update` with ``(time, hand position, hand speed)`` as one sample, as every online segmenter
        takes one (vmci_stream.segmenters)."""
        return self.update(*sample)

    def finish(self) -> list[ChangePoint]:
        """End of stream: the MAP traceback from the last sample makes every remaining change point final."""
        if self._finished:
            return []
        self._finished = True
        if self._t == 0:
            return []
        decided = self._decision.remaining(self._t, self._backpointers)
        emitted = self._read(decided.decisions)
        emitted += self._readout.release_held(end=self._t)
        if self._readout.tentative:
            emitted += self._readout.resolve(decided.floor, everything=True, now=self._t)
        return emitted

    def forecast_end(self) -> EndForecast | None:
        """The open segment's end as forecast from the samples so far (none after the newest), once its speed peak
        has passed; None before, or without ``forecast`` settings (:mod:`~vmci_stream.model.forecast`)."""
        if self._forecaster is None or self._t == 0 or self._finished:
            return None
        t = self._t - 1
        backpointers = self._backpointers
        return self._forecaster.forecast(t, backpointers.start_of(self._t), self._hypotheses.speed_ring,
                                         backpointers.time_s[t % backpointers.window])

    def map_trace(self) -> tuple[float, int, int]:
        """``(log P^MAP, argmax j, argmax q)`` of the newest step, q counted from 1 (checks against the reference)."""
        bp = self._backpointers
        k = self._t % bp.window
        return bp.log_map[k], bp.segment_start[k], bp.model[k] + 1

    # ---------------------------------------------------------------- the step
    def _record_map(self, t: int, scores: StepScores) -> None:
        """``log P_{t+1}^MAP``: the best hypothesis whose segment is long enough ends a segment at t."""
        hypotheses = self._hypotheses
        viterbi = scores.viterbi
        # Slots go oldest first and hypotheses by slot, so those long enough to end a segment are a prefix.
        long_enough = int(hypotheses.slot_start[: hypotheses.n_slots].searchsorted(t + 1 - self.min_len, "right"))
        eligible = viterbi[: int(hypotheses.slots_of().searchsorted(long_enough))]
        best = int(eligible.argmax()) if eligible.size else 0  # first maximum: smallest start, then smallest model
        top = float(eligible[best]) if eligible.size else NEG_INF
        if not math.isfinite(top) and not np.isfinite(scores.potential).any():
            # No change point at t+1 is possible (-inf is the exact answer) and no alive hypothesis
            # has any weight left: every later one would inherit -inf. Start afresh from here,
            # from the oldest alive start, as at the stream's first sample.
            best, top = 0, hypotheses.log_model_prior
        posterior = 0.0
        finite = eligible[np.isfinite(eligible)]
        if finite.size and math.isfinite(top):
            posterior = 1.0 / float(np.add.reduce(np.exp(finite - top)))  # ndarray.sum's own, without its wrapper
        self._backpointers.record(
            t + 1, log_map=top,
            segment_start=int(hypotheses.slot_start[hypotheses.hypothesis_slot[best]]),
            model=int(hypotheses.hypothesis_model[best]),
            posterior=posterior,
        )

    def _read(self, decisions: list[Decision]) -> list[ChangePoint]:
        emitted: list[ChangePoint] = []
        for decision in decisions:
            emitted += self._readout.finals(decision.change_points, now=self._t, forced=decision.forced,
                                            reach=decision.reach)
        return emitted
