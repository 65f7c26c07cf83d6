"""Choosing a default by measurement without fitting the people measured (``vmci evaluate --sweep``).

A grid of parameter values is evaluated on every demonstration. Each subject is then held out in turn: the
value that scores best on the other subjects' demonstrations is chosen, and the held-out subject's score at
that value is what a new person can expect. A default is worth changing only where the held-out scores
agree with the pooled choice.

Examples
--------
>>> grid = parse_sweep(["bridge_gap_s=0.25,1.0", "decision_lag_s=0.2"])
>>> grid
[{'bridge_gap_s': 0.25, 'decision_lag_s': 0.2}, {'bridge_gap_s': 1.0, 'decision_lag_s': 0.2}]
>>> demos = [{"name": "subject1_run1", "f1": 0.5}, {"name": "subject2_run1", "f1": 0.9}]
>>> selection_score(demos, "f1")
0.7
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Callable, Sequence

from vmci_stream.errors import InputError
from vmci_stream.evaluation.report import subject_of
from vmci_stream.evaluation.scoring import LABEL_DEADLINES_S, deadline_key

MAX_GRID_POINTS = 64
"""Each point is a whole evaluation; beyond this a sweep is a mistake, not a measurement."""
SELECTIONS = ("f1", *(f"f1@{deadline_key(deadline)}" for deadline in LABEL_DEADLINES_S if math.isfinite(deadline)))
"""What a sweep maximises: mean F1, or mean F1 within B s of the labelled boundary (``f1_at_deadline``)."""


def parse_value(text: str) -> object:
    """A setting's value from the command line: JSON where it parses (numbers, null, lists), else the string.

    Examples
    --------
    >>> parse_value("0.2"), parse_value("null"), parse_value("rbf")
    (0.2, None, 'rbf')
    """
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_sweep(assignments: Sequence[str]) -> list[dict[str, object]]:
    """``NAME=V1,V2,...`` per parameter (values read as JSON where they parse) into the grid of every
    combination, in the order given."""
    axes: dict[str, list[object]] = {}
    for assignment in assignments:
        name, sep, text = assignment.partition("=")
        if not sep or not name or not text:
            raise InputError(f"--sweep wants NAME=V1,V2,..., got {assignment!r}")
        if name in axes:
            raise InputError(f"--sweep names {name} twice")
        axes[name] = [parse_value(item) for item in text.split(",")]
    points = [dict(zip(axes, combination)) for combination in itertools.product(*axes.values())]
    if len(points) > MAX_GRID_POINTS:
        raise InputError(f"--sweep makes {len(points)} evaluations; at most {MAX_GRID_POINTS}")
    return points


def selection_score(demos: Sequence[dict], select: str) -> float:
    """The mean over ``demos`` (a report's entries) of what ``select`` names."""
    if select not in SELECTIONS:
        raise InputError(f"--select must be one of {', '.join(SELECTIONS)}, got {select!r}")
    if not demos:
        raise InputError("nothing to score: no demonstrations")
    if select == "f1":
        values = [float(demo["f1"]) for demo in demos]
    else:
        deadline = select.removeprefix("f1@")
        values = [float(demo["f1_at_deadline"][deadline]) for demo in demos]
    return sum(values) / len(values)


def run_sweep(grid: Sequence[dict[str, object]], evaluate: Callable[[dict[str, object]], dict], select: str,
              progress: Callable[[int, int, dict[str, object], dict], None] | None = None) -> dict:
    """Evaluate each grid point (``evaluate`` gives a ``vmci evaluate`` report for parameter overrides), then
    choose by leave-one-subject-out; returns the ``sweep`` report."""
    if select not in SELECTIONS:
        raise InputError(f"--select must be one of {', '.join(SELECTIONS)}, got {select!r}")
    points = []
    for i, overrides in enumerate(grid, start=1):
        report = evaluate(overrides)
        demos = report["demos"]
        subjects = sorted({subject_of(demo["name"]) for demo in demos})
        points.append({
            "params": overrides,
            "all": selection_score(demos, select),
            "subjects": {s: selection_score([d for d in demos if subject_of(d["name"]) == s], select)
                         for s in subjects},
            "mean_f1": report["mean"]["f1"], "f1_at_deadline": report["f1_at_deadline"],
            "label_delay_s": report["label_delay_s"],
            "_demos": demos,
        })
        if progress is not None:
            progress(i, len(grid), overrides, points[-1])
    best = max(points, key=lambda point: point["all"])  # the first of equals: the grid's order breaks ties
    held_out = {}
    subjects = sorted({s for point in points for s in point["subjects"]})
    for subject in subjects if len(subjects) > 1 else []:
        def others(point: dict, subject: str = subject) -> float:
            return selection_score([d for d in point["_demos"] if subject_of(d["name"]) != subject], select)

        chosen = max(points, key=others)
        held_out[subject] = {"chosen": chosen["params"], "others": others(chosen),
                             "held_out": chosen["subjects"][subject],
                             "held_out_at_pooled_choice": best["subjects"][subject]}
    for point in points:
        del point["_demos"]
    return {"select": select, "grid": points, "best": best["params"], "best_score": best["all"],
            "leave_one_subject_out": held_out,
            "agrees": all(entry["chosen"] == best["params"] for entry in held_out.values())}
