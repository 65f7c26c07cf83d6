"""Labelled synthetic hand-movement demonstrations for tests and benchmarks.

A demonstration is a sequence of goal-directed reaches between random targets
in a workspace, each with a minimum-jerk position profile (so the hand speed is
a single bell), separated by idle pauses in which the hand holds still apart
from tremor and slow drift. Positions are millimetres in a Qualisys-like frame;
the hand marker is ``Hand top`` as in the real pick-and-place recordings, with
``Shoulder`` and ``Elbow`` markers beside it. Labels are one ``reach`` or
``idle`` segment per movement in QTM frame numbers, so the true change points
are the union of segment starts and ends, as for the real data.

The trajectory is planned movement by movement (a few numbers each) and
rendered for whole frame ranges at once, which lets the whole-recording
function and the chunked stream share one code path and keeps an hour-long
stream's memory to one chunk.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from numbers import Integral

import numpy as np

from vmci_stream.io.labels import LabelSegment
from vmci_stream.io.qtm_tsv import HAND_MARKER, QtmRecording

ELBOW_MARKER = "Elbow"
SHOULDER_MARKER = "Shoulder"
REACH_LABEL = "reach"
IDLE_LABEL = "idle"
MAX_RATE_HZ = 500.0
DEFAULT_REACHES = 8

# Shoulder position relative to the workspace centre: above, behind and to the
# side of the workspace, like the subject's shoulder over the table.
_SHOULDER_OFFSET_MM = np.array([80.0, 90.0, 450.0])
# How far the trunk leans with the hand, as a fraction of the hand's offset.
_SHOULDER_LEAN = 0.08
# Upper arm and forearm-to-hand-top lengths of an adult arm.
_UPPER_ARM_MM = 300.0
_FOREARM_MM = 350.0
# Physiological tremor band of a resting hand.
_TREMOR_HZ = (8.0, 12.0)
# Candidate directions drawn at once per reach target; more only cost memory.
_TARGET_CANDIDATES = 32


@dataclass(frozen=True, slots=True)
class SimulationParams:
    """What to simulate; every value is checked on construction.

    Parameters
    ----------
    rate_hz
        Frame rate in Hz, in ``(0, 500]`` (500 Hz is the rig's maximum).
    reaches
        Number of reaches. Give this or ``duration_s``, not both; with
        neither, ``reaches`` becomes ``DEFAULT_REACHES``.
    duration_s
        Length of the recording in seconds; as many complete reaches as fit,
        the rest is an idle hold.
    first_frame
        QTM frame number of the first frame (QTM exports do not start at 0);
        ``time_s`` is ``(frame - 1) / rate_hz`` as in QTM.
    workspace_centre_mm, workspace_half_extent_mm
        Box (centre and half side lengths, mm) that holds every reach target.
    reach_amplitude_mm
        ``(low, high)`` range of the straight-line distance of one reach; high
        may not exceed the half extents' norm, so that a target at that
        distance exists from every point of the box.
    reach_duration_s
        ``(low, high)`` range of one reach's duration. Amplitude and duration
        are drawn independently, so the peak speed (1.875 amplitude /
        duration for minimum jerk) varies too. At very low rates a reach
        lasts at least two frame periods.
    reach_curvature
        Largest sideways bow of a reach path as a fraction of its amplitude,
        in ``[0, 0.25]``; beyond that the speed profile may lose its single
        peak.
    pause_probability
        Chance of an idle pause between two reaches; the demonstration always
        starts and ends with one.
    pause_duration_s
        ``(low, high)`` range of one pause's duration.
    pause_drift_mm
        Standard deviation (per axis) of the slow drift of the hand over one
        pause.
    tremor_mm
        Amplitude of the 8-12 Hz tremor during pauses.
    noise_mm
        Standard deviation of the Gaussian sensor noise on every coordinate.
    occlusion_prob
        Chance that a movement (reach or pause) contains an occlusion gap of
        the hand marker; 0 turns occlusions off.
    occlusion_duration_s
        ``(low, high)`` range of one gap's duration; a gap is at least one
        frame and ends with its movement at the latest.

    Raises
    ------
    ValueError
        If a value is out of range; the message names it.
    """

    rate_hz: float = 60.0
    reaches: int | None = None
    duration_s: float | None = None
    first_frame: int = 1
    workspace_centre_mm: tuple[float, float, float] = (400.0, 250.0, -300.0)
    workspace_half_extent_mm: tuple[float, float, float] = (300.0, 350.0, 200.0)
    reach_amplitude_mm: tuple[float, float] = (150.0, 500.0)
    reach_duration_s: tuple[float, float] = (0.6, 1.6)
    reach_curvature: float = 0.1
    pause_probability: float = 0.5
    pause_duration_s: tuple[float, float] = (0.2, 1.0)
    pause_drift_mm: float = 2.0
    tremor_mm: float = 0.3
    noise_mm: float = 0.5
    occlusion_prob: float = 0.0
    occlusion_duration_s: tuple[float, float] = (0.05, 0.5)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 0 < self.rate_hz <= MAX_RATE_HZ):
            raise ValueError(f"rate_hz must be > 0 and <= {MAX_RATE_HZ:g} Hz, got {self.rate_hz}")
        if self.reaches is not None and self.duration_s is not None:
            raise ValueError("give reaches or duration_s, not both")
        if self.reaches is None and self.duration_s is None:
            object.__setattr__(self, "reaches", DEFAULT_REACHES)
        if self.reaches is not None and (isinstance(self.reaches, bool) or not isinstance(self.reaches, Integral)
                                         or self.reaches < 1):
            raise ValueError(f"reaches must be an integer >= 1, got {self.reaches!r}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s must be > 0 s, got {self.duration_s}")
        if self.duration_s is not None and round(self.duration_s * self.rate_hz) < 2:
            raise ValueError(f"duration_s={self.duration_s} at {self.rate_hz:g} Hz gives fewer than 2 frames")
        if isinstance(self.first_frame, bool) or not isinstance(self.first_frame, Integral) or self.first_frame < 1:
            raise ValueError(f"first_frame must be an integer >= 1, got {self.first_frame!r}")
        _check_vector("workspace_centre_mm", self.workspace_centre_mm)
        _check_vector("workspace_half_extent_mm", self.workspace_half_extent_mm)
        if min(self.workspace_half_extent_mm) <= 0:
            raise ValueError(f"workspace_half_extent_mm must be > 0 on every axis, got {self.workspace_half_extent_mm}")
        _check_range("reach_amplitude_mm", self.reach_amplitude_mm, positive=True)
        reachable = math.hypot(*self.workspace_half_extent_mm)
        if self.reach_amplitude_mm[1] > reachable:
            raise ValueError(
                f"reach_amplitude_mm high end {self.reach_amplitude_mm[1]} exceeds {reachable:.1f} mm, the norm of "
                "workspace_half_extent_mm: from a corner of the workspace no target that far may exist"
            )
        _check_range("reach_duration_s", self.reach_duration_s, positive=True)
        _check_in("reach_curvature", self.reach_curvature, 0.0, 0.25)
        _check_in("pause_probability", self.pause_probability, 0.0, 1.0)
        _check_range("pause_duration_s", self.pause_duration_s, positive=True)
        _check_in("pause_drift_mm", self.pause_drift_mm, 0.0, math.inf)
        _check_in("tremor_mm", self.tremor_mm, 0.0, math.inf)
        _check_in("noise_mm", self.noise_mm, 0.0, math.inf)
        _check_in("occlusion_prob", self.occlusion_prob, 0.0, 1.0)
        _check_range("occlusion_duration_s", self.occlusion_duration_s, positive=True)


def _check_vector(name: str, value: Sequence[float]) -> None:
    if len(value) != 3 or not all(math.isfinite(v) for v in value):
        raise ValueError(f"{name} must be 3 finite numbers (x, y, z), got {value!r}")


def _check_range(name: str, value: Sequence[float], positive: bool) -> None:
    if len(value) != 2 or not all(math.isfinite(v) for v in value) or value[0] > value[1]:
        raise ValueError(f"{name} must be (low, high) finite numbers with low <= high, got {value!r}")
    if positive and value[0] <= 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")


def _check_in(name: str, value: float, low: float, high: float) -> None:
    if not (low <= value <= high) or math.isnan(value):
        raise ValueError(f"{name} must be in [{low:g}, {high:g}], got {value}")


@dataclass(frozen=True, slots=True)
class _Movement:
    """One reach or pause, frames counted from 0; it shares its end frame with the next one's start."""

    label: str
    start_frame: int
    end_frame: int
    start_mm: np.ndarray
    displacement_mm: np.ndarray
    bend_mm: np.ndarray
    tremor_mm: np.ndarray
    tremor_hz: float
    tremor_phase: float
    occlusion: tuple[int, int] | None


@dataclass(frozen=True, slots=True)
class _Generators:
    """Independent streams: noise drawn chunk by chunk, or occlusions switched on, leave the movements unchanged."""

    plan: np.random.Generator
    occlusion: np.random.Generator
    hand_noise: np.random.Generator
    arm_noise: np.random.Generator


def _generators(seed: int) -> _Generators:
    return _Generators(*(np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4)))


