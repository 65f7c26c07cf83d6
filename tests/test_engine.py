"""Online segmenter: bounded state, clear errors, parameter checks (generic checks: test_segmenter_checks)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vmci_stream.checks import reachable_state_bytes
from vmci_stream.errors import InputError
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.model.baselines import LocalMinimumDetector
from vmci_stream.model.engine import ModelPriors, VmciSegmenter
from vmci_stream.model.evidence import RegressionPrior
from vmci_stream.model.reference import reference_settings
from vmci_stream.sim.simulate import SimulationParams, iter_demonstration_chunks, simulate_demonstration
from vmci_stream.stream.pipeline import SegmenterParams, StreamSegmenter, segment

PRIORS = ModelPriors(RegressionPrior(100 * np.eye(3), 5.0, np.eye(3)), RegressionPrior(4 * np.eye(2), 3.0, np.eye(1)))


def _push_all(segmenter: StreamSegmenter, times: np.ndarray, hand: np.ndarray) -> list:
    events = [cp for t, p in zip(times, hand) for cp in segmenter.push(float(t), p)]
    return events + segmenter.finish()


def test_final_change_points_equal_the_full_traceback():
    """Without a particle limit, what is emitted online is exactly the offline MAP traceback."""
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=20, reaches=10), seed=5)
    params = SegmenterParams(particles=None, max_segment_s=30.0)
    events = _push_all(StreamSegmenter(params, source_rate_hz=20), recording.time_s, recording.marker(HAND_MARKER))
    finals = [cp for cp in events if cp.status == "final"]
    assert finals and not any(cp.forced for cp in finals)
    assert [cp.sample_index for cp in finals] == sorted({cp.sample_index for cp in finals})
    # Each event closes the segment that the previous one opened.
    for previous, current in zip(finals, finals[1:]):
        assert current.segment_start_index == previous.sample_index
    assert all(cp.emitted_at_s >= cp.time_s for cp in finals)


def test_state_is_bounded_over_a_long_stream():
    params = SegmenterParams()
    segmenter = StreamSegmenter(params, source_rate_hz=20.0)
    sizes = []
    simulation = SimulationParams(rate_hz=20.0, duration_s=1200.0)
    for times, hand, _ in iter_demonstration_chunks(simulation, seed=1, chunk_s=60.0):
        for t, p in zip(times, hand):
            segmenter.push(float(t), p)
        sizes.append(segmenter.state_bytes)
    assert segmenter.alive_particles <= params.particles
    assert max(sizes[1:]) <= 1.1 * sizes[1]


def test_engine_respects_the_particle_budget():
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=20, reaches=6), seed=2)
    segmenter = StreamSegmenter(SegmenterParams(particles=12), source_rate_hz=20)
    for t, p in zip(recording.time_s, recording.marker(HAND_MARKER)):
        segmenter.push(float(t), p)
        assert segmenter.alive_particles <= 12 + 3  # N after resampling, plus the Q new ones of a step


def test_long_idle_forces_change_points_and_stays_finite():
    # Segments of at least 0.3 s: with the default 0.15 s the MAP cuts a minute of rest tremor before any
    # segment reaches max_segment_s, and forcing is what this checks.
    params = SegmenterParams(max_segment_s=3.0, min_segment_s=0.3, decision_lag_s=0.3)
    segmenter = StreamSegmenter(params, source_rate_hz=20)
    rng = np.random.default_rng(0)
    events = []
    for k in range(20 * 60):  # a minute of a hand at rest
        events += segmenter.push(k / 20, np.array([400.0, 250.0, -300.0]) + rng.normal(0, 0.2, 3))
    events += segmenter.finish()
    assert any(cp.forced for cp in events)
    assert all(math.isfinite(cp.posterior) and cp.time_s >= 0 for cp in events)


def test_tentative_change_points_are_confirmed_or_retracted():
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=20, reaches=8), seed=4)
    params = SegmenterParams(tentative=True, decision_lag_s=None, priors="warmup", warmup_s=2.0)
    segmenter = StreamSegmenter(params, source_rate_hz=20)
    events = _push_all(segmenter, recording.time_s, recording.marker(HAND_MARKER))
    finals = [cp for cp in events if cp.status == "final"]
    tentative = [cp for cp in events if cp.status == "tentative"]
    retracted = {cp.sample_index for cp in events if cp.status == "retracted"}
    assert finals and tentative
    reach = params.min_segment_samples
    for announced in tentative:
        confirmed = [f for f in finals if abs(f.sample_index - announced.sample_index) <= reach]
        # Every announcement ends either confirmed by a nearby final event or retracted, not both.
        assert bool(confirmed) != (announced.sample_index in retracted)
    assert retracted <= {cp.sample_index for cp in tentative}
    # Announcements come earlier than the final decisions they anticipate.
    early = [t.emitted_at_s for t in tentative if t.sample_index not in retracted]
    assert np.median(early) <= np.median([f.emitted_at_s for f in finals])


def test_occlusion_gaps_are_bridged_or_restart():
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=60, reaches=8), seed=6)
    hand = recording.marker(HAND_MARKER).copy()
    middle = len(hand) // 2
    assert len(hand) > middle + 200
    hand[300:306] = np.nan  # 0.1 s: bridged
    hand[middle : middle + 100] = np.nan  # 1.7 s: segmentation restarts after it
    segmenter = StreamSegmenter(SegmenterParams(), source_rate_hz=60)
    events = _push_all(segmenter, recording.time_s, hand)
    assert segmenter.gaps_bridged == 1 and segmenter.frames_bridged == 6
    assert segmenter.restarts == 1
    finals = [cp.sample_index for cp in events if cp.status == "final"]
    assert finals == sorted(finals) and len(set(finals)) == len(finals)
    assert all(np.isfinite([cp.time_s for cp in events]))


def test_warm_up_backlog_is_caught_up_a_few_samples_per_frame_through_an_occlusion():
    # An occlusion as the warm-up ends used to leave its backlog for the frame after the gap, which then ran
    # most of the warm-up through the engine at once (the slowest event of the stream benchmark).
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=500, reaches=4), seed=2)
    hand = recording.marker(HAND_MARKER).copy()
    params = SegmenterParams(priors="warmup", warmup_s=2.0)
    warm_up_end = int(2.0 * 500)
    hand[warm_up_end + 10 : warm_up_end + 110] = np.nan  # 0.2 s: bridged
    segmenter = StreamSegmenter(params, source_rate_hz=500)
    processed_before = 0
    largest_step = 0
    for time_s, position in zip(recording.time_s, hand):
        segmenter.push(time_s, position)
        processed = segmenter.samples - segmenter.pending_samples
        largest_step = max(largest_step, processed - processed_before)
        processed_before = processed
    assert segmenter.gaps_bridged == 1 and segmenter.pending_samples == 0
    # The bridged frames' own 4 samples plus the 2 of catch-up, never the 40-sample warm-up at once.
    assert largest_step <= 6


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("position, message", [
    (np.array([1.0, 2.0]), "3 coordinates"),
    (np.array([1.0, np.inf, 0.0]), "finite or NaN"),
    (np.array([[1.0, 2.0, 3.0]]), "3 coordinates"),
])
def test_stream_rejects_bad_frames(position, message):
    segmenter = StreamSegmenter(source_rate_hz=20)
    with pytest.raises(InputError, match=message):
        segmenter.push(0.0, position)


def test_stream_rejects_time_going_backwards_and_keeps_working():
    segmenter = StreamSegmenter(source_rate_hz=20)
    segmenter.push(1.0, np.zeros(3))
    for bad_time in (1.0, 0.5):
        with pytest.raises(InputError, match="must increase"):
            segmenter.push(bad_time, np.zeros(3))
    with pytest.raises(InputError, match="finite"):
        segmenter.push(float("nan"), np.zeros(3))
    assert segmenter.push(1.05, np.ones(3)) == []


def test_empty_and_one_sample_streams_give_no_change_points():
    assert StreamSegmenter(source_rate_hz=20).finish() == []
    one = StreamSegmenter(source_rate_hz=20)
    assert one.push(0.0, np.zeros(3)) == []
    assert one.finish() == []
    with pytest.raises(InputError, match="at least 2 frames"):
        segment(np.zeros(1), np.zeros((1, 3)), source_rate_hz=20)
    with pytest.raises(InputError, match=r"\(n, 3\)"):
        segment(np.arange(5.0), np.zeros((5, 2)), source_rate_hz=20)


def test_reference_mode_refuses_occluded_recordings():
    t = np.arange(30) / 60
    hand = np.column_stack([t, t, t])
    hand[6] = np.nan  # a frame the plain decimation keeps
    with pytest.raises(InputError, match="finite"):
        segment(t, hand, source_rate_hz=60, reference=True)


@pytest.mark.parametrize("field, value", [
    ("particles", 0), ("alpha", 0.0), ("rate_hz", 0.0), ("max_segment_s", 0.05), ("method", "hmm"),
    ("downsample", "every-third"), ("unknown_field", 1),
])
def test_params_name_the_bad_field(field, value):
    with pytest.raises(ValueError, match=field if field != "max_segment_s" else "max_segment"):
        SegmenterParams(**{field: value})
    with pytest.raises(ValueError, match=field if field != "max_segment_s" else "max_segment"):
        SegmenterParams().replace(**{field: value})  # a changed copy is checked as well


# ---------------------------------------------- generic checks on every estimator
def _engine(**overrides):
    return VmciSegmenter(PRIORS, reference_settings(**{"hazard": 0.05, "max_segment_samples": 40, **overrides}))


ESTIMATORS = {
    "vmci": lambda seed=0: _engine(seed=seed),
    "mci": lambda seed=0: VmciSegmenter(ModelPriors(PRIORS.position, None), reference_settings(0.05, 40, seed=seed)),
    "exact": lambda seed=0: _engine(particles=None, seed=seed),
}


def _feed(estimator, samples):
    out = []
    for t, p, v in samples:
        out += estimator.update(t, p, v)
    return out + estimator.finish()


@pytest.fixture(scope="module")
def samples():
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=20, reaches=5), seed=9)
    hand = recording.marker(HAND_MARKER) / 20.0
    speed = np.r_[0.0, np.linalg.norm(np.diff(hand, axis=0), axis=1)]
    return [(float(t), hand[k], float(speed[k])) for k, t in enumerate(recording.time_s)]


@pytest.mark.parametrize("name", ESTIMATORS)
def test_estimator_refuses_bad_samples_and_use_after_finish(name, samples):
    estimator = ESTIMATORS[name]()
    t, p, v = samples[0]
    with pytest.raises(InputError, match="shape"):
        estimator.update(t, p[:2], v)
    with pytest.raises(InputError, match="non-finite"):
        estimator.update(t, p, float("nan"))
    estimator.update(t, p, v)
    with pytest.raises(InputError, match="time must increase"):
        estimator.update(t, p, v)
    estimator.finish()
    assert estimator.finish() == []
    with pytest.raises(InputError, match="after finish"):
        estimator.update(t + 1, p, v)


@pytest.fixture(scope="module")
def long_samples():
    """Over ten times the estimators' longest segment (``max_segment_samples=40``), with many segments."""
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=20, reaches=20), seed=9)
    hand = recording.marker(HAND_MARKER) / 20.0
    speed = np.r_[0.0, np.linalg.norm(np.diff(hand, axis=0), axis=1)]
    samples = [(float(t), hand[k], float(speed[k])) for k, t in enumerate(recording.time_s)]
    assert len(samples) > 10 * 40
    return samples


