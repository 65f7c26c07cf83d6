"""Paper-protocol scoring, locMin reproduction, ``vmci evaluate`` and ``vmci bench`` end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vmci_services.cli import main as vmci
from vmci_stream.bench.segmenter import run_engine_bench
from vmci_stream.evaluation.demos import evaluate_demos
from vmci_stream.evaluation.report import EvaluationProtocol
from vmci_stream.evaluation.scoring import (
    after_boundary_s,
    f1_at_deadline,
    f1_at_delay,
    ground_truth_indices,
    inner,
    label_delays_s,
    score_detections,
)
from vmci_stream.io.labels import labels_path_for, read_labels
from vmci_stream.io.qtm_tsv import read_tsv
from vmci_stream.model.baselines import LocalMinimumDetector, local_minima
from vmci_stream.params import SegmenterParams


@pytest.fixture(scope="module")
def runs(reference_dir):
    return json.loads((reference_dir / "reference_runs.json").read_text())


def test_ground_truth_matches_the_protocol(runs, dataset_dir):
    for demo in runs["demos"]:
        recording = read_tsv(dataset_dir / f"{demo['name']}.tsv")
        labels = read_labels(labels_path_for(dataset_dir / f"{demo['name']}.tsv"))
        assert ground_truth_indices(labels, int(recording.frame_numbers[0]), 3) == demo["gt"]


def test_scoring_reproduces_every_reference_score(runs):
    for demo in runs["demos"]:
        for algorithm in ("vmci_seed0", "mci", "locmin"):
            expected = demo["scores"][algorithm]
            score = score_detections(expected["inner_detections"], expected["inner_gt"], tolerance=6)
            assert (score.tp, score.fp, score.fn) == (expected["TP"], expected["FP"], expected["FN"])
            assert score.f1 == pytest.approx(expected["F1"], abs=1e-11)
            assert set(score.matches) == {tuple(m) for m in expected["matches"]}


def test_scoring_edge_cases():
    assert score_detections([], [], 6).f1 == 0.0
    assert score_detections([5], [], 6).precision == 0.0
    nearest = score_detections([10, 12], [11], 6)
    assert nearest.tp == 1 and nearest.matches == ((10, 11),)  # tie on distance: first detection wins
    assert inner([0, 4, 9]) == [4]


def test_locmin_reproduces_the_reference_exactly(runs, dataset_dir):
    report = evaluate_demos(sorted(dataset_dir.glob("*.tsv")), "locmin")
    by_name = {demo["name"]: demo for demo in report["demos"]}
    for demo in runs["demos"]:
        mine = by_name[demo["name"]]
        assert mine["change_points"][1:-1] == [k for k in demo["locmin"] if 0 < k < demo["T"] - 1]
        ref = demo["scores"]["locmin"]
        assert (mine["tp"], mine["fp"], mine["fn"]) == (ref["TP"], ref["FP"], ref["FN"])
    summary = runs["summary"]["locmin"]
    assert report["mean"]["f1"] == pytest.approx(summary["mean_F1"], abs=1e-10)
    assert report["mean"]["precision"] == pytest.approx(summary["mean_P"], abs=1e-10)


def test_online_local_minimum_equals_batch():
    speed = np.abs(np.sin(np.linspace(0, 12, 300))) + 0.01 * np.cos(np.linspace(0, 40, 300))
    for half in (0, 1, 2, 4):
        detector = LocalMinimumDetector(half)
        online = [k for v in speed for k in detector.update(float(v))] + detector.finish()
        assert online == local_minima(speed, half)


def test_online_vmci_meets_the_accuracy_floor(dataset_dir):
    """Regression guard for the issue's acceptance (the figure itself comes from `vmci evaluate`)."""
    report = evaluate_demos(sorted(dataset_dir.glob("*.tsv")), "vmci", online=True)
    assert report["mean"]["f1"] >= 0.70
    assert report["detection_delay_s"]["median"] > 0


@pytest.mark.parametrize("method", ["vmci", "mci", "locmin"])
def test_f1_at_delay_keeps_only_what_was_decided_in_time(dataset_dir, method):
    demos = [dataset_dir / f"{name}.tsv" for name in ("subject1_run1", "subject2_run4", "subject1_run5")]
    report = evaluate_demos(demos, method, online=True)
    at_delay = report["f1_at_delay"]
    assert list(at_delay) == ["0.25", "0.5", "1", "2", "inf"]
    assert at_delay["inf"] == pytest.approx(report["mean"]["f1"])
    for demo in report["demos"]:
        decided = list(zip(inner(demo["change_points"]), demo["decision_delays_s"]))
        truth = inner(demo["ground_truth"])
        for key, deadline in (("0.25", 0.25), ("0.5", 0.5), ("1", 1.0), ("2", 2.0)):
            kept = [k for k, delay in decided if delay <= deadline]
            assert demo["f1_at_delay"][key] == score_detections(kept, truth, 6).f1
    if method == "locmin":  # locMin decides every minimum half its window (0.1 s) after it
        assert set(at_delay.values()) == {at_delay["inf"]}


