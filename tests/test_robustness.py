"""Numerical robustness: scales, constant signals, long idle, segments at L_max; never NaN."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration
from vmci_stream.stream.pipeline import SegmenterParams, StreamSegmenter, segment


def _run(times: np.ndarray, hand: np.ndarray, params: SegmenterParams, rate: float):
    segmenter = StreamSegmenter(params, source_rate_hz=rate)
    events = [cp for t, p in zip(times, hand) for cp in segmenter.push(float(t), p)]
    return events + segmenter.finish(), segmenter


def _assert_sane(events) -> None:
    finals = [cp.sample_index for cp in events if cp.status == "final"]
    assert finals == sorted(set(finals))
    for cp in events:
        assert math.isfinite(cp.time_s) and math.isfinite(cp.posterior) and 0.0 <= cp.posterior <= 1.0 + 1e-12
        assert cp.segment_start_index < cp.sample_index


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e3, 1e6])
def test_coordinate_scales_give_finite_results(scale):
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=20, reaches=8), seed=11)
    hand = recording.marker(HAND_MARKER) * scale
    events, _ = _run(recording.time_s, hand, SegmenterParams(), 20)
    _assert_sane(events)


def test_millimetres_and_micrometres_segment_alike():
    """The warm-up normalisation is scale-free above the speed floor: mm and um data give the same boundaries."""
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=20, reaches=8), seed=12)
    hand = recording.marker(HAND_MARKER)
    params = SegmenterParams(priors="warmup", warmup_s=2.0, min_step_mm_s=1e-9)
    mm = segment(recording.time_s, hand, params, source_rate_hz=20).change_points
    um = segment(recording.time_s, hand * 1000, params, source_rate_hz=20).change_points
    assert mm == um and len(mm) > 4


def test_constant_signal():
    times = np.arange(2000) / 20
    hand = np.tile([400.0, 250.0, -300.0], (2000, 1))
    events, segmenter = _run(times, hand, SegmenterParams(max_segment_s=5.0), 20)
    _assert_sane(events)
    # Nothing but L_max-long idle segments (forced, or decided at the lag just before L_max forces them).
    finals = [cp.sample_index for cp in events if cp.status == "final"]
    lengths = np.diff([0, *finals])
    longest = SegmenterParams(max_segment_s=5.0).max_segment_samples
    assert len(finals) > 10 and all(longest - 6 <= length <= longest for length in lengths), lengths
    assert segmenter.alive_particles == 0  # finished


def test_long_idle_then_movement():
    recording, labels = simulate_demonstration(SimulationParams(rate_hz=20, reaches=6), seed=13)
    idle = 20 * 60 * 10  # ten minutes of a resting hand first
    rng = np.random.default_rng(1)
    rest = recording.marker(HAND_MARKER)[0] + rng.normal(0, 0.3, (idle, 3))
    hand = np.vstack([rest, recording.marker(HAND_MARKER)])
    times = np.arange(len(hand)) / 20
    events, _ = _run(times, hand, SegmenterParams(), 20)
    _assert_sane(events)
    moving = [cp for cp in events if cp.status == "final" and cp.sample_index > idle]
    assert len(moving) >= 4


def test_segments_at_maximum_length():
    """Reaches slower than L_max are cut at L_max and flagged, never lost or NaN."""
    params = SegmenterParams(max_segment_s=1.0)
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=20, reaches=4, reach_duration_s=(2.5, 3.0)), seed=14)
    events, _ = _run(recording.time_s, recording.marker(HAND_MARKER), params, 20)
    _assert_sane(events)
    finals = [cp for cp in events if cp.status == "final"]
    lengths = [cp.sample_index - cp.segment_start_index for cp in finals]
    # Reported boundaries may each move by the refinement window; the inferred ones never exceed L_max.
    refine = round(params.boundary_refine_s * params.rate_hz)
    assert max(lengths) <= params.max_segment_samples + 2 * refine
