"""What an evaluation reports, built in one place for demonstration files (``demos.py``), the batch baselines
(``batch.py``) and live events (``live.py``): the protocol, each demonstration's scores and the summary.

Examples
--------
>>> from vmci_stream.params import SegmenterParams
>>> protocol = EvaluationProtocol(SegmenterParams(rate_hz=60.0))
>>> protocol.tolerance, protocol.half_window(protocol.locmin_window_s)
(18, 6)
>>> scored = score_change_points([0, 10, 31, 40], [0, 12, 30, 40], [0.2, 1.5], protocol)
>>> scored.score.f1, scored.f1_at_delay["0.5"], scored.f1_at_deadline["0.5"]
(1.0, 0.6666666666666666, 0.6666666666666666)
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import msgspec
import numpy as np

from vmci_stream.evaluation.forecast_scores import ForecastPick, forecast_report
from vmci_stream.evaluation.occlusion import Occlusion
from vmci_stream.evaluation.scoring import (
    Score,
    delay_summary,
    f1_at_deadline,
    f1_at_delay,
    inner,
    label_delays_s,
    mean_scores,
    pooled_scores,
    score_detections,
)
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.model.forecast import DEFAULT_FORECAST, ForecastParams
from vmci_stream.params import DEFAULT_PARAMS, SegmenterParams
from vmci_stream.wire.messages import DemoScore

PAPER_TOLERANCE_S = 0.3
"""The paper's true-positive margin on the pick-and-place demonstrations."""


@dataclass(frozen=True)
class EvaluationProtocol:
    """The paper's protocol: hand marker, margin and locMin window, at the segmentation rate of ``params``
    (the segmenter's parameters, which the online methods run with); online vMCI also forecasts each segment's
    end with ``forecast`` (None: not), scored in the report's ``forecast`` block."""

    params: SegmenterParams = DEFAULT_PARAMS
    hand_marker: str = HAND_MARKER
    margin_s: float = PAPER_TOLERANCE_S
    locmin_window_s: float = 0.2
    occlusion: Occlusion | None = None
    """Hide the hand in bursts before segmenting (``vmci evaluate --occlude``), drawn from ``occlusion_seed``."""
    occlusion_seed: int = 0
    forecast: ForecastParams | None = DEFAULT_FORECAST

    @property
    def rate_hz(self) -> float:
        return self.params.rate_hz

    @property
    def tolerance(self) -> int:
        """The margin in samples."""
        return int(round(self.margin_s * self.rate_hz))

    def half_window(self, window_s: float) -> int:
        """A locMin window of ``window_s`` as the samples on either side of its centre."""
        return int(round(window_s * self.rate_hz / 2))

    def as_dict(self, locmin_window_s: float | None = None) -> dict:
        """The report's ``protocol``; with the locMin window where the method used one."""
        return {"hand_marker": self.hand_marker, "rate_hz": self.rate_hz, "margin_s": self.margin_s,
                "tolerance_samples": self.tolerance,
                **({} if locmin_window_s is None else {"locmin_window_s": locmin_window_s}),
                **({} if self.occlusion is None else {"occlusion": self.occlusion.as_dict(self.occlusion_seed)})}


@dataclass(frozen=True)
class DemoScoring:
    """One demonstration's scores: the protocol's, F1 at each deadline from the reported boundaries
    (``f1_at_delay``) and from the labelled ones (``f1_at_deadline``), and each matched decision's emission
    after its label (``label_delays_s``)."""

    score: Score
    f1_at_delay: dict[str, float]
    f1_at_deadline: dict[str, float]
    label_delays_s: list[float]


def score_change_points(change_points: Sequence[int], truth: Sequence[int], decision_delays_s: Sequence[float],
                        protocol: EvaluationProtocol) -> DemoScoring:
    """One demonstration scored.

    ``change_points`` and ``truth`` include the sequence start and end; ``decision_delays_s`` gives, per
    inner change point, the stream time from it to its decision.
    """
    detected, true = inner(change_points), inner(truth)
    decisions = list(zip(detected, decision_delays_s))
    return DemoScoring(score_detections(detected, true, protocol.tolerance),
                       f1_at_delay(decisions, true, protocol.tolerance),
                       f1_at_deadline(decisions, true, protocol.tolerance, protocol.rate_hz),
                       label_delays_s(decisions, true, protocol.tolerance, protocol.rate_hz))