def test_deadlines_from_the_label_count_the_lag_of_the_reported_boundary() -> None:
    """By hand: at 20 Hz a boundary labelled at sample 10 and reported at 12 (0.1 s late), decided 0.2 s after
    its report, is emitted 0.3 s after the label: it counts from the 0.3 s deadline on, though measured from
    its own reported boundary it was in by 0.25 s. One matching no label (at 40) is judged by its own delay."""
    decisions = [(12, 0.2), (40, 0.1)]
    assert after_boundary_s(decisions, [10], tolerance=6, rate_hz=20.0) == [
        (12, pytest.approx(0.3), True), (40, 0.1, False)]
    at_label = f1_at_deadline(decisions, [10], tolerance=6, rate_hz=20.0)
    # The false positive at 40 counts from 0.1 s on: precision 1/2 once the true one is in.
    assert at_label["0.25"] == score_detections([40], [10], 6).f1 == 0.0
    assert at_label["0.3"] == at_label["inf"] == score_detections([12, 40], [10], 6).f1 == pytest.approx(2 / 3)
    assert f1_at_delay(decisions, [10], tolerance=6)["0.25"] == pytest.approx(2 / 3)  # the old measure: in time
    assert label_delays_s(decisions, [10], tolerance=6, rate_hz=20.0) == [pytest.approx(0.3)]


@pytest.mark.parametrize("method", ["vmci", "locmin"])
def test_f1_at_deadline_keeps_only_what_was_emitted_in_time_after_its_label(dataset_dir, method):
    demos = [dataset_dir / f"{name}.tsv" for name in ("subject1_run1", "subject2_run4")]
    report = evaluate_demos(demos, method, online=True)
    for demo in report["demos"]:
        decided = list(zip(inner(demo["change_points"]), demo["decision_delays_s"]))
        truth = inner(demo["ground_truth"])
        matched = dict(demo["matches"])
        for key, deadline in (("0.1", 0.1), ("0.25", 0.25), ("0.5", 0.5)):
            kept = [k for k, delay in decided if (k - matched.get(k, k)) / 20.0 + delay <= deadline + 1e-9]
            assert demo["f1_at_deadline"][key] == score_detections(kept, truth, 6).f1
        assert demo["f1_at_deadline"]["inf"] == demo["f1"]
        assert demo["label_delays_s"] == pytest.approx(
            [(k - matched[k]) / 20.0 + delay for k, delay in decided if k in matched])
    delays = [d for demo in report["demos"] for d in demo["label_delays_s"]]
    assert report["label_delay_s"]["max"] == pytest.approx(max(delays))


def test_offline_mode_decides_nothing_before_the_recording_ends(dataset_dir):
    report = evaluate_demos([dataset_dir / "subject2_run4.tsv"], "vmci", online=False)
    (demo,) = report["demos"]
    assert report["f1_at_delay"]["0.25"] == 0.0 and report["f1_at_delay"]["inf"] == demo["f1"] > 0
    assert min(demo["decision_delays_s"]) >= 0


def test_evaluate_command_writes_the_report(tmp_path, dataset_dir, capsys):
    out = tmp_path / "report.json"
    demos = [str(dataset_dir / "subject2_run1.tsv"), str(dataset_dir / "subject2_run2.tsv")]
    assert vmci(["evaluate", *demos, "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert {"method", "online", "demos", "mean", "detection_delay_s", "seconds"} <= report.keys()
    assert {"name", "tp", "fp", "fn", "precision", "recall", "f1", "change_points"} <= report["demos"][0].keys()
    assert {"tp", "fp", "fn", "precision", "recall", "f1"} <= report["mean"].keys()
    assert {"median", "p90", "max"} == report["detection_delay_s"].keys()
    assert {"0.25", "0.5", "1", "2", "inf"} == report["f1_at_delay"].keys()
    captured = capsys.readouterr()
    assert "subject2_run1" in captured.out and "[2/2]" in captured.err
    assert "F1 of the change points decided within B s of their reported boundary: 0.25 s" in captured.out
    assert "F1 of the change points emitted within B s of the labelled boundary: 0.1 s" in captured.out
    assert {"0.1", "0.15", "0.2", "0.25", "0.3", "0.5", "1", "inf"} == report["f1_at_deadline"].keys()
    assert {"median", "p90", "max"} == report["label_delay_s"].keys()


def test_evaluate_command_reports_bad_input(tmp_path, capsys):
    broken = tmp_path / "broken.tsv"
    broken.write_text("NO_OF_FRAMES\t1\n")
    assert vmci(["evaluate", str(broken)]) == 2
    assert "broken.tsv" in capsys.readouterr().err
    assert vmci(["evaluate"]) == 2


def test_offline_protocol_options_change_the_tolerance():
    assert EvaluationProtocol(SegmenterParams(rate_hz=20), margin_s=0.3).tolerance == 6
    assert EvaluationProtocol(SegmenterParams(rate_hz=60), margin_s=0.5).tolerance == 30


def test_bench_reports_the_required_fields(dataset_dir):
    result = run_engine_bench(dataset_dir, hours=0.02)
    names = [run["name"] for run in result["runs"]]
    assert len(names) == 3 and "60 Hz" in names[1]
    for run in result["runs"]:
        assert {"name", "rate_hz", "samples", "per_sample_us", "samples_per_s", "state_bytes_start", "state_bytes_end"} <= run.keys()
        assert run["samples"] > 0 and run["state_bytes_end"] > 0
        assert run["per_sample_us"]["p50"] <= run["per_sample_us"]["p99"] <= run["per_sample_us"]["max"]
    # a speed ratio holds only between codes timed in one run: no ratio to the reference's stored wall times
    assert not [key for key in result if "speedup" in key or "reference" in key]
