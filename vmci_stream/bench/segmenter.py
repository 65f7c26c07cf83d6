"""Per-sample time and state memory of the online segmenter (``vmci bench``)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np

from vmci_stream.bench.forecast import time_forecasts
from vmci_stream.bench.labelling import time_labelling
from vmci_stream.io.qtm_tsv import HAND_MARKER, read_tsv
from vmci_stream.params import SegmenterParams
from vmci_stream.sim.simulate import SimulationParams, iter_demonstration_chunks
from vmci_stream.stream.pipeline import StreamSegmenter


def time_stream(
    name: str,
    frames: Iterable[tuple[float, np.ndarray]],
    params: SegmenterParams,
    source_rate_hz: float,
    memory_after_s: float = 60.0,
    progress: Callable[[str, float], None] | None = None,
) -> dict:
    """Push frames one at a time through a :class:`StreamSegmenter`; time each push."""
    segmenter = StreamSegmenter(params, source_rate_hz=source_rate_hz)
    durations: list[float] = []
    state_start: int | None = None
    first_time: float | None = None
    change_points = 0
    clock = time.perf_counter
    for frame_time, position in frames:
        if first_time is None:
            first_time = frame_time
        started = clock()
        change_points += len(segmenter.push(frame_time, position))
        durations.append(clock() - started)
        if state_start is None and frame_time - first_time >= memory_after_s:
            state_start = segmenter.state_bytes
        if progress is not None and len(durations) % 20000 == 0:
            progress(name, frame_time - first_time)
    state_end = segmenter.state_bytes
    change_points += len(segmenter.finish())
    us = np.array(durations) * 1e6
    return {
        "name": name,
        "rate_hz": params.rate_hz,
        "source_rate_hz": source_rate_hz,
        "samples": int(us.size),
        "stream_s": float(frame_time - first_time) if first_time is not None else 0.0,
        "per_sample_us": {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)),
                          "max": float(us.max())},
        "samples_per_s": float(us.size / (us.sum() / 1e6)),
        "change_points": change_points,
        "alive_particles_end": segmenter.alive_particles,
        "state_bytes_start": state_start if state_start is not None else state_end,
        "state_bytes_end": state_end,
    }


def _demo_frames(paths: list[Path], step: int) -> Iterator[tuple[float, np.ndarray]]:
    """The demonstrations back to back as one stream (each demo shifted to follow the previous)."""
    offset = 0.0
    for path in paths:
        recording = read_tsv(path)
        times = recording.time_s[::step]
        hand = recording.marker(HAND_MARKER)[::step]
        shift = offset - times[0]
        for t, p in zip(times, hand):
            yield float(t + shift), p
        offset = float(times[-1] + shift) + (times[1] - times[0])


def _simulated_frames(hours: float, rate_hz: float, seed: int) -> Iterator[tuple[float, np.ndarray]]:
    params = SimulationParams(rate_hz=rate_hz, duration_s=hours * 3600.0)
    for times, hand, _ in iter_demonstration_chunks(params, seed, chunk_s=600.0):
        for t, p in zip(times, hand):
            yield float(t), p


def run_engine_bench(
    dataset: Path,
    hours: float = 1.0,
    progress: Callable[[str, float], None] | None = None,
) -> dict:
    """The three runs of ``vmci bench``: shared demos at 20 Hz, the same at 60 Hz, a simulated hour at 20 Hz;
    what naming the segments adds to each event (``labelling``) and forecasting their ends to each step
    (``forecast``).

    No ratio to the published implementation: its only timings here are stored wall times from another day and
    machine, and a speed ratio holds only between two codes timed side by side in one run."""
    paths = sorted(dataset.glob("*.tsv"))
    runs = []
    if paths:
        runs.append(time_stream("shared demos, 20 Hz", _demo_frames(paths, 3), SegmenterParams(rate_hz=20.0), 20.0,
                                progress=progress))
        runs.append(time_stream("shared demos, 60 Hz (no downsampling)", _demo_frames(paths, 1),
                                SegmenterParams(rate_hz=60.0), 60.0, progress=progress))
    runs.append(time_stream(f"simulated {hours:g} h, 20 Hz", _simulated_frames(hours, 20.0, seed=0),
                            SegmenterParams(rate_hz=20.0), 20.0, progress=progress))
    result: dict = {"runs": runs}
    if paths:
        result["labelling"] = time_labelling(dataset)
        result["forecast"] = time_forecasts(dataset)
    return result
