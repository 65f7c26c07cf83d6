"""The reference mode reproduces the published implementation's exact MAP (filter off)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vmci_stream.io.qtm_tsv import read_tsv
from vmci_stream.model.engine import VmciSegmenter
from vmci_stream.model.reference import reference_inputs, reference_settings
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