def _plan_movements(params: SimulationParams, generators: _Generators) -> Iterator[_Movement]:
    """The movements in order: a pause, then reaches with pauses between some, then a pause."""
    rng = generators.plan
    low = np.asarray(params.workspace_centre_mm) - np.asarray(params.workspace_half_extent_mm)
    high = np.asarray(params.workspace_centre_mm) + np.asarray(params.workspace_half_extent_mm)
    last_frame = None if params.duration_s is None else round(params.duration_s * params.rate_hz) - 1

    def fits(frames: int) -> bool:
        return last_frame is None or frame + frames <= last_frame

    def pause_frames() -> int:
        return max(1, round(rng.uniform(*params.pause_duration_s) * params.rate_hz))

    def pause(frames: int) -> _Movement:
        return _Movement(
            IDLE_LABEL, frame, frame + frames, position,
            displacement_mm=rng.normal(0.0, params.pause_drift_mm, 3),
            bend_mm=np.zeros(3),
            tremor_mm=_unit(rng.normal(size=3)) * params.tremor_mm,
            tremor_hz=rng.uniform(*_TREMOR_HZ),
            tremor_phase=rng.uniform(0.0, 2 * np.pi),
            occlusion=_draw_occlusion(params, generators.occlusion, frame, frame + frames),
        )

    frame, position = 0, rng.uniform(low, high)
    reaches_done = 0
    pause_next = True
    while True:
        if pause_next:
            frames = pause_frames()
            if not fits(frames):
                break
            movement = pause(frames)
            yield movement
            frame, position = movement.end_frame, movement.start_mm + movement.displacement_mm
        frames = max(2, round(rng.uniform(*params.reach_duration_s) * params.rate_hz))
        if not fits(frames):
            break
        movement = _plan_reach(params, generators, frame, frames, position, low, high)
        yield movement
        frame, position = movement.end_frame, movement.start_mm + movement.displacement_mm
        reaches_done += 1
        if reaches_done == params.reaches:
            yield pause(pause_frames())
            return
        pause_next = rng.uniform() < params.pause_probability
    # Only a fixed duration stops early: hold still until its end.
    if last_frame is not None and frame < last_frame:
        yield pause(last_frame - frame)


