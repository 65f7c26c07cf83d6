"""QTM TSV and label readers: real files round-trip, malformed ones get errors naming file and line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vmci_stream.errors import FileFormatError
from vmci_stream.io.labels import read_labels
from vmci_stream.io.qtm_tsv import read_tsv, write_tsv


def test_reads_a_real_export(dataset_dir):
    recording = read_tsv(dataset_dir / "subject1_run1.tsv")
    assert recording.rate_hz == 60.0
    assert recording.frame_numbers[0] == 690 and len(recording.time_s) == 738
    assert recording.marker("Hand top").shape == (738, 3)
    assert recording.marker("Hand top")[0].tolist() == [373.477, 249.861, -421.439]
    with pytest.raises(KeyError, match="Hand top"):
        recording.marker("Hand bottom")


def test_null_is_nan_and_round_trip(tmp_path, dataset_dir):
    recording = read_tsv(dataset_dir / "subject2_run1.tsv")
    recording.markers["Hand top"][3] = np.nan
    path = tmp_path / "copy.tsv"
    write_tsv(path, recording)
    assert "null" in path.read_text()
    again = read_tsv(path)
    assert np.isnan(again.marker("Hand top")[3]).all()
    assert np.allclose(again.marker("Elbow"), recording.marker("Elbow"), atol=5e-4, equal_nan=True)


def _lines(dataset_dir) -> list[str]:
    return (dataset_dir / "subject2_run1.tsv").read_text().splitlines()[:20]


@pytest.mark.parametrize("mutate, line, problem", [
    (lambda ls: ls[:5], None, "header lines"),
    (lambda ls: ls[:3] + ["frequency\t60"] + ls[4:], 4, "KEY"),
    (lambda ls: ls[:12] + [ls[12].replace("\t", "\tx", 1)] + ls[13:], 13, "not a number"),
    (lambda ls: ls[:13] + ["\t".join(ls[13].split("\t")[:-3])] + ls[14:], 14, "tab-separated values"),
    (lambda ls: ls[:10] + [ls[10].replace("Hand top X", "Hand X")] + ls[11:], 11, "column header"),
    (lambda ls: ls[:14] + [ls[12]] + ls[15:], 15, "Time does not increase"),
])
def test_malformed_tsv_names_file_and_line(tmp_path, dataset_dir, mutate, line, problem):
    path = tmp_path / "bad.tsv"
    path.write_text("\n".join(mutate(_lines(dataset_dir))) + "\n")
    with pytest.raises(FileFormatError, match=problem) as info:
        read_tsv(path)
    assert "bad.tsv" in str(info.value)
    assert info.value.line == line


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(FileFormatError, match="cannot read"):
        read_tsv(tmp_path / "nope.tsv")


@pytest.mark.parametrize("payload, problem", [
    ("{", "invalid JSON"),
    ('{"a": 1}', "JSON list"),
    ('[{"start index": 1, "label": "x"}]', "lacks"),
    ('[{"start index": 5, "end index": 2, "label": "x"}]', "before start"),
    ('[{"start index": 1.5, "end index": 2, "label": "x"}]', "integers"),
])
def test_malformed_labels(tmp_path, payload, problem):
    path = tmp_path / "demo_manually_segmented.json"
    path.write_text(payload)
    with pytest.raises(FileFormatError, match=problem) as info:
        read_labels(path)
    assert "demo_manually_segmented.json" in str(info.value)


def test_reads_real_labels(dataset_dir):
    labels = read_labels(dataset_dir / "subject1_run1_manually_segmented.json")
    assert labels[0].start_frame == 690 and labels[0].label == "approach_forward_part"
    assert json.loads((dataset_dir / "subject1_run1_manually_segmented.json").read_text())[0]["end index"] == labels[0].end_frame
