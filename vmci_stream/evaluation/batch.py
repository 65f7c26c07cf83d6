"""The paper's batch baselines on labelled demonstrations: BP-AR-HMM and ProbS (``vmci evaluate --method``).

Both see what MCI sees in the published protocol: the hand marker decimated to the segmentation rate (every
k-th frame; 20 Hz, the product's and the paper's) and normalised over the whole recording (mean zero, unit
variance of the first differences; ``model.reference.reference_inputs``). Neither can run online: every
change point is decided when the recording has ended, so the decision delay is the time to its end.

- BP-AR-HMM segments all demonstrations given at once (the beta process shares behaviours across them).
- ProbS runs once per subject (the name's part before the first ``_``: ``subject1_run3`` -> ``subject1``),
  from locMin candidates with a 0.1 s window.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

import numpy as np

from vmci_stream.evaluation.report import (
    DemoResult,
    EvaluationProtocol,
    demos_report,
    score_change_points,
    subject_of,
)
from vmci_stream.evaluation.scoring import ground_truth_indices
from vmci_stream.io.labels import labels_path_for, read_labels
from vmci_stream.io.qtm_tsv import read_tsv
from vmci_stream.model.baselines import local_minima
from vmci_stream.model.reference import paper_speed, reference_inputs
from vmci_stream.segmenters import BatchSegmentation, BatchSegmenter
from vmci_stream.stream.signal import decimation_factor, rate_ratio, sampled_frames

if TYPE_CHECKING:
    from vmci_stream.batch_baselines.probs import ProbabilisticSegmentation

BATCH_METHODS = ("bparhmm", "probs")

PROBS_LOCMIN_WINDOW_S = 0.1
"""The paper's initial over-segmentation for ProbS."""

SeriesT = TypeVar("SeriesT")
ResultT = TypeVar("ResultT", bound=BatchSegmentation)


@dataclass(frozen=True)
class BatchSettings:
    """What the batch methods are run with; the defaults are the paper's."""

    seed: int = 0
    bparhmm_iterations: int = 5000
    chains: int = 5
    probs_iterations: int = 50
    progress_every: int = 100


@dataclass
class _Demo:
    name: str
    time_s: np.ndarray
    position: np.ndarray
    speed: np.ndarray
    truth: list[int]


def _read_demo(tsv_path: Path, protocol: EvaluationProtocol) -> _Demo:
    recording = read_tsv(tsv_path)
    labels = read_labels(labels_path_for(tsv_path))
    factor = decimation_factor(recording.rate_hz, protocol.rate_hz)
    picked = sampled_frames(rate_ratio(recording.rate_hz, protocol.rate_hz), len(recording.time_s))
    time_s = recording.time_s[picked]
    hand = recording.marker(protocol.hand_marker)[picked]
    inputs = reference_inputs(time_s, hand, with_speed=False)
    truth = ground_truth_indices(labels, int(recording.frame_numbers[0]), factor)
    return _Demo(tsv_path.stem, time_s, inputs.position, paper_speed(time_s, hand), truth)


def _result(demo: _Demo, change_points: list[int], protocol: EvaluationProtocol, seconds: float) -> DemoResult:
    # Nothing is decided before the recording has ended: each decision comes at its end.
    delays = [float(demo.time_s[-1] - demo.time_s[k]) for k in change_points[1:-1]]
    scored = score_change_points(change_points, demo.truth, delays, protocol)
    return DemoResult(demo.name, len(demo.time_s), change_points, demo.truth, scored.score, [], seconds,
                      decision_delays_s=delays, f1_at_delay=scored.f1_at_delay, f1_at_deadline=scored.f1_at_deadline,
                      label_delays_s=scored.label_delays_s)


def _thinned(trace: np.ndarray, points: int = 1000) -> dict:
    """At most ``points`` iterations of every chain's trace, evenly spaced, the first and last included."""
    steps = np.unique(np.linspace(0, trace.shape[1] - 1, min(points, trace.shape[1])).round().astype(int))
    return {"iteration": steps.tolist(), "chains": trace[:, steps].tolist()}


def _segment(model: BatchSegmenter[SeriesT, ResultT], group: Sequence[_Demo], series: Sequence[SeriesT],
             change_points: dict[str, list[int]], seconds: dict[str, float]) -> ResultT:
    """One fit of ``model`` over ``group``, the demonstrations given to it as ``series``; each one's change
    points and the seconds the fit took (one fit segments them all) go into ``change_points`` and ``seconds``."""
    started = time.perf_counter()
    fit = model.fit(series)
    for demo, points in zip(group, fit.change_points):
        change_points[demo.name] = points
        seconds[demo.name] = time.perf_counter() - started
    return fit
