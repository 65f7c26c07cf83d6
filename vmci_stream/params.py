"""Every setting of the segmenter, once: its default, its rule and its conversion to the engine's samples.

:class:`SegmenterParams` is what people write (seconds, millimetres per second, a segmentation rate: the
product's defaults); :class:`EngineSettings` is what :class:`~vmci_stream.model.engine.VmciSegmenter`
runs on (sample counts, no rate). ``SegmenterParams.engine()`` is the one conversion between them, and
the rules between settings (the shortest segment below the longest, a decision lag between them, ...) are
the engine settings', checked when either is constructed. The bounds of a setting both share (particles,
alpha, the speed bells, ...) are one annotated type each, used by both.

This module imports nothing of the project but :mod:`vmci_stream.validated`, so that the model, the
signal path and everything above them can take their defaults from here.

Examples
--------
>>> params = SegmenterParams(max_segment_s=3.0)
>>> engine = params.engine()
>>> engine.max_segment_samples, engine.decision_lag, engine.speed_profile
(60, 6, 'minimum_jerk')
>>> SegmenterParams(min_segment_s=0.5, decision_lag_s=0.3)  # doctest: +ELLIPSIS
Traceback (most recent call last):
...
msgspec.ValidationError: decision_lag = 6 must be None or in [min_segment_samples, max_segment_samples) = [10, 200) ...
"""

from __future__ import annotations

from typing import Annotated, Literal

from msgspec import Meta

from vmci_stream.validated import ValidatedStruct

SpeedProfile = Literal["rbf", "minimum_jerk"]
"""The speed model's bell: the paper's RBF, or one vanishing at the segment's ends (minimum jerk)."""
PositionFrame = Literal["origin", "goal"]
"""Where the AR(1) position model is centred: the normalised coordinates' origin, or the segment's newest sample."""
DownsampleMode = Literal["filter", "pick"]
"""Anti-aliasing filter then decimation, or plain decimation (the paper protocol's every k-th frame)."""
PAPER_PEAKS = (0.25, 0.5, 0.75)
"""Where the paper's three speed bells peak, as fractions of the segment's span."""

# Upper bound: the state and the time per sample grow with it, and a configuration file is input.
Particles = Annotated[int, Meta(ge=1, le=10_000, description="hypotheses kept per step (None: exact MAP)")] | None
Alpha = Annotated[float, Meta(gt=0, lt=1, description="relative weight kept without resampling")]
DecisionEpsilon = Annotated[float, Meta(ge=0, lt=0.5, description=(
    "decide earlier once 1 - epsilon of the posterior weight agrees"))]
SpeedPeaks = Annotated[tuple[Annotated[float, Meta(gt=0, lt=1)], ...], Meta(
    min_length=1, description="where the Q speed bells peak, as fractions strictly inside the segment's span")]