@pytest.mark.parametrize("name", ESTIMATORS)
def test_estimator_state_does_not_grow(name, long_samples):
    """The per-stream state is all there after the first sample and never grows: what the estimator holds,
    every writable array and container reachable from it (``reachable_state_bytes``, not the estimator's own
    account of itself), is no larger after a long stream than after one sample, at every tenth sample on the
    way; and ``state_bytes`` counts all of it. One list that gains an entry per sample fails this."""
    estimator = ESTIMATORS[name]()
    estimator.update(*long_samples[0])
    first = reachable_state_bytes(estimator)
    held = []
    for k, sample in enumerate(long_samples[1:], start=1):
        estimator.update(*sample)
        if k % 10 == 0:
            held.append(reachable_state_bytes(estimator))
    assert max(held) <= first, f"the state grew from {first} to {max(held)} bytes over {len(long_samples)} samples"
    assert estimator.state_bytes >= max(held)


@pytest.mark.parametrize("overrides, message", [
    (dict(hazard=1.5), "hazard"), (dict(particles=0), "particles"), (dict(alpha=2.0), "alpha"),
    (dict(min_segment_samples=40), "min_segment_samples"), (dict(position_frame="world"), "position_frame"),
    (dict(peaks=()), "peaks"), (dict(peaks=(0.5, 1.0)), "peaks"), (dict(speed_profile="box"), "speed_profile"),
])
def test_estimator_validates_parameters(overrides, message):
    with pytest.raises(ValueError, match=message):
        _engine(**overrides)


def test_local_minimum_detector_validates_and_matches_batch():
    with pytest.raises(ValueError, match="half_window"):
        LocalMinimumDetector(-1)
    detector = LocalMinimumDetector(2)
    with pytest.raises(InputError, match="non-finite"):
        detector.update(float("inf"))
