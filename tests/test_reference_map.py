"""The exact MAP (filter off): the reference mode against the published implementation, the engine against the
plain recursion of tests/viterbi_reference.py."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest

from viterbi_reference import MapStep, traceback, viterbi_map
from vmci_stream.events import ChangePoint
from vmci_stream.io.qtm_tsv import HAND_MARKER, read_tsv
from vmci_stream.model.engine import VmciSegmenter
from vmci_stream.model.evidence import speed_basis_table
from vmci_stream.model.reference import ReferenceInputs, reference_inputs, reference_settings
from vmci_stream.params import DEFAULT_ENGINE, PAPER_PEAKS
from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration
from vmci_stream.stream.pipeline import SegmenterParams, segment


@pytest.fixture(scope="module")
def unfiltered(reference_dir):
    return json.loads((reference_dir / "reference_unfiltered_map.json").read_text())["demos"]


def test_exact_map_change_points_on_all_demos(unfiltered, dataset_dir):
    for demo in unfiltered:
        recording = read_tsv(dataset_dir / f"{demo['name']}.tsv")
        result = segment(recording.time_s, recording.marker("Hand top"), SegmenterParams(particles=None),
                         source_rate_hz=recording.rate_hz, reference=True)
        assert result.change_points == demo["cps"], demo["name"]


def test_reference_inputs_are_bit_identical(reference_dir, dataset_dir):
    cases = json.loads((reference_dir / "evidence_cases.json").read_text())["demos"]
    for name, data in cases.items():
        recording = read_tsv(dataset_dir / f"{name}.tsv")
        inputs = reference_inputs(recording.time_s[::3], recording.marker("Hand top")[::3])
        assert np.array_equal(inputs.position, np.array(data["inputs"]["position"]))
        assert np.array_equal(inputs.speed_scaled, np.array(data["inputs"]["speed_scaled"]))
        gamma = np.array(data["hyperparameters"]["position"]["gamma"])
        assert np.allclose(inputs.priors.position.S, gamma, rtol=1e-14, atol=0)


def test_log_map_trace_and_argmax(unfiltered, dataset_dir):
    for demo in unfiltered:
        recording = read_tsv(dataset_dir / f"{demo['name']}.tsv")
        inputs = reference_inputs(recording.time_s[::3], recording.marker("Hand top")[::3])
        T = inputs.time_s.size
        engine = VmciSegmenter(inputs.priors, reference_settings(inputs.hazard, T, particles=None))
        for k in range(T - 1):
            engine.update(inputs.time_s[k], inputs.position[k], inputs.speed_scaled[k])
            log_map, j, q = engine.map_trace()
            assert abs(log_map - demo["log_map"][k + 1]) < 1e-5, (demo["name"], k)
            assert (j, q) == (demo["argmax_j"][k + 1], demo["argmax_q"][k + 1]), (demo["name"], k)


# ------------------------------------------------ the engine against the plain recursion
CONFIGURATIONS = {
    # The paper's model (the reference mode): RBF bells, AR(1) in the given coordinates, segments of any length.
    "paper": dict(speed=True, speed_profile="rbf", position_frame="origin", min_segment_samples=1, hazard=None),
    # The product's model (SegmenterParams' defaults at 20 Hz): minimum-jerk bells, goal-centred AR(1),
    # segments of at least 0.15 s with a 2 s mean.
    "product": dict(speed=True, speed_profile="minimum_jerk", position_frame="goal",
                    min_segment_samples=DEFAULT_ENGINE.min_segment_samples, hazard=DEFAULT_ENGINE.hazard),
    "product, MCI": dict(speed=False, speed_profile="minimum_jerk", position_frame="goal",
                         min_segment_samples=DEFAULT_ENGINE.min_segment_samples, hazard=DEFAULT_ENGINE.hazard),
}


@functools.cache
def _plain_map(dataset_dir: Path, source: str, configuration: str) -> tuple[ReferenceInputs, float, list[MapStep]]:
    """The whole-recording inputs of a shared demo or a simulated one, the hazard, and the plain recursion's steps."""
    settings = CONFIGURATIONS[configuration]
    if source == "demo":
        recording = read_tsv(dataset_dir / "subject2_run1.tsv")
        time_s, hand = recording.time_s[::3], recording.marker(HAND_MARKER)[::3]
    else:
        recording, _ = simulate_demonstration(SimulationParams(rate_hz=20, reaches=4), seed=3)
        time_s, hand = recording.time_s, recording.marker(HAND_MARKER)
    inputs = reference_inputs(time_s, hand, with_speed=settings["speed"])
    hazard = settings["hazard"] or inputs.hazard
    T = time_s.size
    steps = viterbi_map(inputs.priors, speed_basis_table(T + 1, PAPER_PEAKS, settings["speed_profile"]),
                        inputs.position, inputs.speed_scaled, hazard=hazard,
                        min_length=settings["min_segment_samples"], max_length=T + 1,
                        goal_frame=settings["position_frame"] == "goal")
    return inputs, hazard, steps