def evaluate_batch_demos(
    tsv_paths: Sequence[str | Path],
    method: str,
    *,
    settings: BatchSettings = BatchSettings(),
    protocol: EvaluationProtocol = EvaluationProtocol(),
    progress: Callable[[int, int, DemoResult], None] | None = None,
    log: Callable[[str], None] | None = None,
) -> dict:
    """Segment the demonstrations with a batch method and score them; the report of ``vmci evaluate --json``.

    ``log`` receives the methods' own progress lines (sweeps, EM iterations).
    """
    if method not in BATCH_METHODS:
        raise ValueError(f"not a batch method: {method!r} (one of {', '.join(BATCH_METHODS)})")
    # Imported here: the baselines need scipy (the baselines extra), which vmci's own methods never do.
    from vmci_stream.batch_baselines.bparhmm import BetaProcessARHMM
    from vmci_stream.batch_baselines.probs import CandidateSeries

    started = time.perf_counter()
    demos = [_read_demo(Path(path), protocol) for path in tsv_paths]
    say = log or (lambda line: None)
    change_points: dict[str, list[int]] = {}
    seconds: dict[str, float] = {}
    if method == "bparhmm":
        def sweeps(done: int, total: int, log_probability: np.ndarray) -> None:
            say(f"bparhmm sweep {done}/{total} ({time.perf_counter() - started:.0f} s): joint log p per chain "
                + " ".join(f"{value:.1f}" for value in log_probability))

        model = BetaProcessARHMM(iterations=settings.bparhmm_iterations, chains=settings.chains, seed=settings.seed,
                                 progress_every=settings.progress_every, progress=sweeps)
        fit = _segment(model, demos, [demo.position for demo in demos], change_points, seconds)
        extra: dict = {"best_chain": fit.best_chain, "behaviours_used": int(fit.features.any(0).sum()),
                       "log_probability": _thinned(fit.log_probability)}
        params = {"iterations": model.iterations, "chains": model.chains, "max_behaviours": model.max_behaviours,
                  "alpha": model.alpha, "gamma": model.gamma, "kappa": model.kappa,
                  "prior_precision": model.prior_precision, "noise_scale": model.noise_scale, "seed": model.seed}
    else:
        half = protocol.half_window(PROBS_LOCMIN_WINDOW_S)
        extra = {"subjects": {}}
        for subject in sorted({subject_of(d.name) for d in demos}):
            group = [d for d in demos if subject_of(d.name) == subject]
            probs = _probs(settings, subject, say)
            series = [CandidateSeries(d.position, local_minima(d.speed, half)) for d in group]
            subject_fit = _segment(probs, group, series, change_points, seconds)
            extra["subjects"][subject] = {"demos": [d.name for d in group], "iterations": subject_fit.iterations,
                                          "log_likelihood": subject_fit.log_likelihood,
                                          "restart_log_likelihoods": subject_fit.restart_log_likelihoods,
                                          "candidates": int(sum(len(c.candidates) for c in series))}
        params = {"primitives": probs.primitives, "n_basis": probs.n_basis, "max_iterations": probs.max_iterations,
                  "tolerance": probs.tolerance, "max_span": probs.max_span, "restarts": probs.restarts,
                  "seed": probs.seed}
    results = []
    for i, demo in enumerate(demos, start=1):
        results.append(_result(demo, change_points[demo.name], protocol, seconds[demo.name]))
        if progress is not None:
            progress(i, len(demos), results[-1])
    return demos_report(method, False, protocol, results, params=params, started=started,
                        locmin_window_s=PROBS_LOCMIN_WINDOW_S if method == "probs" else None,
                        extra={"settings": asdict(settings), method: extra})


def _probs(settings: BatchSettings, subject: str, say: Callable[[str], None]) -> ProbabilisticSegmentation:
    """ProbS for one subject's demonstrations, saying how its EM goes."""
    from vmci_stream.batch_baselines.probs import ProbabilisticSegmentation

    def iterations(restart: int, done: int, total: int, log_likelihood: float) -> None:
        if done % 10 == 0 or done == 1:
            say(f"probs {subject} restart {restart + 1}/{model.restarts}, EM iteration {done}/{total}: "
                f"log-likelihood {log_likelihood:.1f}")

    model = ProbabilisticSegmentation(max_iterations=settings.probs_iterations, seed=settings.seed,
                                      progress=iterations)
    return model
