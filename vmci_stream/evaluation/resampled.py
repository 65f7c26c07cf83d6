"""Demonstrations resampled to another capture rate, for ``vmci evaluate --resample-to HZ``.

The shared demonstrations were captured at 60 Hz. A rig at 240 Hz (an integer multiple of the 20 Hz
segmentation rate) and one at 250 Hz (no integer multiple) see the same hand movement; resampled to each rate,
the demonstrations show what the signal path at each ratio costs in score, the movement and the labels held
equal. Positions are linear between the recorded frames (a frame next to an occluded one is occluded: nothing is
invented across a gap), and the labels' frame numbers are moved to the new rate, so that the ground truth at the
segmentation rate stays what it was (``round(F / k)`` moves by less than a tenth of a sample).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from vmci_stream.errors import InputError
from vmci_stream.io.labels import LabelSegment
from vmci_stream.io.qtm_tsv import QtmRecording

MAX_RESAMPLED_RATE_HZ = 2000.0
"""The fastest rate resampled to: beyond the cameras of manipulation labs (a 60 Hz demonstration at 2 kHz is
33 times its frames)."""


def resample_recording(recording: QtmRecording, rate_hz: float, markers: tuple[str, ...]) -> QtmRecording:
    """``recording``'s ``markers`` at ``rate_hz``, on the grid of its first frame (frame numbers scaled).

    Examples
    --------
    >>> from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration, HAND_MARKER
    >>> recording, _ = simulate_demonstration(SimulationParams(rate_hz=60, reaches=2), seed=0)
    >>> faster = resample_recording(recording, 250.0, (HAND_MARKER,))
    >>> faster.rate_hz, len(faster.time_s) == (len(recording.time_s) - 1) * 250 // 60 + 1
    (250.0, True)
    """
    if not (math.isfinite(rate_hz) and 0 < rate_hz <= MAX_RESAMPLED_RATE_HZ):
        raise InputError(f"a rate to resample to must be a positive number of Hz up to {MAX_RESAMPLED_RATE_HZ:g}, "
                         f"got {rate_hz}")
    frames = len(recording.time_s)
    if frames < 2:
        raise InputError(f"a recording needs at least 2 frames to be resampled, got {frames}")
    scale = rate_hz / recording.rate_hz
    count = int(math.floor((frames - 1) * scale + 1e-9)) + 1
    position = np.arange(count) / scale  # in source frames
    below = np.minimum(np.floor(position).astype(np.int64), frames - 2)
    weight = (position - below)[:, None]
    resampled = {}
    for name in markers:
        trajectory = recording.marker(name)
        before, after = trajectory[below], trajectory[below + 1]
        # On a recorded frame its value exactly; between two, the line between them (NaN where either is).
        value = before + weight * (after - before)
        on_after = weight[:, 0] == 1.0
        value[weight[:, 0] == 0.0] = before[weight[:, 0] == 0.0]
        value[on_after] = after[on_after]
        resampled[name] = value
    first = int(round(int(recording.frame_numbers[0]) * scale))
    header = {**recording.header, "FREQUENCY": [f"{rate_hz:g}"], "NO_OF_FRAMES": [str(count)]}
    return dataclasses.replace(recording, frame_numbers=first + np.arange(count), markers=resampled, rate_hz=rate_hz,
                               time_s=recording.time_s[0] + np.arange(count) / rate_hz, header=header)


def resample_labels(labels: list[LabelSegment], from_rate_hz: float, to_rate_hz: float) -> list[LabelSegment]:
    """The labels' frame numbers at another rate (``resample_recording``'s numbering).

    >>> resample_labels([LabelSegment(690, 734, "reach")], 60.0, 250.0)
    [LabelSegment(start_frame=2875, end_frame=3058, label='reach')]
    """
    scale = to_rate_hz / from_rate_hz
    return [LabelSegment(int(round(s.start_frame * scale)), int(round(s.end_frame * scale)), s.label) for s in labels]