def _merge_length_one_segments(change_points: list[int]) -> list[int]:
    """The published read-out: a change point one sample after the last one kept replaces it."""
    kept = change_points[:1]
    for c in change_points[1:]:
        if kept[-1] == c - 1:
            kept[-1] = c
        else:
            kept.append(c)
    return kept


def test_the_plain_recursion_reproduces_the_published_exact_map(unfiltered: list[dict], dataset_dir: Path) -> None:
    """The plain recursion itself, in the paper's configuration, against the published implementation's trace."""
    _, _, steps = _plain_map(dataset_dir, "demo", "paper")
    demo = next(demo for demo in unfiltered if demo["name"] == "subject2_run1")
    T = demo["T"]
    # The published implementation leaves out the last sample: its trace is the first T steps.
    for t, step in enumerate(steps[:T]):
        # 1e-6 absolute: the tolerance of the ill-conditioned position evidence.
        assert abs(step.log_map - demo["log_map"][t]) < 1e-6, t
        if t:
            assert (step.start, step.model + 1) == (demo["argmax_j"][t], demo["argmax_q"][t]), t


@pytest.mark.parametrize("source, configuration", [
    ("demo", "paper"), ("demo", "product"), ("simulated", "product"), ("simulated", "product, MCI"),
])
def test_the_exact_engine_is_the_plain_recursion_step_by_step(dataset_dir: Path, source: str,
                                                              configuration: str) -> None:
    """The engine's exact mode keeps every hypothesis: no filter (``particles=None``), decisions when every
    hypothesis agrees (``decision_lag=None``, which drops none), and no segment-length limit within the stream
    (past ``max_segment_samples`` without a decision one is forced, and the hypotheses are conditioned on it).
    Then every step's ``log P^MAP`` and maximiser, and the change points, are those of the plain recursion."""
    inputs, hazard, steps = _plain_map(dataset_dir, source, configuration)
    settings = CONFIGURATIONS[configuration]
    T = inputs.time_s.size
    engine = VmciSegmenter(inputs.priors, reference_settings(
        hazard, T + 1, particles=None, min_segment_samples=settings["min_segment_samples"],
        speed_profile=settings["speed_profile"], position_frame=settings["position_frame"]))
    events: list[ChangePoint] = []
    for k in range(T):
        events += engine.update(inputs.time_s[k], inputs.position[k], inputs.speed_scaled[k])
        log_map, j, q = engine.map_trace()
        expected = steps[k + 1]
        assert (j, q - 1) == (expected.start, expected.model), k
        assert log_map == pytest.approx(expected.log_map, rel=1e-9, abs=1e-9), k
    events += engine.finish()
    assert all(cp.status == "final" and not cp.forced for cp in events)
    expected_change_points = [0, *traceback(steps), T]
    if settings["min_segment_samples"] == 1:
        expected_change_points = _merge_length_one_segments(expected_change_points)
    assert [engine.segmentation_start, *(cp.sample_index for cp in events), T] == expected_change_points
