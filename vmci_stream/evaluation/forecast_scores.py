"""How well the segment-end forecasts foresaw the labelled ends (``vmci evaluate``'s ``forecast`` block).

For each labelled end (the end frame of a labelled building block, the sequence's last boundary excepted)
and each lead (0.1, 0.2, 0.3 s), the forecast scored is the latest one issued at least the lead before the
end and after the labelled boundary before it (so that it is about the block that ends there). Its error is
its end less the labelled one; its interval covers the end when it holds it. A lead at which no forecast was
issued (the speed peak had not passed yet) counts as missed: ``forecasts`` says how many ends had one.
Every inner labelled boundary (starts after a gap included, which no bell foresees) is scored the same way
in ``all_boundaries``.

The interval's widening factor (:data:`~vmci_stream.model.forecast.INTERVAL_SCALE`) is fitted, so it is also
reported leave-one-subject-out: each subject's coverage with the factor that gave 80 % on the other subjects.

Examples
--------
A forecast issued 0.25 s before a labelled end at 2.0 s foresaw 2.05 s, within [1.9, 2.2]:

>>> from vmci_stream.events import EndForecast
>>> ahead = EndForecast(sample_index=35, issued_at_s=1.75, segment_start_index=20, segment_start_s=1.0, peak_s=1.4,
...                     end_s=2.05, lower_s=1.9, upper_s=2.2, probability=0.8)
>>> picks = pick_forecasts([ahead], ends_s=[2.0], boundaries_s=[1.0, 2.0, 3.0], leads_s=(0.2, 0.3))
>>> [(p.lead_s, p.error_s is not None and round(p.error_s, 2), p.covered) for p in picks]
[(0.2, 0.05, True), (0.3, False, False)]
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from vmci_stream.events import EndForecast
from vmci_stream.io.labels import LabelSegment, change_point_frames
from vmci_stream.model.forecast import widened

FORECAST_LEADS_S = (0.1, 0.2, 0.3)
"""How long before the labelled end the forecasts are scored: a hand-over starts a fraction of a second ahead."""
SCALE_GRID = tuple(float(k) for k in np.exp(np.linspace(0.0, math.log(100.0), 461)))
"""The widening factors tried when one is fitted (1 to 100, 1 % apart)."""


@dataclass(frozen=True, slots=True)
class ForecastPick:
    """The forecast scored for one labelled end at one lead: None fields when none had been issued."""

    boundary_s: float
    lead_s: float
    issued_at_s: float | None = None
    end_s: float | None = None
    lower_s: float | None = None
    upper_s: float | None = None

    @property
    def error_s(self) -> float | None:
        """The forecast end less the labelled one."""
        return None if self.end_s is None else self.end_s - self.boundary_s

    @property
    def covered(self) -> bool:
        """Whether the interval holds the labelled end."""
        return self.lower_s is not None and self.upper_s is not None and self.lower_s <= self.boundary_s <= self.upper_s

    def widened(self, scale: float) -> ForecastPick:
        """This pick with its interval widened by ``scale`` (as the forecaster widens its posterior's)."""
        if self.end_s is None or self.lower_s is None or self.upper_s is None or self.issued_at_s is None:
            return self
        lower, upper = widened(self.end_s, self.lower_s, self.upper_s, issued_at_s=self.issued_at_s, scale=scale)
        return ForecastPick(self.boundary_s, self.lead_s, self.issued_at_s, self.end_s, lower, upper)

    def as_dict(self) -> dict[str, float | None]:
        return {"boundary_s": self.boundary_s, "lead_s": self.lead_s, "issued_at_s": self.issued_at_s,
                "end_s": self.end_s, "lower_s": self.lower_s, "upper_s": self.upper_s}


def labelled_times_s(segments: Sequence[LabelSegment], frame_numbers: np.ndarray,
                     time_s: np.ndarray) -> tuple[list[float], list[float]]:
    """``(ends, boundaries)``: the stream times of the labelled ends scored (each building block's end frame, not
    the sequence's first or last boundary) and of every labelled boundary, sorted; frames outside the recording
    are left out."""
    first = int(frame_numbers[0]) if len(frame_numbers) else 0

    def at(frame: int) -> float | None:
        index = frame - first
        return float(time_s[index]) if 0 <= index < len(time_s) else None

    boundary_frames = change_point_frames(list(segments))
    boundaries = [t for t in map(at, boundary_frames) if t is not None]
    if len(boundary_frames) < 3:
        return [], boundaries
    inner = set(boundary_frames[1:-1])
    ends = [t for t in map(at, sorted({s.end_frame for s in segments} & inner)) if t is not None]
    return ends, boundaries


def pick_forecasts(forecasts: Sequence[EndForecast], *, ends_s: Sequence[float], boundaries_s: Sequence[float],
                   leads_s: Sequence[float] = FORECAST_LEADS_S) -> list[ForecastPick]:
    """For each end (in ``ends_s``) and lead, the latest forecast issued at least the lead before it and after the
    labelled boundary (of ``boundaries_s``) before it; ``forecasts`` oldest first."""
    issued = np.array([f.issued_at_s for f in forecasts])
    boundaries = np.sort(np.asarray(boundaries_s, dtype=np.float64))
    picks = []
    for lead in leads_s:
        for end in ends_s:
            before = boundaries[boundaries < end]
            after = float(before[-1]) if before.size else -math.inf
            # A nanosecond's grace: stream times are sums of frame periods.
            chosen = np.flatnonzero((issued > after) & (issued <= end - lead + 1e-9))
            if not chosen.size:
                picks.append(ForecastPick(end, lead))
                continue
            f = forecasts[int(chosen[-1])]
            picks.append(ForecastPick(end, lead, f.issued_at_s, f.end_s, f.lower_s, f.upper_s))
    return picks


def lead_key(lead_s: float) -> str:
    return f"{lead_s:g}"


def by_lead(picks: Iterable[ForecastPick], leads_s: Sequence[float] = FORECAST_LEADS_S) -> dict[str, dict]:
    """Per lead: the labelled points scored (``labels``: ends, or every boundary), how many had a forecast, the
    median absolute and signed error (s) and the share of intervals holding the label (over those with a forecast;
    None without any)."""
    picks = list(picks)
    summary = {}
    for lead in leads_s:
        at_lead = [p for p in picks if p.lead_s == lead]
        errors = np.array([p.error_s for p in at_lead if p.error_s is not None])
        summary[lead_key(lead)] = {
            "labels": len(at_lead), "forecasts": int(errors.size),
            "median_abs_error_s": float(np.median(np.abs(errors))) if errors.size else None,
            "median_error_s": float(np.median(errors)) if errors.size else None,
            "coverage": float(np.mean([p.covered for p in at_lead if p.error_s is not None])) if errors.size else None,
        }
    return summary


def fit_interval_scale(picks: Iterable[ForecastPick], probability: float) -> float | None:
    """The smallest widening factor (of :data:`SCALE_GRID`) whose intervals hold at least ``probability`` of the ends
    with a forecast (coverage grows with the factor); None without any forecast; the largest if none reaches it."""
    scored = [p for p in picks if p.error_s is not None]
    if not scored:
        return None
    for scale in SCALE_GRID:
        if np.mean([p.widened(scale).covered for p in scored]) >= probability:
            return scale
    return SCALE_GRID[-1]


def forecast_report(subjects: Mapping[str, Sequence[ForecastPick]], all_picks: Sequence[ForecastPick],
                    *, interval_scale: float, probability: float, params: dict,
                    leads_s: Sequence[float] = FORECAST_LEADS_S) -> dict:
    """The ``forecast`` block of a report from each subject's picks at the labelled ends and every demonstration's
    at every labelled boundary (``all_picks``), their intervals the posterior's (not widened): scored with
    ``interval_scale`` overall and per subject, with the factor fitted on every demonstration
    (``fitted_interval_scale``), and, with two subjects or more, each subject's with the factor fitted on the
    others (``held_out``)."""
    def widen(picks: Iterable[ForecastPick], scale: float) -> list[ForecastPick]:
        return [p.widened(scale) for p in picks]

    everything = [p for picks in subjects.values() for p in picks]
    report: dict[str, object] = {
        "params": params, "leads_s": list(leads_s), "probability": probability, "interval_scale": interval_scale,
        "by_lead": by_lead(widen(everything, interval_scale), leads_s),
        "by_subject": {subject: by_lead(widen(picks, interval_scale), leads_s) for subject, picks in subjects.items()},
        "fitted_interval_scale": fit_interval_scale(everything, probability),
        "all_boundaries": by_lead(widen(all_picks, interval_scale), leads_s),
    }
    if len(subjects) > 1:
        held_out = {}
        for subject, picks in subjects.items():
            scale = fit_interval_scale([p for other, rest in subjects.items() if other != subject for p in rest],
                                       probability)
            held_out[subject] = {"interval_scale": scale,
                                 "by_lead": None if scale is None else by_lead(widen(picks, scale), leads_s)}
        report["held_out"] = held_out
    return report
