"""The paper's batch baselines: BP-AR-HMM and ProbS on short synthetic series with known change points,
their determinism, their bad input, and ``vmci evaluate --method bparhmm|probs`` / ``--table`` end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vmci_services.cli import main as vmci
from vmci_stream.errors import InputError
from vmci_stream.evaluation.report import subject_of
from vmci_stream.evaluation.scoring import score_detections
from vmci_stream.evaluation.table import TABLE_3
from vmci_stream.batch_baselines.bparhmm import BetaProcessARHMM
from vmci_stream.batch_baselines.probs import CandidateSeries, ProbabilisticSegmentation


def _rotation(angle: float, axis: int) -> np.ndarray:
    """A rotation of 3-D space by ``angle`` about coordinate ``axis``."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    A = np.eye(3)
    A[i, i], A[i, j], A[j, i], A[j, j] = c, -s, s, c
    return A


DYNAMICS = {"a": _rotation(0.3, 2), "b": _rotation(-0.3, 2), "c": _rotation(0.3, 0)}


def switching_ar_series(plan: str, length: int, seed: int) -> tuple[np.ndarray, list[int]]:
    """AR(1) series whose dynamics follow ``plan`` (one letter per ``length`` samples); true switches."""
    rng = np.random.default_rng(seed)
    y = [np.array([3.0, 0.0, 2.0])]
    for t in range(1, len(plan) * length):
        A = DYNAMICS[plan[t // length]]
        y.append(A @ y[-1] + 0.05 * rng.standard_normal(3))
    return np.array(y), [k * length for k in range(1, len(plan))]


@pytest.fixture(scope="module")
def switching() -> tuple[list[np.ndarray], list[list[int]]]:
    pairs = [switching_ar_series(plan, 40, seed) for seed, plan in enumerate(("abc", "bab", "cab"))]
    return [p[0] for p in pairs], [p[1] for p in pairs]


def test_bparhmm_recovers_switching_ar_dynamics(switching) -> None:
    series, truth = switching
    result = BetaProcessARHMM(iterations=150, chains=3, seed=0).fit(series)
    for points, true in zip(result.change_points, truth):
        assert points[0] == 0 and points[-1] == len(series[0]) - 1
        score = score_detections(points[1:-1], true, tolerance=2)
        assert score.f1 == 1.0, (points, true)
    # One behaviour per dynamics, shared by the series: the middle of every "a" stretch has the same state.
    middle = {letter: set() for letter in DYNAMICS}
    for states, plan in zip(result.states, ("abc", "bab", "cab")):
        for k, letter in enumerate(plan):
            middle[letter].add(int(states[k * 40 + 20 - 1]))
    assert all(len(states) == 1 for states in middle.values()), middle
    assert len(set().union(*middle.values())) == 3


def test_bparhmm_log_probability_rises_and_the_best_chain_is_read_out(switching) -> None:
    series, _ = switching
    result = BetaProcessARHMM(iterations=40, chains=3, seed=1).fit(series)
    assert result.log_probability.shape == (3, 41)
    assert np.all(result.log_probability[:, -1] > result.log_probability[:, 0] + 100)
    assert result.best_chain == int(np.argmax(result.log_probability[:, -1]))


def test_bparhmm_is_deterministic_given_the_seed(switching) -> None:
    series, _ = switching
    first, again, other = (BetaProcessARHMM(iterations=15, chains=2, seed=seed).fit(series) for seed in (3, 3, 4))
    np.testing.assert_array_equal(first.log_probability, again.log_probability)
    assert first.change_points == again.change_points
    assert not np.array_equal(first.log_probability, other.log_probability)


def test_bparhmm_progress_reports_every_chain() -> None:
    series, _ = switching_ar_series("ab", 20, 0)
    calls = []
    BetaProcessARHMM(iterations=6, chains=2, progress_every=3,
                     progress=lambda i, n, lp: calls.append((i, n, lp.shape))).fit([series])
    assert calls == [(3, 6, (2,)), (6, 6, (2,))]


def test_bparhmm_rejects_bad_parameters_and_input() -> None:
    for bad in ({"iterations": 0}, {"chains": 1.5}, {"kappa": -1.0}, {"alpha": float("nan")}, {"seed": "0"}):
        with pytest.raises(ValueError):
            BetaProcessARHMM(**bad)
    model = BetaProcessARHMM(iterations=1, chains=1)
    for bad_series in ([], [np.zeros((2, 3))], [np.zeros((10, 3)), np.zeros((10, 2))],
                       [np.full((10, 3), np.nan)]):
        with pytest.raises(InputError):
            model.fit(bad_series)


def strokes(order: str, seed: int) -> tuple[np.ndarray, list[int], list[int]]:
    """Minimum-jerk strokes along x or y (20 samples each, random amplitude); candidates with one spurious
    point inside every stroke; the true boundaries."""
    rng = np.random.default_rng(seed)
    phase = np.linspace(0, 1, 21)[1:]
    bell = 10 * phase**3 - 15 * phase**4 + 6 * phase**5
    path = [np.zeros(3)]
    for axis in order:
        amplitude = rng.uniform(3, 5)
        path.extend(path[-1] + np.outer(bell, [amplitude, 0, 0] if axis == "x" else [0, amplitude, 0]))
    path = np.array(path) + 0.02 * rng.standard_normal((len(path), 3))
    true = list(range(20, len(path) - 1, 20))
    spurious = [20 * j + int(rng.integers(5, 15)) for j in range(len(order))]
    return path, sorted({0, len(path) - 1, *true, *spurious}), true


def test_probs_recovers_a_small_primitive_library() -> None:
    orders = ("xxyxyy", "yxxyxy", "xyyxxy")
    data = [strokes(order, seed) for seed, order in enumerate(orders)]
    result = ProbabilisticSegmentation(primitives=2, seed=0).fit([CandidateSeries(d[0], d[1]) for d in data])
    for (path, _, true), points in zip(data, result.change_points):
        assert points == [0, *true, len(path) - 1]
    # The library: one primitive per stroke direction, the same in every series.
    labels = {(axis, k) for order, primitives in zip(orders, result.primitives) for axis, k in zip(order, primitives)}
    assert len(labels) == 2 and {axis for axis, _ in labels} == {"x", "y"}
    assert 1 <= result.iterations <= 50 and len(result.log_likelihood) == result.iterations
    assert len(result.restart_log_likelihoods) == 3 and result.log_likelihood[-1] == max(result.restart_log_likelihoods)
    assert np.all(np.diff(result.log_likelihood) > -1e-6), "EM's log-likelihood never falls"


def test_probs_is_deterministic_given_the_seed() -> None:
    path, candidates, _ = strokes("xyxyyx", 5)
    runs = [ProbabilisticSegmentation(primitives=3, max_iterations=5, seed=seed)
            .fit([CandidateSeries(path, candidates)]) for seed in (2, 2)]
    assert runs[0].change_points == runs[1].change_points and runs[0].log_likelihood == runs[1].log_likelihood


def test_probs_rejects_bad_parameters_and_input() -> None:
    for bad in ({"primitives": 0}, {"max_iterations": -1}, {"tolerance": float("inf")}, {"seed": None}):
        with pytest.raises(ValueError):
            ProbabilisticSegmentation(**bad)
    model = ProbabilisticSegmentation()
    with pytest.raises(InputError):
        model.fit([])
    with pytest.raises(InputError):
        model.fit([CandidateSeries(np.zeros((10, 3)), [0, 12])])


def test_subjects_are_the_names_before_the_run() -> None:
    assert subject_of("subject1_run3") == "subject1" and subject_of("sim") == "sim"


@pytest.fixture(scope="module")
def simulated(tmp_path_factory) -> list[Path]:
    folder = tmp_path_factory.mktemp("sim")
    paths = [folder / f"subject{seed}_run1.tsv" for seed in (1, 2)]
    for seed, path in zip((1, 2), paths):
        assert vmci(["simulate", "-o", str(path), "--reaches", "5", "--seed", str(seed)]) == 0
    return paths


@pytest.mark.parametrize("method", ["bparhmm", "probs"])
def test_evaluate_runs_a_batch_method(simulated, tmp_path, capsys, method) -> None:
    out = tmp_path / "report.json"
    assert vmci(["evaluate", "--method", method, "--bparhmm-iterations", "40", "--chains", "2",
                 "--probs-iterations", "5", "--json", str(out), *map(str, simulated)]) == 0
    report = json.loads(out.read_text())
    assert report["method"] == method and report["online"] is False
    assert [demo["name"] for demo in report["demos"]] == ["subject1_run1", "subject2_run1"]
    for demo in report["demos"]:
        assert demo["change_points"][0] == 0 and demo["change_points"][-1] == demo["samples"] - 1
        assert len(demo["decision_delays_s"]) == len(demo["change_points"]) - 2
    assert report["mean"]["f1"] > 0.3  # a read-out off by a few samples or an index scores near 0
    err = capsys.readouterr().err
    assert "[2/2]" in err
    if method == "bparhmm":
        assert "bparhmm sweep 40/40" in err
        assert report["params"]["iterations"] == 40 and report["params"]["chains"] == 2
        assert len(report["bparhmm"]["log_probability"]["chains"]) == 2
    else:
        assert "probs subject1 restart 1/3, EM iteration 1/5" in err and "probs subject2" in err
        assert set(report["probs"]["subjects"]) == {"subject1", "subject2"}
        assert report["protocol"]["locmin_window_s"] == 0.1


def test_evaluate_table_prints_every_method_beside_the_paper(simulated, tmp_path, capsys) -> None:
    out, figure = tmp_path / "table.json", tmp_path / "traces.png"
    assert vmci(["evaluate", "--table", "--bparhmm-iterations", "10", "--chains", "2", "--probs-iterations", "3",
                 "--traces", str(figure), "--json", str(out), str(simulated[0])]) == 0
    table = json.loads(out.read_text())
    assert [row["method"] for row in table["rows"]] == [row.label for row in TABLE_3]
    assert [row["paper_f1"] for row in table["rows"]] == [0.67, 0.67, 0.60, 0.60, 0.79, 0.52, 0.32]
    for row, report in zip(table["rows"], table["reports"]):
        assert row["f1"] == report["mean"]["f1"] and row["tp"] == report["mean"]["tp"]
    printed = capsys.readouterr().out
    assert "BP-AR-HMM" in printed and "ProbS" in printed and "paper F1" in printed
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_evaluate_table_reuses_earlier_reports_of_the_same_demos(simulated, tmp_path) -> None:
    probs, table = tmp_path / "probs.json", tmp_path / "table.json"
    assert vmci(["evaluate", "--method", "probs", "--probs-iterations", "2", "--json", str(probs), str(simulated[0])]) == 0
    other = tmp_path / "other.json"  # the same method on other demos: not reused
    assert vmci(["evaluate", "--method", "bparhmm", "--bparhmm-iterations", "2", "--chains", "1", "--json", str(other),
                 str(simulated[1])]) == 0
    later = tmp_path / "later.json"  # of two reports for one row, the later one given wins
    assert vmci(["evaluate", "--method", "probs", "--probs-iterations", "1", "--json", str(later), str(simulated[0])]) == 0
    assert vmci(["evaluate", "--table", "--bparhmm-iterations", "3", "--chains", "1", "--reuse", str(probs),
                 "--reuse", str(other), "--reuse", str(later), "--json", str(table), str(simulated[0])]) == 0
    tables = json.loads(table.read_text())
    rows = {row["method"]: row for row in tables["rows"]}
    assert rows["ProbS"]["reused"] and rows["ProbS"]["f1"] == json.loads(later.read_text())["mean"]["f1"]
    assert [r for r in tables["reports"] if r["method"] == "probs"][0]["settings"]["probs_iterations"] == 1
    assert not rows["BP-AR-HMM"]["reused"] and not rows["locMin 0.2 s"]["reused"]
    assert vmci(["evaluate", "--reuse", str(probs), str(simulated[0])]) == 2


def test_evaluate_refuses_traces_without_bparhmm(simulated, capsys) -> None:
    assert vmci(["evaluate", "--traces", "x.png", str(simulated[0])]) == 2
    assert "--traces" in capsys.readouterr().err
    assert vmci(["evaluate", "--method", "bparhmm", "--chains", "0", str(simulated[0])]) == 2
    assert "chains" in capsys.readouterr().err
