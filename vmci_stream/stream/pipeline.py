"""From source frames to change points: the whole online path of one stream.

:class:`StreamSegmenter` chains the signal path (gap bridging, anti-aliasing and
decimation, hand speed), the causal normalisation and the :class:`~vmci_stream.model.engine.VmciSegmenter`.
Services and ``vmci evaluate`` both use it, so a recording replayed over Zenoh
and the same TSV evaluated offline give the same change points.

Causal normalisation (no statistic of the future), two ways:

- ``priors="physical"`` (the default): from the first sample on. Positions are taken
  relative to the first sample in units of ``hand_speed_unit_mm_s / rate`` (the distance a
  hand at that speed covers in one sample), and the priors are physical figures of human
  manipulation movements (the per-axis RMS hand speed, a reach's peak speed, how much the
  speed changes from one sample to the next). Nothing waits for data.
- ``priors="warmup"``: the first ``warmup_s`` seconds of segmentation-rate samples are
  buffered; from them the origin (the first sample), the per-axis scale (RMS of the
  sample-to-sample steps, floored at ``min_step_mm_s / rate``) and the speed prior are
  fixed, the buffer is run through the engine, and from then on every sample goes straight
  through. Change points inside the warm-up are emitted after it: the buffered samples go
  through the engine two per incoming frame (plus the frame's own), occluded frames
  included, so no single frame pays for the whole warm-up.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Sequence

import numpy as np

from vmci_stream.errors import InputError
from vmci_stream.events import ChangePoint, EndForecast
from vmci_stream.model.engine import ModelPriors, VmciSegmenter, speed_tables
from vmci_stream.model.evidence import RegressionPrior

# Re-exported with StreamSegmenter, which takes them: the service reaches the model through the stream.
from vmci_stream.model.forecast import DEFAULT_FORECAST as DEFAULT_FORECAST
from vmci_stream.model.forecast import MAX_TABLE_BYTES as MAX_TABLE_BYTES
from vmci_stream.model.forecast import ForecastParams as ForecastParams
from vmci_stream.model.forecast import forecast_bells
from vmci_stream.model.reference import reference_inputs, reference_settings
from vmci_stream.params import SegmenterParams
from vmci_stream.segmenters import run_online
from vmci_stream.stream.history import SampleHistory
from vmci_stream.stream.signal import Downsampler, rate_ratio, sample_times, sampled_frames

CATCH_UP_SAMPLES_PER_FRAME = 2
# A million kilometres: far beyond any rig, far below where squared sums overflow float64.
MAX_COORDINATE_MM = 1e12


def physical_priors(params: SegmenterParams, d: int = 3) -> ModelPriors:
    """Priors from physical figures of hand movement, in units of ``hand_speed_unit_mm_s`` per sample."""
    unit = params.hand_speed_unit_mm_s
    delta = params.position_prior_delta
    position = RegressionPrior(D=delta**2 * np.eye(d), nu=d + 2.0, S=(params.step_rms_mm_s / unit) ** 2 * np.eye(d))
    speed = None
    if params.method == "vmci":
        speed = RegressionPrior(D=(params.peak_speed_mm_s / unit) ** 2 * np.eye(2), nu=3.0,
                                S=np.array([[(params.speed_noise_mm_s / unit) ** 2]]))
    return ModelPriors(position, speed)


class CausalNormaliser:
    """Origin, scale and priors from the first sample (physical) or a warm-up, then a fixed affine map
    (see module docstring)."""

    def __init__(self, params: SegmenterParams) -> None:
        self.params = params
        self._warmup_samples = max(3, int(round(params.warmup_s * params.rate_hz)))
        self._buffer: list[tuple[float, np.ndarray]] = []
        self.origin: np.ndarray | None = None
        self.scale: np.ndarray | None = None
        self.priors: ModelPriors | None = physical_priors(params) if params.priors == "physical" else None
        self._previous: np.ndarray | None = None

    @property
    def ready(self) -> bool:
        return self.origin is not None

    def push(self, time_s: float, hand_position_mm: np.ndarray) -> list[tuple[float, np.ndarray, float]]:
        """Return the (time, normalised position, speed) samples that can go to the engine now."""
        if not self.ready and self.params.priors == "physical":
            self.origin = np.array(hand_position_mm, dtype=np.float64)
            self.scale = np.full(self.origin.shape, self.params.hand_speed_unit_mm_s / self.params.rate_hz)
        if self.ready:
            return [self._normalise(time_s, hand_position_mm)]
        self._buffer.append((time_s, hand_position_mm))
        if len(self._buffer) < self._warmup_samples:
            return []
        return self.fix()

    def fix(self) -> list[tuple[float, np.ndarray, float]]:
        """Fix the normalisation from what is buffered (also used at end of a short stream)."""
        if self.ready or not self._buffer:
            return []
        positions = np.array([p for _, p in self._buffer])
        floor = self.params.min_step_mm_s / self.params.rate_hz
        raw_steps = np.diff(positions, axis=0) if len(positions) > 1 else np.zeros((1, positions.shape[1]))
        self.origin = positions[0].copy()
        self.scale = np.maximum(np.sqrt(np.mean(raw_steps**2, axis=0)), floor)
        normalised = (positions - self.origin) / self.scale
        steps = np.diff(normalised, axis=0)
        # sqrt(v @ v) is what np.linalg.norm computes per sample after the warm-up: the same bits either way.
        speeds = np.array([0.0, *(math.sqrt(step @ step) for step in steps)])
        samples = [(t, p, s) for (t, _), p, s in zip(self._buffer, normalised, speeds.tolist())]
        self._previous = normalised[-1]
        self._buffer.clear()
        d = normalised.shape[1]
        step_var = np.var(steps, axis=0, ddof=1) if len(samples) > 2 else np.ones(d)
        speed_var = float(np.var(np.diff(speeds), ddof=1)) if len(samples) > 2 else 1.0
        # Floors keep the priors proper when the warm-up saw (almost) no movement.
        step_var = np.maximum(step_var, 1e-2)
        speed_peak = max(float(speeds.max()), 1.0)
        delta = self.params.position_prior_delta
        position = RegressionPrior(D=delta**2 * np.eye(d), nu=d + 2.0, S=np.diag(step_var))
        speed = None
        if self.params.method == "vmci":
            speed = RegressionPrior(D=speed_peak**2 * np.eye(2), nu=3.0, S=np.array([[max(speed_var, 1e-2)]]))
        self.priors = ModelPriors(position, speed)
        return samples

    def _normalise(self, time_s: float, hand_position_mm: np.ndarray) -> tuple[float, np.ndarray, float]:
        position = (hand_position_mm - self.origin) / self.scale
        speed = 0.0
        if self._previous is not None:
            step = position - self._previous
            speed = math.sqrt(step @ step)  # np.linalg.norm's own arithmetic, without its Python-level dispatch
        self._previous = position
        return time_s, position, speed

    @property
    def state_bytes(self) -> int:
        fixed = [a for a in (self.origin, self.scale, self._previous) if a is not None]
        return sum(p.nbytes + 24 for _, p in self._buffer) + sum(a.nbytes for a in fixed) + 64


class StreamSegmenter:
    """Online segmentation of one stream of source frames (time, 3-D hand position in mm).

    Parameters
    ----------
    params
        Model and signal-path parameters.
    source_rate_hz
        Frame rate of the source, at least ``params.rate_hz``; any ratio of the two (250 Hz to 20 Hz: a sample
        every 12.5 frames, extrapolated from the filtered frames before it; docs/design.md §4, signal path).
    keep_samples
        With a positive value, the newest that many segmentation-rate hand positions (filtered, in mm)
        are kept in :attr:`history`, for naming the building blocks that the change points close.
    forecast
        With parameters, each engine step after the open segment's speed peak forecasts the segment's end
        (:mod:`~vmci_stream.model.forecast`): :attr:`forecasts` holds those of the latest :meth:`push` or
        :meth:`finish`. They only read the engine's state: the change points are the same without them.

    Occluded frames (NaN) are bridged by linear interpolation when the gap is at most
    ``bridge_gap_s``; a longer gap ends the current segment (its change points are
    flushed) and restarts the engine with fresh state, keeping the normalisation and the
    sampling grid (the frames sampled after the gap are those the stream would have sampled);
    a stream that begins occluded samples on the grid of its first frame too.
    Sample indices and times of the emitted change points are those of the whole stream.

    Examples
    --------
    >>> from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration, HAND_MARKER
    >>> recording, labels = simulate_demonstration(SimulationParams(rate_hz=60, reaches=6), seed=0)
    >>> seg = StreamSegmenter(source_rate_hz=recording.rate_hz)
    >>> hand = recording.marker(HAND_MARKER)
    >>> points = [cp for t, p in zip(recording.time_s, hand) for cp in seg.push(t, p)]
    >>> points += seg.finish()
    >>> len([cp for cp in points if cp.status == "final"]) >= 6
    True
    """

    def __init__(self, params: SegmenterParams | None = None, *, source_rate_hz: float, keep_samples: int = 0,
                 forecast: ForecastParams | None = None) -> None:
        self.params = params or SegmenterParams()
        self._engine_settings = self.params.engine()
        if forecast is not None:
            if self.params.method != "vmci":
                raise InputError("forecasting a segment's end needs the speed model: method vmci, not mci")
            # Checked, and the shared bell table built, now rather than with the stream's first sample.
            checked = forecast.settings(rate_hz=self.params.rate_hz, speed_per_mm_s=1.0)
            forecast_bells(checked.longest + checked.horizon, checked.peaks, self._engine_settings.speed_profile)
        self._forecast = forecast
        self.forecasts: list[EndForecast] = []
        """The forecasts issued during the latest :meth:`push` or :meth:`finish`, oldest first (a new list then)."""
        self.forecasting = True
        """With ``forecast``, whether the next pushes forecast: a service behind its stream skips the forecasts
        that a newer sample, already waiting, supersedes."""
        self.history: SampleHistory | None = SampleHistory(keep_samples) if keep_samples > 0 else None
        self.source_rate_hz = float(source_rate_hz)
        self._downsampler = Downsampler(self.source_rate_hz, self.params.rate_hz, self.params.downsample)
        self._frame_period = 1.0 / self.source_rate_hz
        if self.params.method == "vmci":
            # Build the shared speed tables now (once per process), not in the frame that ends the warm-up.
            settings = self._engine_settings
            speed_tables(settings.max_segment_samples, settings.peaks, settings.speed_profile)
        self._normaliser = CausalNormaliser(self.params)
        self._engine: VmciSegmenter | None = None
        self._engine_offset = 0  # stream sample index of the current engine's sample 0
        self._backlog: deque[tuple[float, np.ndarray, float]] = deque()
        self._samples = 0  # segmentation-rate samples produced so far
        self._last_time: float | None = None
        self._last_valid: tuple[float, tuple[float, float, float]] | None = None
        self._gap_started: float | None = None
        self.frames_in = 0
        self.frames_bridged = 0
        self.gaps_bridged = 0
        self.restarts = 0
        self._finished = False

    @property
    def state_bytes(self) -> int:
        engine = self._engine.state_bytes if self._engine is not None else 0
        backlog = sum(p.nbytes + 32 for _, p, _ in self._backlog)
        bookkeeping = 128  # the last valid frame, the speed peaks
        history = self.history.state_bytes if self.history is not None else 0
        return engine + backlog + history + self._normaliser.state_bytes + self._downsampler.state_bytes + bookkeeping

    @property
    def samples(self) -> int:
        """Segmentation-rate samples produced so far (bridged ones included)."""
        return self._samples

    @property
    def pending_samples(self) -> int:
        """Segmentation-rate samples waiting for the engine: the warm-up's, caught up a few per frame."""
        return len(self._backlog)

    @property
    def alive_particles(self) -> int:
        return self._engine.alive_particles if self._engine is not None else 0

    def push(self, time_s: float, hand_position_mm: Sequence[float] | np.ndarray) -> list[ChangePoint]:
        """One source frame; NaN coordinates mark an occluded hand marker."""
        if self._finished:
            raise InputError("push() after finish(): use a new StreamSegmenter for a new stream")
        try:
            x, y, z = (float(c) for c in hand_position_mm)
        except (TypeError, ValueError):
            shape = np.shape(hand_position_mm)
            raise InputError(f"hand position must be 3 coordinates, got shape {shape}") from None
        time_s = float(time_s)
        if not math.isfinite(time_s):
            raise InputError(f"frame time must be finite, got {time_s}")
        if math.isinf(x) or math.isinf(y) or math.isinf(z):
            raise InputError(f"hand position must be finite or NaN (occluded), got {[x, y, z]}")
        if abs(x) > MAX_COORDINATE_MM or abs(y) > MAX_COORDINATE_MM or abs(z) > MAX_COORDINATE_MM:
            raise InputError(f"hand position {[x, y, z]} is beyond {MAX_COORDINATE_MM:g} mm: not a motion-capture value")
        if self._last_time is not None and not time_s > self._last_time:
            raise InputError(f"frame time must increase: {time_s} s after {self._last_time} s")
        self._last_time = time_s
        self.frames_in += 1
        if self.forecasts:
            self.forecasts = []
        position = (x, y, z)
        samples_before = self._samples
        emitted: list[ChangePoint] = []
        if math.isnan(x) or math.isnan(y) or math.isnan(z):
            if self._gap_started is None:
                self._gap_started = time_s
        else:
            if self._last_valid is not None and time_s - self._last_valid[0] > 1.5 * self._frame_period:
                missing = int(round((time_s - self._last_valid[0]) / self._frame_period)) - 1
                emitted += self._bridge(self._last_valid, time_s, np.array(position), missing)
            elif self._last_valid is None and self._gap_started is not None:
                # The stream began occluded: sample on the grid of its first frame, as its source groups frames.
                self._downsampler.skip(int(round((time_s - self._gap_started) / self._frame_period)))
            self._gap_started = None
            self._frame(time_s, position)
        if self._backlog:
            # This frame's own samples (bridged ones included) and a bounded share of the warm-up's backlog,
            # occluded frames too: an occlusion as the warm-up ends must not pile the backlog onto one frame.
            emitted += self._drain(time_s, self._samples - samples_before + CATCH_UP_SAMPLES_PER_FRAME)
        return emitted

    def feed(self, frame: tuple[float, Sequence[float]]) -> list[ChangePoint]:
        """:meth:`push` with ``(time, hand position)`` as one sample, as every online segmenter takes one
        (vmci_stream.segmenters)."""
        return self.push(*frame)

    def finish(self) -> list[ChangePoint]:
        """End of stream: flush every remaining change point as final."""
        if self._finished:
            return []
        self._finished = True
        if self.forecasts:
            self.forecasts = []
        return self._end_engine()

    # ----------------------------------------------------------------
    def _bridge(self, last_valid: tuple[float, tuple[float, float, float]], time_s: float, position: np.ndarray,
                missing: int) -> list[ChangePoint]:
        last_time, last_position = last_valid
        if (time_s - last_time) <= self.params.bridge_gap_s + 0.5 * self._frame_period:
            self.gaps_bridged += 1
            self.frames_bridged += missing
            for i in range(1, missing + 1):
                w = i / (missing + 1)
                bridged = (1 - w) * np.asarray(last_position) + w * position
                self._frame(last_time + w * (time_s - last_time), tuple(bridged.tolist()))
            return []
        # A long gap: the movement across it is unknown, so segmentation restarts after it, on the stream's
        # sampling grid: a source sending a segmentation period of frames per message ends each message with a
        # frame this samples (FrameBatcher), and after the gap it still does.
        self.restarts += 1
        emitted = self._end_engine()
        self._downsampler.skip(missing)
        self._normaliser._previous = None
        return emitted

    def _frame(self, time_s: float, position: tuple[float, float, float]) -> None:
        """Queue the segmentation-rate sample this frame completes, if any (``push`` drains the queue)."""
        self._last_valid = (time_s, position)
        sample = self._downsampler.push(position)
        if sample is not None:
            self._samples += 1
            if self.history is not None:
                self.history.append(sample)
            lead = self._downsampler.lead_frames
            # An instant between two frames (a rate that is no integer multiple) is stamped with its own time.
            self._backlog.extend(self._normaliser.push(time_s + lead * self._frame_period if lead else time_s, sample))

    def _drain(self, now_s: float, limit: int | None) -> list[ChangePoint]:
        """Run backlogged samples through the engine; at most ``limit`` per frame, so that the
        warm-up's backlog is caught up over the next frames instead of stalling one of them."""
        emitted: list[ChangePoint] = []
        count = 0
        while self._backlog and (limit is None or count < limit):
            t, normalised, speed = self._backlog.popleft()
            emitted += self._to_engine(t, normalised, speed)
            count += 1
        return [dataclasses.replace(cp, emitted_at_s=now_s) for cp in emitted]

    def _to_engine(self, time_s: float, position: np.ndarray, speed: float) -> list[ChangePoint]:
        if self._engine is None:
            priors = self._normaliser.priors
            # Samples come out of the normaliser once it has fixed them (physical ones from the start).
            assert priors is not None
            forecast = None
            if self._forecast is not None:
                scale = self._normaliser.scale
                assert scale is not None  # fixed with the priors
                # A normalised speed of 1 is rate x scale mm/s (per axis with warm-up priors: their geometric mean).
                mm_s = self.params.rate_hz * float(np.exp(np.log(scale).mean()))
                forecast = self._forecast.settings(rate_hz=self.params.rate_hz, speed_per_mm_s=1.0 / mm_s)
            self._engine = VmciSegmenter(priors, self._engine_settings, forecast=forecast)
        points = self._globalise(self._engine.update(time_s, position, speed))
        if self._forecast is not None and self.forecasting and (ahead := self._engine.forecast_end()) is not None:
            k = self._engine_offset
            self.forecasts.append(dataclasses.replace(ahead, sample_index=ahead.sample_index + k,
                                                      segment_start_index=ahead.segment_start_index + k)
                                  if k else ahead)
        return points

    def _end_engine(self) -> list[ChangePoint]:
        self._backlog.extend(self._normaliser.fix())
        now_s = self._last_valid[0] if self._last_valid is not None else 0.0
        emitted = self._drain(now_s, limit=None)
        if self._engine is not None:
            emitted += [dataclasses.replace(cp, emitted_at_s=now_s) for cp in self._globalise(self._engine.finish())]
            self._engine = None
        self._engine_offset = self._samples
        return emitted

    def _globalise(self, change_points: list[ChangePoint]) -> list[ChangePoint]:
        if self._engine_offset == 0:
            return change_points
        k = self._engine_offset
        return [
            dataclasses.replace(cp, sample_index=cp.sample_index + k, segment_start_index=cp.segment_start_index + k)
            for cp in change_points
        ]


