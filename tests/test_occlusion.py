"""Occlusions in bursts (``vmci evaluate --occlude FRACTION:MIN_S:MAX_S --seed N``): the bursts drawn, and what
the evaluation does with them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vmci_services.cli import main as vmci
from vmci_stream.errors import InputError
from vmci_stream.evaluation.demos import evaluate_demo
from vmci_stream.evaluation.occlusion import Occlusion, occlusion_mask
from vmci_stream.evaluation.report import EvaluationProtocol


def _bursts(mask: np.ndarray) -> list[int]:
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return (edges[1::2] - edges[::2]).tolist()


def test_bursts_hide_the_fraction_in_separate_runs_of_the_lengths_asked_for() -> None:
    rate_hz = 60.0
    mask = occlusion_mask(12000, rate_hz, Occlusion(0.05, 0.1, 0.3), seed=3, name="take")
    lengths = _bursts(mask)
    assert 0.05 - 0.1 * rate_hz / 12000 <= mask.mean() <= 0.05  # to within one shortest burst
    assert min(lengths) >= round(0.1 * rate_hz) and max(lengths) <= round(0.3 * rate_hz)
    assert len(set(lengths)) > 3  # lengths drawn, not one length repeated
    assert not mask[0] and not mask[-1]


def test_the_draw_depends_on_the_seed_and_the_demonstration_only() -> None:
    spec = Occlusion(0.05, 0.1, 0.3)
    first = occlusion_mask(6000, 60.0, spec, seed=1, name="a")
    assert np.array_equal(first, occlusion_mask(6000, 60.0, spec, seed=1, name="a"))
    assert not np.array_equal(first, occlusion_mask(6000, 60.0, spec, seed=2, name="a"))
    assert not np.array_equal(first, occlusion_mask(6000, 60.0, spec, seed=1, name="b"))


def test_a_fraction_that_cannot_fit_in_separate_bursts_ends_short_instead_of_looping() -> None:
    mask = occlusion_mask(40, 60.0, Occlusion(0.5, 0.3, 0.3), seed=0)
    assert mask.mean() < 0.5


@pytest.mark.parametrize("text", ["0.05", "a:0.1:0.3", "0.05:0.3:0.1", "0.9:0.1:0.3", "nan:0.1:0.3", "0.05:0:0.1",
                                  "0.05:0.1:inf"])
def test_bad_specifications_are_refused_with_their_reason(text: str) -> None:
    with pytest.raises(InputError, match="occlusion"):
        Occlusion.parse(text)


def test_occlusion_reaches_the_segmenter(dataset_dir) -> None:
    """Long bursts (1-2 s, beyond any gap the signal path bridges) change the segmentation; none change nothing."""
    demo = dataset_dir / "subject1_run1.tsv"
    plain = evaluate_demo(demo)
    none = evaluate_demo(demo, protocol=EvaluationProtocol(occlusion=Occlusion(0.0, 0.1, 0.3)))
    long = evaluate_demo(demo, protocol=EvaluationProtocol(occlusion=Occlusion(0.3, 1.0, 2.0)))
    assert none.change_points == plain.change_points
    assert long.change_points != plain.change_points


def test_evaluate_occlude_reports_the_occlusion_and_refuses_what_it_cannot_occlude(dataset_dir, tmp_path,
                                                                                  capsys) -> None:
    demo = str(dataset_dir / "subject1_run1.tsv")
    out = tmp_path / "occluded.json"
    assert vmci(["evaluate", demo, "--occlude", "0.05:0.1:0.3", "--seed", "4", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["protocol"]["occlusion"] == {"fraction": 0.05, "min_s": 0.1, "max_s": 0.3,
                                                                    "seed": 4}
    capsys.readouterr()
    assert vmci(["evaluate", demo, "--method", "locmin", "--occlude", "0.05:0.1:0.3"]) == 2
    assert vmci(["evaluate", demo, "--occlude", "5%"]) == 2
    errors = capsys.readouterr().err.splitlines()
    assert len(errors) == 2 and all(line.startswith("vmci evaluate: occlusion") for line in errors)


def test_the_report_says_what_was_hidden(dataset_dir, tmp_path) -> None:
    """Bursts longer than a fraction of a short demonstration allows hide nothing there: the report says so."""
    demos = [str(dataset_dir / name) for name in ("subject1_run1.tsv", "subject2_run1.tsv")]
    out = tmp_path / "occluded.json"
    assert vmci(["evaluate", *demos, "--occlude", "0.1:0.2:0.4", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    per_demo = [demo["occluded"] for demo in report["demos"]]
    assert report["occlusion"]["hidden"] == sum(d["hidden"] for d in per_demo) > 0
    assert report["occlusion"]["bursts"] == sum(d["bursts"] for d in per_demo) >= 2
    assert 0.08 <= report["occlusion"]["hidden_fraction"] <= 0.1  # to within one shortest burst a demonstration
    assert vmci(["evaluate", demos[0], "--occlude", "0.01:2:3", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["occlusion"]["hidden"] == 0