class EngineSettings(ValidatedStruct, frozen=True):
    """What :class:`~vmci_stream.model.engine.VmciSegmenter` runs with, in samples of its stream.

    Built by :meth:`SegmenterParams.engine` (the product's settings at a rate), or by
    :func:`~vmci_stream.model.reference.reference_settings` (the published implementation's); a variant of
    either by :meth:`replace`. Checked when constructed: a bad value raises a ValueError naming the field.

    Attributes
    ----------
    hazard, max_segment_samples
        The geometric segment-length prior ``p`` (mean length ``1/p`` samples) and ``L_max``, the longest
        segment (also the ring buffers' length).
    particles, alpha, seed
        ``N``, the most hypotheses kept after each step (None keeps all: the exact MAP); the relative weight
        (of the best hypothesis) below which a hypothesis is dropped; the seed of the resampling.
    min_segment_samples
        The shortest segment the MAP may choose (1 reproduces the reference, which merges length-1 segments
        in its read-out; the engine does the same merge when it is 1).
    peaks, speed_profile
        Where each of the ``Q`` speed bells peaks (fractions of the segment's span) and its shape (see
        :func:`~vmci_stream.model.evidence.speed_basis_table`); ignored for MCI.
    position_frame
        ``"origin"``: the AR(1) position model ``p_k = B' p_k-1`` in the coordinates given (the reference).
        ``"goal"``: the same model centred on the segment's newest sample, ``p_k - g = B' (p_k-1 - g)``: a
        goal-directed movement converges on where it ends, and the fit no longer depends on where the world
        origin is.
    rest_model
        Also consider rest segments (speed constant, no bell) beside the bells; their events report centre 0.
    decision_lag, decision_epsilon, decision_reach
        None: a change point is final when every alive hypothesis agrees on it (the reference). Otherwise
        the bounded-lag rule of :mod:`~vmci_stream.model.decision`: every change point is decided at most
        ``decision_lag`` samples after it, and final earlier once hypotheses holding ``1 - epsilon`` of the
        weight have a change point within ``decision_reach`` samples of it.
    refine_samples
        Report each change point at the slowest sample within this many samples of the MAP boundary (0: as
        inferred). The AR(1) position model sees a movement's smooth onset as rest for a few samples, so its
        boundaries trail the speed minimum that separates two building blocks; the inference is unchanged.
    tentative, tentative_hold
        Also announce the current MAP's newest change point as tentative once it has stayed within
        ``min_segment_samples`` of where it first appeared for ``tentative_hold`` samples. When the settled
        chain passes it, a final change point within that distance confirms it (its final event is the
        confirmation); otherwise a retracted event withdraws it.
    """

    hazard: Annotated[float, Meta(gt=0, lt=1)]
    max_segment_samples: Annotated[int, Meta(ge=2)]
    particles: Particles
    alpha: Alpha
    seed: int
    min_segment_samples: Annotated[int, Meta(ge=1)]
    peaks: SpeedPeaks
    speed_profile: SpeedProfile
    position_frame: PositionFrame
    rest_model: bool
    decision_lag: Annotated[int, Meta(ge=1)] | None
    decision_epsilon: DecisionEpsilon
    decision_reach: Annotated[int, Meta(ge=0)]
    refine_samples: Annotated[int, Meta(ge=0)]
    tentative: bool
    tentative_hold: Annotated[int, Meta(ge=1)]

    def __post_init__(self) -> None:
        # The fields' own bounds are checked before this runs; these are the rules between fields.
        longest = self.max_segment_samples
        if self.min_segment_samples >= longest:
            raise ValueError(f"min_segment_samples = {self.min_segment_samples} must be below "
                             f"max_segment_samples = {longest}")
        lag = self.decision_lag
        if lag is not None and not self.min_segment_samples <= lag < longest:
            # A change point enters the MAP only once the segment after it is min_segment_samples long.
            raise ValueError(f"decision_lag = {lag} must be None or in [min_segment_samples, max_segment_samples) "
                             f"= [{self.min_segment_samples}, {longest})")
        for name, samples in (("decision_reach", self.decision_reach), ("refine_samples", self.refine_samples)):
            if samples >= longest:
                raise ValueError(f"{name} = {samples} must be below max_segment_samples = {longest}")
        if self.tentative and lag is not None and self.min_segment_samples + self.tentative_hold > lag:
            raise ValueError(f"tentative events need a change point to be announced before it is decided: "
                             f"min_segment_samples + tentative_hold = {self.min_segment_samples + self.tentative_hold}"
                             f" must not exceed decision_lag = {lag} (or decision_lag = None)")


