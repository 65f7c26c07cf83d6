"""The recipe of the embedded default recording (``vmci_stream/io/recordings/default.mcap``): what ``vmci demo`` replays.

A labelled demonstration from the project's simulator at the rig's full
500 Hz, 75 s long, with occlusion gaps, coordinates rounded to 0.001 mm as
QTM exports them (which also lets zstd shrink the file to about a megabyte).
``python -m vmci_stream.sim.default_recording`` rewrites it; a test fails when
the file and this recipe disagree.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from vmci_stream.io.labels import LabelSegment
from vmci_stream.io.qtm_tsv import QtmRecording
from vmci_stream.io.recording.reader import DEFAULT_RECORDING
from vmci_stream.io.recording.writer import write_demonstration
from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration

RIG = "rig1"
DEMO = "simulated_500hz"
SEED = 20240
SIMULATION = SimulationParams(rate_hz=500.0, duration_s=75.0, occlusion_prob=0.15)


def default_demonstration() -> tuple[QtmRecording, list[LabelSegment]]:
    recording, labels = simulate_demonstration(SIMULATION, SEED)
    markers = {name: np.round(values, 3) for name, values in recording.markers.items()}
    return dataclasses.replace(recording, markers=markers), labels


def write_default_recording(path: Path = DEFAULT_RECORDING) -> int:
    recording, labels = default_demonstration()
    return write_demonstration(path, recording, labels, rig=RIG, demo=DEMO)


if __name__ == "__main__":
    frames = write_default_recording()
    print(f"{DEFAULT_RECORDING}: {frames} frames, {DEFAULT_RECORDING.stat().st_size / 1e6:.2f} MB")
