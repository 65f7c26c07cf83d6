"""The generic checks of vmci_stream.checks on every segmenter, and the filter against the exact MAP."""

from __future__ import annotations

import numpy as np
import pytest

from vmci_stream.checks import check_segmenter, check_state_bytes_counts_everything, reachable_state_bytes
from vmci_stream.io.qtm_tsv import HAND_MARKER, read_tsv
from vmci_stream.model.baselines import LocalMinimumDetector
from vmci_stream.model.engine import ModelPriors, VmciSegmenter
from vmci_stream.model.evidence import RegressionPrior
from vmci_stream.model.reference import reference_settings
from vmci_stream.segmenters import run_online
from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration
from vmci_stream.stream.pipeline import SegmenterParams, StreamSegmenter, segment

PRIORS = ModelPriors(RegressionPrior(100 * np.eye(3), 5.0, np.eye(3)), RegressionPrior(4 * np.eye(2), 3.0, np.eye(1)))


@pytest.fixture(scope="module")
def demonstration():
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=20, reaches=6), seed=9)
    hand = recording.marker(HAND_MARKER)
    speed = np.r_[0.0, np.linalg.norm(np.diff(hand, axis=0), axis=1)] / 15.0
    return recording.time_s, hand, speed


def _engine_samples(demonstration):
    times, hand, speed = demonstration
    return [(float(t), hand[k] / 15.0, float(speed[k])) for k, t in enumerate(times)]


def _frames(demonstration):
    times, hand, _ = demonstration
    return [(float(t), hand[k]) for k, t in enumerate(times)]


SEGMENTERS = {
    "vmci, bounded lag": (lambda: VmciSegmenter(PRIORS, reference_settings(
        0.05, 40, min_segment_samples=6, decision_lag=6, decision_reach=3, refine_samples=3, seed=1)), _engine_samples),
    "vmci, agreement, tentative": (lambda: VmciSegmenter(PRIORS, reference_settings(
        0.05, 40, min_segment_samples=6, tentative=True, tentative_hold=2)), _engine_samples),
    "vmci, rest model": (lambda: VmciSegmenter(PRIORS, reference_settings(
        0.05, 40, min_segment_samples=6, decision_lag=6, rest_model=True)), _engine_samples),
    "mci": (lambda: VmciSegmenter(ModelPriors(PRIORS.position, None), reference_settings(0.05, 40)), _engine_samples),
    "locmin": (lambda: LocalMinimumDetector(2), lambda demo: [float(v) for v in demo[2]]),
    "stream": (lambda: StreamSegmenter(SegmenterParams(), source_rate_hz=20.0), _frames),
    "stream, keeping hand positions for naming": (
        lambda: StreamSegmenter(SegmenterParams(), source_rate_hz=20.0, keep_samples=50), _frames),
    "stream, warm-up, tentative": (
        lambda: StreamSegmenter(SegmenterParams(priors="warmup", warmup_s=2.0, decision_lag_s=None, tentative=True),
                                source_rate_hz=20.0), _frames),
}


@pytest.mark.parametrize("name", SEGMENTERS)
def test_generic_checks(name, demonstration):
    make, samples_of = SEGMENTERS[name]
    samples = samples_of(demonstration)
    assert run_online(make(), samples), "the checks need a stream with events"
    check_segmenter(make, samples)


def test_state_bytes_check_catches_an_uncounted_list():
    segmenter = VmciSegmenter(PRIORS, reference_settings(0.05, 40, tentative=True))
    check_state_bytes_counts_everything(segmenter)
    segmenter.forgotten = list(range(1000))
    assert reachable_state_bytes(segmenter) > segmenter.state_bytes
    with pytest.raises(AssertionError, match="state_bytes"):
        check_state_bytes_counts_everything(segmenter)


def test_reused_input_buffer_gives_the_same_change_points(demonstration):
    """update() used to keep the caller's array as the previous position."""
    samples = _engine_samples(demonstration)
    fresh = VmciSegmenter(PRIORS, reference_settings(0.05, 40))
    reused = VmciSegmenter(PRIORS, reference_settings(0.05, 40))
    buffer = np.empty(3)
    expected, got = [], []
    for t, position, speed in samples:
        expected += fresh.update(t, position.copy(), speed)
        buffer[:] = position
        got += reused.update(t, buffer, speed)
    assert got + reused.finish() == expected + fresh.finish()
    assert len(expected) >= 3


@pytest.mark.parametrize("demo", ["subject1_run1", "subject2_run4"])
def test_filter_keeps_the_exact_map_on_real_demonstrations(dataset_dir, demo):
    """With N = 100 hypotheses the online path gives the change points of the exact recursion
    (no particle limit), decided by the same rule at the same times."""
    recording = read_tsv(dataset_dir / f"{demo}.tsv")
    hand = recording.marker(HAND_MARKER)
    filtered = segment(recording.time_s, hand, SegmenterParams(), source_rate_hz=recording.rate_hz)
    exact = segment(recording.time_s, hand, SegmenterParams(particles=None), source_rate_hz=recording.rate_hz)
    def decided(result):
        return [(cp.sample_index, cp.emitted_at_s, cp.segment_start_index) for cp in result.events]

    assert decided(filtered) == decided(exact)
    assert len(filtered.change_points) > 6


def test_filter_keeps_the_exact_map_on_clean_reaches():
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=60, reaches=10, noise_mm=0.2), seed=3)
    hand = recording.marker(HAND_MARKER)
    filtered = segment(recording.time_s, hand, SegmenterParams(particles=30), source_rate_hz=60)
    exact = segment(recording.time_s, hand, SegmenterParams(particles=None), source_rate_hz=60)
    assert filtered.change_points == exact.change_points and len(exact.change_points) >= 10