def _plan_reach(
    params: SimulationParams, generators: _Generators, frame: int, frames: int,
    position: np.ndarray, low: np.ndarray, high: np.ndarray,
) -> _Movement:
    rng = generators.plan
    amplitude = rng.uniform(*params.reach_amplitude_mm)
    directions = _unit(rng.normal(size=(_TARGET_CANDIDATES, 3)))
    targets = position + amplitude * directions
    inside = np.flatnonzero(np.all((targets >= low) & (targets <= high), axis=1))
    if inside.size:
        target = targets[inside[0]]
    else:
        # The straight line to the farthest corner stays in the box and is at least as long as any
        # valid amplitude (checked in SimulationParams), so this target always exists.
        corner = np.where(position - low > high - position, low, high)
        target = position + amplitude * _unit(corner - position)
    displacement = target - position
    sideways = _unit(np.cross(displacement, rng.normal(size=3)))
    bow = rng.uniform(-params.reach_curvature, params.reach_curvature) * amplitude
    return _Movement(
        REACH_LABEL, frame, frame + frames, position, displacement,
        bend_mm=bow * sideways, tremor_mm=np.zeros(3), tremor_hz=0.0, tremor_phase=0.0,
        occlusion=_draw_occlusion(params, generators.occlusion, frame, frame + frames),
    )