@dataclass
class DemoResult:
    """One demonstration segmented from its file and scored; ``as_dict`` is its entry in the report."""

    name: str
    samples: int
    change_points: list[int]
    truth: list[int]
    score: Score
    delays_s: list[float] = field(default_factory=list)
    seconds: float = 0.0
    exact_map_change_points: list[int] | None = None
    tentative_delays_s: list[float] = field(default_factory=list)
    retracted: int = 0
    decision_delays_s: list[float] = field(default_factory=list)
    """Per inner change point: stream time from it to its decision."""
    f1_at_delay: dict[str, float] = field(default_factory=dict)
    """F1 at each deadline counted from the reported boundaries."""
    f1_at_deadline: dict[str, float] = field(default_factory=dict)
    """F1 at each deadline counted from the labelled boundaries (``scoring.f1_at_deadline``)."""
    label_delays_s: list[float] = field(default_factory=list)
    """Per matched change point: its decision's time less the matched label's."""
    labels: dict | None = None
    """With a gallery: the named true segments and detected segments (``demos.name_segments``)."""
    occluded: dict[str, int] | None = None
    """With an occlusion: the source frames, those hidden and the bursts hiding them."""
    forecast_picks: list[ForecastPick] | None = None
    """With forecasts: the one scored at each labelled end and lead, its interval the posterior's (not widened;
    ``evaluation.forecast_scores``)."""
    boundary_picks: list[ForecastPick] | None = None
    """The same at every inner labelled boundary."""

    def as_dict(self) -> dict:
        s = self.score
        return {
            "name": self.name, "samples": self.samples,
            "tp": s.tp, "fp": s.fp, "fn": s.fn, "precision": s.precision, "recall": s.recall, "f1": s.f1,
            "change_points": self.change_points, "ground_truth": self.truth,
            "matches": [list(m) for m in s.matches], "detection_delays_s": self.delays_s,
            "decision_delays_s": self.decision_delays_s, "f1_at_delay": self.f1_at_delay,
            "f1_at_deadline": self.f1_at_deadline, "label_delays_s": self.label_delays_s, "seconds": self.seconds,
            **({} if not self.tentative_delays_s else {
                "tentative_delays_s": self.tentative_delays_s, "retracted": self.retracted}),
            **({} if self.exact_map_change_points is None else {
                "exact_map_change_points": self.exact_map_change_points,
                "same_as_exact_map": self.exact_map_change_points == self.change_points,
            }),
            **({} if self.labels is None else {"labels": self.labels}),
            **({} if self.occluded is None else {"occluded": self.occluded}),
            **({} if self.forecast_picks is None else {
                "forecast_picks": [pick.as_dict() for pick in self.forecast_picks]}),
        }


def summary(scores: Sequence[Score | DemoScore], f1_at_delay: Sequence[Mapping[str, float]],
            f1_at_deadline: Sequence[Mapping[str, float]] = (), label_delays: Sequence[float] = ()) -> dict:
    """``mean`` (per demonstration, the paper's figure) and ``pooled`` scores; ``f1_at_delay`` and
    ``f1_at_deadline``: each deadline's F1 averaged over the demonstrations (one mapping per score); and the
    median, p90 and max of ``label_delays`` (``label_delay_s``)."""
    return {
        "mean": mean_scores(scores),
        "pooled": pooled_scores(scores),
        "f1_at_delay": _mean_by_key(f1_at_delay),
        "f1_at_deadline": _mean_by_key(f1_at_deadline),
        "label_delay_s": delay_summary(list(label_delays)),
    }


def subject_of(name: str) -> str:
    """``subject1_run3`` -> ``subject1``: a subject's demonstrations (the library ProbS learns, a report's rows).

    Examples
    --------
    >>> subject_of("subject2_run5"), subject_of("take")
    ('subject2', 'take')
    """
    return name.split("_", 1)[0]


def by_subject(results: Sequence[DemoResult]) -> dict[str, dict]:
    """Each subject's demonstrations summarised alone (``subjects`` in a report of several subjects): a default
    chosen on all demonstrations must hold for each person, not on average over people."""
    subjects: dict[str, list[DemoResult]] = {}
    for result in results:
        subjects.setdefault(subject_of(result.name), []).append(result)
    return {subject: {"demos": len(group), **{key: value for key, value in summary(
        [r.score for r in group], [r.f1_at_delay for r in group], [r.f1_at_deadline for r in group],
        [d for r in group for d in r.label_delays_s]).items() if key != "f1_at_delay"}}
        for subject, group in sorted(subjects.items())} if len(subjects) > 1 else {}


def _mean_by_key(mappings: Sequence[Mapping[str, float]]) -> dict[str, float]:
    return {key: float(np.mean([mapping[key] for mapping in mappings])) for key in mappings[0]} if mappings else {}


def demos_report(method: str, online: bool, protocol: EvaluationProtocol, results: Sequence[DemoResult], *,
                 params: dict | None, started: float, locmin_window_s: float | None = None,
                 extra: Mapping[str, object] | None = None) -> dict:
    """The report of ``vmci evaluate --json``: the protocol, the method's ``params``, every demonstration, the
    summary, the delays, then the method's ``extra`` sections; ``seconds`` counts from ``started``
    (``time.perf_counter()``)."""
    sums = summary([r.score for r in results], [r.f1_at_delay for r in results], [r.f1_at_deadline for r in results],
                   [d for r in results for d in r.label_delays_s])
    subjects = by_subject(results)
    return {
        "method": method,
        "online": online,
        "protocol": protocol.as_dict(locmin_window_s),
        "params": params,
        "demos": [r.as_dict() for r in results],
        "mean": sums["mean"],
        "pooled": sums["pooled"],
        # Offline, nothing is decided before the recording has ended: no detection delay to speak of.
        "detection_delay_s": delay_summary([d for r in results for d in r.delays_s] if online else []),
        "decision_delay_s": delay_summary([d for r in results for d in r.decision_delays_s]),
        "f1_at_delay": sums["f1_at_delay"],
        "f1_at_deadline": sums["f1_at_deadline"],
        "label_delay_s": sums["label_delay_s"],
        **({"subjects": subjects} if subjects else {}),
        **_forecast_block(protocol, results),
        **(extra or {}),
        "seconds": time.perf_counter() - started,
    }


def _forecast_block(protocol: EvaluationProtocol, results: Sequence[DemoResult]) -> dict:
    """``{"forecast": ...}`` when the demonstrations were forecast (``evaluation.forecast_scores``), else nothing."""
    forecast = protocol.forecast
    if forecast is None or not any(r.forecast_picks is not None for r in results):
        return {}
    subjects: dict[str, list[ForecastPick]] = {}
    for r in results:
        subjects.setdefault(subject_of(r.name), []).extend(r.forecast_picks or [])
    return {"forecast": forecast_report(
        subjects, [pick for r in results for pick in r.boundary_picks or []],
        interval_scale=forecast.interval_scale, probability=forecast.probability,
        params=msgspec.to_builtins(forecast))}