@dataclasses.dataclass(frozen=True)
class Segmentation:
    """Result of :func:`segment`: change points as sample indices, including the sequence start and end."""

    change_points: list[int]
    events: list[ChangePoint]
    samples: int
    time_s: np.ndarray
    history: SampleHistory | None = None
    """The stream's kept hand positions (``keep_samples``), else None."""
    forecasts: tuple[EndForecast, ...] = ()
    """Every forecast of the stream (``forecast``), oldest first."""


def segment(
    time_s: np.ndarray,
    hand_position_mm: np.ndarray,
    params: SegmenterParams | None = None,
    *,
    source_rate_hz: float,
    reference: bool = False,
    keep_samples: int = 0,
    forecast: ForecastParams | None = None,
) -> Segmentation:
    """Segment a whole recording of source frames.

    ``reference=False`` pushes the frames one by one through :class:`StreamSegmenter`
    (so the result is exactly the online one). ``reference=True`` reproduces the
    published implementation: plain decimation, whole-recording normalisation and
    priors, ``p = 1/T``, no length limit, length-1 merge, the last sample unused;
    ``params.particles``, ``alpha``, ``seed`` and ``method`` still apply
    (``particles=None`` gives the exact MAP of ``reference_unfiltered_map.json``).
    ``keep_samples`` (online only) keeps that many hand positions in the result's ``history``; ``forecast``
    (online only) collects the stream's forecasts of each segment's end in its ``forecasts``.

    Examples
    --------
    >>> from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration, HAND_MARKER
    >>> recording, labels = simulate_demonstration(SimulationParams(rate_hz=60, reaches=6), seed=0)
    >>> result = segment(recording.time_s, recording.marker(HAND_MARKER), source_rate_hz=60.0)
    >>> result.change_points[0], result.change_points[-1] == result.samples - 1
    (0, True)
    """
    params = params or SegmenterParams()
    time_s = np.asarray(time_s, dtype=np.float64)
    hand_position_mm = np.asarray(hand_position_mm, dtype=np.float64)
    if time_s.ndim != 1 or hand_position_mm.shape != (time_s.size, 3):
        raise InputError(f"need times (n,) and hand positions (n, 3), got {time_s.shape} and {hand_position_mm.shape}")
    if time_s.size < 2:
        raise InputError(f"a recording needs at least 2 frames, got {time_s.size}")
    if not reference:
        seg = StreamSegmenter(params, source_rate_hz=source_rate_hz, keep_samples=keep_samples, forecast=forecast)
        forecasts: list[EndForecast] = []
        if forecast is None:
            events = run_online(seg, ((float(t), p) for t, p in zip(time_s, hand_position_mm)))
        else:
            events = []
            for t, p in zip(time_s, hand_position_mm):
                events += seg.push(float(t), p)
                forecasts += seg.forecasts
            events += seg.finish()
            forecasts += seg.forecasts
        finals = [cp.sample_index for cp in events if cp.status == "final"]
        samples = seg.samples
        times = sample_times(time_s, seg._downsampler.ratio, samples)
        return Segmentation([0, *finals, samples - 1], events, samples, times, seg.history, tuple(forecasts))
    if forecast is not None:
        raise InputError("forecasts come from the online path: reference=False")
    picked = sampled_frames(rate_ratio(source_rate_hz, params.rate_hz), time_s.size)
    times, hand = time_s[picked], hand_position_mm[picked]
    inputs = reference_inputs(times, hand, with_speed=params.method == "vmci")
    T = times.size
    engine = VmciSegmenter(inputs.priors, reference_settings(inputs.hazard, T, particles=params.particles,
                                                             alpha=params.alpha, seed=params.seed))
    # The reference leaves its last sample unused.
    events = run_online(engine, zip(times[: T - 1], inputs.position[: T - 1], inputs.speed_scaled[: T - 1]))
    return Segmentation([engine.segmentation_start, *[cp.sample_index for cp in events], T - 1], events, T, times)