class SegmenterParams(ValidatedStruct, frozen=True):
    """Model, filter and signal-path parameters of one stream (defaults are the product's defaults).

    Checked when constructed (and by :meth:`replace`): a bad value raises a ValueError naming the field.
    :meth:`engine` gives the engine's settings at ``rate_hz``.
    """

    method: Literal["vmci", "mci"] = "vmci"
    rate_hz: Annotated[float, Meta(gt=0, le=500, description="segmentation rate")] = 20.0
    particles: Particles = 100
    alpha: Alpha = 1e-20
    seed: int = 0
    mean_segment_s: Annotated[float, Meta(gt=0, description="mean of the geometric segment-length prior")] = 2.0
    max_segment_s: Annotated[float, Meta(gt=0, le=60, description="L_max: longest segment, also the settling "
                                                                  "horizon")] = 10.0
    min_segment_s: Annotated[float, Meta(ge=0, description="shortest segment the MAP may choose (a reach lasts "
                                                           "longer)")] = 0.3
    priors: Annotated[Literal["physical", "warmup"], Meta(
        description="normalisation and priors: physical units from the first sample, or fixed from a buffered warm-up"
    )] = "physical"
    hand_speed_unit_mm_s: Annotated[float, Meta(gt=0, description="physical priors: the unit of normalised hand "
                                                                  "speed")] = 300.0
    step_rms_mm_s: Annotated[float, Meta(
        gt=0, description="physical priors: per-axis RMS hand speed of a demonstration, the AR noise prior S"
    )] = 420.0
    peak_speed_mm_s: Annotated[float, Meta(gt=0, description="physical priors: typical peak speed of a reach")] = 1200.0
    speed_noise_mm_s: Annotated[float, Meta(
        gt=0, description="physical priors: RMS change of the hand speed from one sample to the next (per sample)"
    )] = 60.0
    warmup_s: Annotated[float, Meta(gt=0, description="warm-up priors: samples used to fix the causal "
                                                      "normalisation")] = 5.0
    min_step_mm_s: Annotated[float, Meta(gt=0, description="warm-up priors: floor of the per-axis hand speed scale "
                                                           "(mm/s)")] = 50.0
    position_prior_delta: Annotated[float, Meta(gt=0, description="AR weights prior: D = delta^2 I")] = 10.0
    position_frame: Annotated[PositionFrame, Meta(
        description="AR(1) position model centred on the segment's newest sample (where a goal-directed movement "
                    "converges), or in the normalised coordinates (origin: the first sample)"
    )] = "goal"
    decision_lag_s: Annotated[float, Meta(
        gt=0, description="every change point is decided this long after it (None: when all hypotheses agree)"
    )] | None = 0.3
    decision_epsilon: DecisionEpsilon = 0.1
    decision_reach_s: Annotated[float, Meta(
        ge=0, description="change points this near each other are one boundary when weighing agreement"
    )] = 0.15
    rest_model: Annotated[bool, Meta(description="also model rest segments (constant speed, no bell)")] = False
    speed_profile: Annotated[SpeedProfile, Meta(
        description="bell of the speed model: the paper's RBF, or one vanishing at the segment ends"
    )] = "minimum_jerk"
    speed_peaks: SpeedPeaks = PAPER_PEAKS
    downsample: DownsampleMode = "filter"
    bridge_gap_s: Annotated[float, Meta(ge=0, description=(
        "occlusion gaps up to this long are interpolated; a longer one restarts the segmenter"))] = 1.0
    boundary_refine_s: Annotated[float, Meta(
        ge=0, description="report each boundary at the slowest sample within this distance of the MAP one"
    )] = 0.15
    tentative: bool = False
    tentative_hold_s: Annotated[float, Meta(gt=0, description="a MAP boundary stable this long is announced as "
                                                              "tentative")] = 0.25

    def __post_init__(self) -> None:
        # The fields' own bounds are checked before this runs. The rules between them are the engine settings',
        # on the sample counts these durations give at this rate: building those checks them.
        try:
            self.engine()
        except ValueError as error:
            raise ValueError(f"{error} (samples at rate_hz = {self.rate_hz:g}: the durations in seconds times the "
                             "rate)") from None

    def engine(self) -> EngineSettings:
        """The engine's settings: every duration as samples at ``rate_hz`` (the one place they are converted)."""
        return EngineSettings(
            hazard=self.hazard, max_segment_samples=self.max_segment_samples, particles=self.particles,
            alpha=self.alpha, seed=self.seed, min_segment_samples=self.min_segment_samples, peaks=self.speed_peaks,
            speed_profile=self.speed_profile, position_frame=self.position_frame, rest_model=self.rest_model,
            decision_lag=self.decision_lag_samples, decision_epsilon=self.decision_epsilon,
            decision_reach=self._samples(self.decision_reach_s), refine_samples=self._samples(self.boundary_refine_s),
            tentative=self.tentative, tentative_hold=max(1, self._samples(self.tentative_hold_s)),
        )

    def _samples(self, duration_s: float) -> int:
        return int(round(duration_s * self.rate_hz))

    @property
    def decision_lag_samples(self) -> int | None:
        return None if self.decision_lag_s is None else self._samples(self.decision_lag_s)

    @property
    def max_segment_samples(self) -> int:
        return self._samples(self.max_segment_s)

    @property
    def min_segment_samples(self) -> int:
        return max(1, self._samples(self.min_segment_s))

    @property
    def hazard(self) -> float:
        return min(0.5, 1.0 / (self.mean_segment_s * self.rate_hz))


DEFAULT_PARAMS = SegmenterParams()
"""The product's defaults, for what needs one of them (a command-line default, the engine's own) without
typing it again."""
DEFAULT_ENGINE = DEFAULT_PARAMS.engine()
"""The engine's settings at the product's defaults (frozen, so one object serves every default)."""
