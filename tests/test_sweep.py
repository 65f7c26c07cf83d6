"""``vmci evaluate --sweep``: a grid of parameter values, each subject held out in turn."""

from __future__ import annotations

import json

import pytest

from vmci_services.cli import main as vmci
from vmci_stream.errors import InputError
from vmci_stream.evaluation.sweep import MAX_GRID_POINTS, parse_sweep, run_sweep


def _report(scores: dict[str, float]) -> dict:
    demos = [{"name": name, "f1": f1, "f1_at_deadline": {"0.25": f1 / 2}} for name, f1 in scores.items()]
    return {"demos": demos, "mean": {"f1": sum(scores.values()) / len(scores)}, "f1_at_deadline": {},
            "label_delay_s": {}}


def test_each_subject_is_scored_at_the_value_the_others_chose() -> None:
    # Subject 1 prefers a=1, subject 2 (and the pool) a=2: holding out subject 2 chooses a=1, and vice versa.
    reports = {1: _report({"subject1_run1": 0.9, "subject2_run1": 0.5, "subject2_run2": 0.5}),
               2: _report({"subject1_run1": 0.6, "subject2_run1": 0.8, "subject2_run2": 0.8})}
    sweep = run_sweep(parse_sweep(["a=1,2"]), lambda overrides: reports[overrides["a"]], "f1")
    assert sweep["best"] == {"a": 2} and not sweep["agrees"]
    assert sweep["leave_one_subject_out"] == {
        "subject1": {"chosen": {"a": 2}, "others": 0.8, "held_out": 0.6, "held_out_at_pooled_choice": 0.6},
        "subject2": {"chosen": {"a": 1}, "others": 0.9, "held_out": 0.5, "held_out_at_pooled_choice": 0.8},
    }
    assert run_sweep(parse_sweep(["a=1,2"]), lambda overrides: reports[overrides["a"]], "f1@0.25")["best"] == {"a": 2}


@pytest.mark.parametrize("assignments", [["a"], ["a="], ["=1"], ["a=1", "a=2"],
                                         [f"p{k}=1,2" for k in range(7)]])
def test_bad_sweeps_are_refused(assignments: list[str]) -> None:
    assert 2 ** 7 > MAX_GRID_POINTS
    with pytest.raises(InputError, match="--sweep"):
        parse_sweep(assignments)


def test_evaluate_sweep_on_real_demonstrations(dataset_dir, tmp_path, capsys) -> None:
    demos = [str(dataset_dir / name) for name in ("subject1_run1.tsv", "subject2_run1.tsv")]
    out = tmp_path / "sweep.json"
    assert vmci(["evaluate", *demos, "--sweep", "bridge_gap_s=0.25,1.0", "--occlude", "0.05:0.1:0.3",
                 "--json", str(out)]) == 0
    sweep = json.loads(out.read_text())["sweep"]
    assert [point["params"] for point in sweep["grid"]] == [{"bridge_gap_s": 0.25}, {"bridge_gap_s": 1.0}]
    for subject, entry in sweep["leave_one_subject_out"].items():
        chosen = next(point for point in sweep["grid"] if point["params"] == entry["chosen"])
        assert entry["held_out"] == chosen["subjects"][subject]
    # the points differ: the grid's values reached the segmenter
    assert len({json.dumps(point["label_delay_s"]) + str(point["mean_f1"]) for point in sweep["grid"]}) == 2
    capsys.readouterr()
    assert vmci(["evaluate", *demos, "--sweep", "bridge_gap_s=-1,-2"]) == 2
    assert "no valid combination" in capsys.readouterr().err
    # A combination the rules between settings refuse is skipped, named, and the others run.
    assert vmci(["evaluate", demos[0], "--sweep", "decision_lag_s=0.25,0.3", "--sweep", "min_segment_s=0.3",
                 "--json", str(out)]) == 0
    sweep = json.loads(out.read_text())["sweep"]
    assert [point["params"] for point in sweep["grid"]] == [{"decision_lag_s": 0.3, "min_segment_s": 0.3}]
    assert [entry["params"] for entry in sweep["skipped"]] == [{"decision_lag_s": 0.25, "min_segment_s": 0.3}]
    assert "decision_lag" in capsys.readouterr().err