def _draw_occlusion(params: SimulationParams, rng: np.random.Generator, start: int, end: int) -> tuple[int, int] | None:
    if rng.uniform() >= params.occlusion_prob:
        return None
    length = max(1, round(rng.uniform(*params.occlusion_duration_s) * params.rate_hz))
    first = int(rng.integers(start, end))
    return first, min(first + length, end)


def _unit(vectors: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(vectors, axis=-1, keepdims=True)
    return vectors / np.where(norm > 0, norm, 1.0)


def _hand_positions(movements: Sequence[_Movement], frames: np.ndarray, rate_hz: float) -> np.ndarray:
    """Noise-free hand positions (n, 3) at ``frames``, which the movements must cover."""
    starts = np.array([m.start_frame for m in movements])
    ends = np.array([m.end_frame for m in movements])
    which = np.searchsorted(starts, frames, side="right") - 1
    start, end = starts[which], ends[which]
    phase = ((frames - start) / (end - start))[:, None]
    progress = phase**3 * (10.0 - 15.0 * phase + 6.0 * phase**2)
    tremor_hz = np.array([m.tremor_hz for m in movements])[which, None]
    tremor_phase = np.array([m.tremor_phase for m in movements])[which, None]
    # The sin(pi * phase) envelope lets the tremor fade in and out, so movements join without a jump.
    tremor = np.sin(np.pi * phase) * np.sin(2 * np.pi * tremor_hz * (frames - start)[:, None] / rate_hz + tremor_phase)
    return (
        np.stack([m.start_mm for m in movements])[which]
        + progress * np.stack([m.displacement_mm for m in movements])[which]
        + 4.0 * progress * (1.0 - progress) * np.stack([m.bend_mm for m in movements])[which]
        + tremor * np.stack([m.tremor_mm for m in movements])[which]
    )


def _occlude(hand_mm: np.ndarray, frames: np.ndarray, movements: Sequence[_Movement]) -> None:
    for movement in movements:
        if movement.occlusion is not None:
            first, stop = movement.occlusion
            hand_mm[(frames >= first) & (frames < stop)] = np.nan


def _arm_positions(hand_mm: np.ndarray, params: SimulationParams) -> tuple[np.ndarray, np.ndarray]:
    """Shoulder and elbow (n, 3) of a two-link arm whose hand follows ``hand_mm``."""
    centre = np.asarray(params.workspace_centre_mm)
    shoulder = centre + _SHOULDER_OFFSET_MM + _SHOULDER_LEAN * (hand_mm - centre)
    reach = hand_mm - shoulder
    distance = np.linalg.norm(reach, axis=1, keepdims=True)
    along = reach / distance
    # Law of cosines; past full stretch the arm is straight.
    to_elbow = np.clip((_UPPER_ARM_MM**2 - _FOREARM_MM**2 + distance**2) / (2 * distance), None, _UPPER_ARM_MM)
    bend = np.sqrt(np.maximum(_UPPER_ARM_MM**2 - to_elbow**2, 0.0))
    # The elbow hangs down; for a hand straight below the shoulder it points forward instead.
    down = np.array([0.0, 0.0, -1.0])
    hint = np.where(np.abs(along @ down)[:, None] > 0.9, np.array([1.0, 0.0, 0.0]), down)
    sideways = _unit(hint - np.sum(hint * along, axis=1, keepdims=True) * along)
    return shoulder, shoulder + to_elbow * along + bend * sideways


def _label(movement: _Movement, first_frame: int) -> LabelSegment:
    # int() because a numpy first_frame would otherwise leak numpy integers into the label JSON.
    return LabelSegment(int(first_frame + movement.start_frame), int(first_frame + movement.end_frame), movement.label)


def simulate_demonstration(params: SimulationParams, seed: int) -> tuple[QtmRecording, list[LabelSegment]]:
    """Simulate one labelled demonstration.

    Parameters
    ----------
    params
        What to simulate.
    seed
        Seed of the random generators; the same seed gives the same recording.

    Returns
    -------
    recording
        Markers ``Hand top``, ``Elbow`` and ``Shoulder`` in mm, NaN rows of
        ``Hand top`` where occluded.
    labels
        One ``reach`` or ``idle`` segment per movement, in QTM frame numbers;
        consecutive segments share their boundary frame.
    """
    generators = _generators(seed)
    movements = list(_plan_movements(params, generators))
    frames = np.arange(movements[-1].end_frame + 1)
    clean_hand = _hand_positions(movements, frames, params.rate_hz)
    hand = clean_hand + generators.hand_noise.normal(0.0, params.noise_mm, clean_hand.shape)
    _occlude(hand, frames, movements)
    shoulder, elbow = _arm_positions(clean_hand, params)
    arm_noise = generators.arm_noise.normal(0.0, params.noise_mm, (2, *clean_hand.shape))
    frame_numbers = frames + params.first_frame
    recording = QtmRecording(
        frame_numbers=frame_numbers,
        time_s=(frame_numbers - 1) / params.rate_hz,
        markers={SHOULDER_MARKER: shoulder + arm_noise[0], ELBOW_MARKER: elbow + arm_noise[1], HAND_MARKER: hand},
        rate_hz=params.rate_hz,
    )
    return recording, [_label(m, params.first_frame) for m in movements]


def iter_demonstration_chunks(
    params: SimulationParams, seed: int, chunk_s: float
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Stream the hand marker of :func:`simulate_demonstration` in chunks.

    Concatenated, the chunks equal the whole recording's ``Hand top`` for the
    same ``params`` and ``seed``; memory stays at one chunk and the movements
    it spans, however long the demonstration.

    Parameters
    ----------
    params
        What to simulate.
    seed
        Seed of the random generators.
    chunk_s
        Chunk length in seconds (at least one frame); the last chunk may be
        shorter.

    Yields
    ------
    time_s : np.ndarray
        (m,) frame times in seconds.
    hand_position_mm : np.ndarray
        (m, 3) hand marker positions, NaN rows where occluded.
    frame_numbers : np.ndarray
        (m,) QTM frame numbers.

    Raises
    ------
    ValueError
        If ``chunk_s`` is not positive.
    """
    if not (math.isfinite(chunk_s) and chunk_s > 0):
        raise ValueError(f"chunk_s must be > 0 s, got {chunk_s}")
    chunk_frames = max(1, round(chunk_s * params.rate_hz))
    generators = _generators(seed)
    plan = _plan_movements(params, generators)
    window: list[_Movement] = [next(plan)]
    first = 0
    while True:
        stop = first + chunk_frames
        # Frame f belongs to the movement that starts at or before it and ends after it (the last one also
        # owns its end frame), so the window must reach past the chunk.
        while window[-1].end_frame < stop:
            following = next(plan, None)
            if following is None:
                stop = window[-1].end_frame + 1
                break
            window.append(following)
        frames = np.arange(first, stop)
        hand = _hand_positions(window, frames, params.rate_hz)
        hand += generators.hand_noise.normal(0.0, params.noise_mm, hand.shape)
        _occlude(hand, frames, window)
        frame_numbers = frames + params.first_frame
        yield (frame_numbers - 1) / params.rate_hz, hand, frame_numbers
        if stop > window[-1].end_frame:
            return
        window = [m for m in window if m.end_frame >= stop]
        first = stop


def iter_demonstration_labels(params: SimulationParams, seed: int) -> Iterator[LabelSegment]:
    """The labels of :func:`simulate_demonstration` one at a time, for streams too long to hold.

    Parameters
    ----------
    params
        What to simulate.
    seed
        Seed of the random generators.

    Yields
    ------
    LabelSegment
        One ``reach`` or ``idle`` segment per movement, in order.
    """
    for movement in _plan_movements(params, _generators(seed)):
        yield _label(movement, params.first_frame)
