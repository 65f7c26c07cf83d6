"""Segment labelled demonstrations and score them with the paper protocol (``vmci evaluate``)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Literal

import msgspec
import numpy as np

from vmci_stream.errors import InputError
from vmci_stream.evaluation.batch import BatchSettings, evaluate_batch_demos
from vmci_stream.evaluation.forecast_scores import ForecastPick, labelled_times_s, pick_forecasts
from vmci_stream.evaluation.label_scores import label_report, overlapped_class
from vmci_stream.evaluation.occlusion import occlusion_mask
from vmci_stream.evaluation.report import DemoResult, EvaluationProtocol, demos_report, score_change_points
from vmci_stream.evaluation.resampled import resample_labels, resample_recording
from vmci_stream.evaluation.scoring import delay_summary, ground_truth_indices, inner
from vmci_stream.events import ChangePoint
from vmci_stream.io.labels import labels_path_for, read_labels
from vmci_stream.io.qtm_tsv import read_tsv
from vmci_stream.labelling.classifier import NearestNeighbour, StreamLabeller
from vmci_stream.labelling.examples import read_labelled_demo
from vmci_stream.labelling.gallery import UNKNOWN, Gallery
from vmci_stream.model.baselines import LocalMinimumDetector
from vmci_stream.model.reference import paper_speed
from vmci_stream.params import SegmenterParams
from vmci_stream.segmenters import run_online
from vmci_stream.stream.history import SampleHistory
from vmci_stream.stream.pipeline import segment
from vmci_stream.stream.signal import decimation_factor, rate_ratio, sampled_frames

Method = Literal["vmci", "mci", "locmin", "bparhmm", "probs"]


def _check_gallery_method(gallery: Gallery | None, method: str, online: bool) -> None:
    """Names come from the online segmenter's closed segments: a gallery with any other method is refused."""
    if gallery is not None and (method not in ("vmci", "mci") or not online):
        raise InputError(f"naming building blocks (a gallery) needs the online segmenter: --method vmci or mci, "
                         f"without --offline (got {method}{'' if online else ', offline'})")


def _check_occlusion_method(protocol: EvaluationProtocol, method: str) -> None:
    """Occluded frames are NaN, which only the online segmenter's signal path takes (as the service does)."""
    if protocol.occlusion is not None and method not in ("vmci", "mci"):
        raise InputError(f"occlusion (--occlude) needs a method that takes occluded frames: vmci or mci, not {method}")


def evaluate_demo(
    tsv_path: str | Path,
    method: Method = "vmci",
    *,
    online: bool = True,
    protocol: EvaluationProtocol = EvaluationProtocol(),
    compare_exact: bool = False,
    gallery: Gallery | None = None,
    resample_to_hz: float | None = None,
) -> DemoResult:
    """Segment one demonstration (labels from ``<stem>_manually_segmented.json`` beside it) and score it.

    vMCI and MCI run with ``protocol.params``. ``compare_exact`` also runs the same preprocessing with
    the particle filter off, to tell whether the filter kept the exact MAP segmentation. With a
    ``gallery``, the building blocks are named as well (online vMCI or MCI only: it names what the
    stream emits). With ``resample_to_hz``, the demonstration (its hand marker) and its labels are first
    resampled to that capture rate (:mod:`vmci_stream.evaluation.resampled`).
    """
    _check_gallery_method(gallery, method, online)
    started = time.perf_counter()
    tsv_path = Path(tsv_path)
    recording = read_tsv(tsv_path)
    labels = read_labels(labels_path_for(tsv_path))
    if resample_to_hz is not None:
        captured_hz = recording.rate_hz
        recording = resample_recording(recording, resample_to_hz, (protocol.hand_marker,))
        labels = resample_labels(labels, captured_hz, resample_to_hz)
    hand = recording.marker(protocol.hand_marker)
    occluded = None
    if protocol.occlusion is not None:
        _check_occlusion_method(protocol, method)
        hidden = occlusion_mask(len(hand), recording.rate_hz, protocol.occlusion, protocol.occlusion_seed,
                                tsv_path.name)
        hand = np.where(hidden[:, None], np.nan, hand)
        occluded = {"frames": len(hidden), "hidden": int(hidden.sum()),
                    "bursts": int(np.count_nonzero(np.diff(hidden.astype(np.int8)) == 1))}
    factor = decimation_factor(recording.rate_hz, protocol.rate_hz)
    truth = ground_truth_indices(labels, int(recording.frame_numbers[0]), factor)
    params = protocol.params
    delays: dict[int, float] = {}
    exact_change_points: list[int] | None = None
    announced: list[ChangePoint] = []
    retracted = 0
    picks: tuple[list[ForecastPick], list[ForecastPick]] | None = None
    if method == "locmin":
        picked = sampled_frames(rate_ratio(recording.rate_hz, protocol.rate_hz), len(recording.time_s))
        times, positions = recording.time_s[picked], hand[picked]
        speed = paper_speed(times, positions)
        half = protocol.half_window(protocol.locmin_window_s)
        hits = run_online(LocalMinimumDetector(half), speed.tolist())
        samples = len(times)
        detected = [k for k in hits if 0 < k < samples - 1]
        change_points = [0, *detected, samples - 1]
        delays = {k: half / protocol.rate_hz for k in detected}
    else:
        params = params.replace(method=method)
        # Naming needs the segments' hand positions: the whole stream's are kept (the labeller itself
        # looks back no further than vmci serve's history holds).
        keep = int(len(recording.time_s) // factor) + 1 if gallery is not None else 0
        # The posterior's own intervals: the report widens them (and fits the widening leave-one-subject-out).
        forecast = protocol.forecast.replace(interval_scale=1.0) if (
            protocol.forecast is not None and online and method == "vmci") else None
        result = segment(recording.time_s, hand, params, source_rate_hz=recording.rate_hz, reference=not online,
                         keep_samples=keep, forecast=forecast)
        if forecast is not None:
            ends, boundaries = labelled_times_s(labels, recording.frame_numbers, recording.time_s)
            picks = (pick_forecasts(result.forecasts, ends_s=ends, boundaries_s=boundaries),
                     pick_forecasts(result.forecasts, ends_s=boundaries[1:-1], boundaries_s=boundaries))
        samples = result.samples
        change_points = result.change_points
        detected = inner(change_points)
        if online:
            delays = {cp.sample_index: cp.detection_delay_s for cp in result.events if cp.status == "final"}
        else:  # whole-recording preprocessing: nothing is decided before the recording has ended
            delays = {k: float(result.time_s[-1] - result.time_s[k]) for k in detected}
        if online:
            announced = [cp for cp in result.events if cp.status == "tentative"]
            retracted = sum(cp.status == "retracted" for cp in result.events)
        if compare_exact and params.particles is not None:
            exact = params.replace(particles=None)
            exact_change_points = segment(recording.time_s, hand, exact, source_rate_hz=recording.rate_hz,
                                          reference=not online).change_points
    decision_delays = [delays[k] for k in detected]
    scored = score_change_points(change_points, truth, decision_delays, protocol)
    score = scored.score
    matched_delays = [delays[d] for d, _ in score.matches if d in delays] if online else []
    # How early a true positive was first announced: the first tentative within the shortest segment of it.
    reach = params.min_segment_samples
    tentative_delays = []
    for d, _ in score.matches if announced else []:
        near = [cp for cp in announced if abs(cp.sample_index - d) <= reach]
        if near:
            tentative_delays.append(min(cp.emitted_at_s for cp in near) - result.time_s[d])
    named = None
    if gallery is not None:
        # With a gallery, segment() above kept the stream's hand positions (keep_samples).
        assert result.history is not None
        named = name_segments(tsv_path, result.events, result.history, gallery, params, protocol)
    return DemoResult(tsv_path.stem, samples, change_points, truth, score, matched_delays,
                      time.perf_counter() - started, exact_change_points, tentative_delays, retracted,
                      decision_delays, scored.f1_at_delay, scored.f1_at_deadline, scored.label_delays_s, named,
                      occluded, *(picks or (None, None)))


def name_segments(tsv_path: Path, events: list[ChangePoint], history: SampleHistory, gallery: Gallery,
                  params: SegmenterParams, protocol: EvaluationProtocol) -> dict:
    """The labelled segments classified, and each final segment named as ``vmci serve`` names it.

    ``true_segments``: ``[true class, predicted]`` per labelled building block;
    ``detected_segments``: per final event the segment it closed, its name and the class of the
    labelled span it overlaps most (``truth``, None when not scored).
    """
    classifier = NearestNeighbour(gallery)
    demo = read_labelled_demo(tsv_path, protocol.hand_marker, protocol.rate_hz)
    true_segments = [[span.label, classifier.classify(demo.positions(span)).label] for span in demo.building_blocks()]
    labeller = StreamLabeller(classifier, history, params.max_segment_samples)
    detected = []
    start = 0
    for point in events:
        label = labeller.label(point)
        if point.status != "final":
            continue
        entry: dict[str, object] = {"start_index": start, "end_index": point.sample_index,
                                    "truth": overlapped_class(start, point.sample_index, demo.spans)}
        if label is not None:
            entry.update(label=label.label, label_distance=label.label_distance, runner_up=label.runner_up,
                         runner_up_distance=label.runner_up_distance)
        detected.append(entry)
        start = point.sample_index
    return {"true_segments": true_segments, "detected_segments": detected}


def evaluate_demos(
    tsv_paths: Sequence[str | Path],
    method: Method = "vmci",
    *,
    online: bool = True,
    protocol: EvaluationProtocol = EvaluationProtocol(),
    progress: Callable[[int, int, DemoResult], None] | None = None,
    compare_exact: bool = False,
    gallery: Gallery | None = None,
    batch: BatchSettings | None = None,
    log: Callable[[str], None] | None = None,
    resample_to_hz: float | None = None,
) -> dict:
    """Evaluate several demonstrations; returns the report of ``vmci evaluate --json``.

    ``bparhmm`` and ``probs`` are batch methods (``evaluation.batch``), run with ``batch``'s settings;
    ``log`` receives their progress lines. ``resample_to_hz`` resamples every demonstration to that capture
    rate first (not the batch methods').
    """
    if method in ("bparhmm", "probs"):
        if resample_to_hz is not None:
            raise InputError(f"resampling the demonstrations is for the online methods, not {method}")
        _check_gallery_method(gallery, method, online)
        _check_occlusion_method(protocol, method)
        return evaluate_batch_demos(tsv_paths, method, settings=batch or BatchSettings(), protocol=protocol,
                                    progress=progress, log=log)
    started = time.perf_counter()
    results = []
    for i, path in enumerate(tsv_paths, start=1):
        result = evaluate_demo(path, method, online=online, protocol=protocol, compare_exact=compare_exact,
                               gallery=gallery, resample_to_hz=resample_to_hz)
        results.append(result)
        if progress is not None:
            progress(i, len(tsv_paths), result)
    params = protocol.params
    vmci_or_mci = method != "locmin"  # the methods that run with the segmenter parameters
    named = [r.labels for r in results if r.labels is not None]  # every result's, with a gallery
    extra = {
        **({"resampled_to_hz": resample_to_hz} if resample_to_hz is not None else {}),
        **({"tentative": {
            "announced_true_positives": sum(len(r.tentative_delays_s) for r in results),
            "true_positives": sum(r.score.tp for r in results),
            "retracted": sum(r.retracted for r in results),
            "delay_s": delay_summary([d for r in results for d in r.tentative_delays_s]),
        }} if online and params.tentative and vmci_or_mci else {}),
        **({"demos_equal_to_exact_map": sum(r.exact_map_change_points == r.change_points for r in results)}
           if compare_exact and vmci_or_mci and params.particles is not None else {}),
        **({"occlusion": {**totals, "hidden_fraction": totals["hidden"] / max(1, totals["frames"])}}
           if (totals := _occlusion_totals(results)) else {}),
        **({"labels": {
            "gallery": {"classes": gallery.classes, "examples": len(gallery.examples), "distance": gallery.distance,
                        "points": gallery.points, "threshold_mm": gallery.threshold_mm},
            **label_report([tuple(pair) for labels in named for pair in labels["true_segments"]],
                           [(d["truth"], d.get("label", UNKNOWN))
                            for labels in named for d in labels["detected_segments"] if d["truth"] is not None],
                           gallery.classes),
        }} if gallery is not None else {}),
    }
    return demos_report(method, online, protocol, results, params=msgspec.to_builtins(params) if vmci_or_mci else None,
                        started=started, locmin_window_s=None if vmci_or_mci else protocol.locmin_window_s,
                        extra=extra)


def _occlusion_totals(results: Sequence[DemoResult]) -> dict[str, int]:
    """The source frames, hidden frames and bursts of every occluded demonstration; empty without occlusion."""
    occluded = [r.occluded for r in results if r.occluded is not None]
    return {key: sum(o[key] for o in occluded) for key in ("frames", "hidden", "bursts")} if occluded else {}


def format_table(report: dict) -> str:
    """A plain-text table of a report, one line per demonstration and the mean."""
    lines = [f"{'demo':<24} {'TP':>3} {'FP':>3} {'FN':>3} {'P':>6} {'R':>6} {'F1':>6}"]
    for demo in report["demos"]:
        lines.append(f"{demo['name']:<24} {demo['tp']:>3} {demo['fp']:>3} {demo['fn']:>3} "
                     f"{demo['precision']:>6.3f} {demo['recall']:>6.3f} {demo['f1']:>6.3f}")
    m = report["mean"]
    lines.append(f"{'mean':<24} {m['tp']:>3.1f} {m['fp']:>3.1f} {m['fn']:>3.1f} "
                 f"{m['precision']:>6.3f} {m['recall']:>6.3f} {m['f1']:>6.3f}")
    delay = report["detection_delay_s"]
    mode = "online (causal)" if report["online"] else "offline (whole-recording preprocessing)"
    lines.append(f"method {report['method']}, {mode}, {report['seconds']:.1f} s")
    if "demos_equal_to_exact_map" in report:
        lines.append(f"particle filter kept the exact MAP segmentation on {report['demos_equal_to_exact_map']}"
                     f" of {len(report['demos'])} demos")
    if delay["median"] is not None:
        lines.append(f"detection delay s: median {delay['median']:.2f}, p90 {delay['p90']:.2f}, max {delay['max']:.2f}")
    if report["f1_at_deadline"]:
        lines.append("F1 of the change points emitted within B s of the labelled boundary: " + ", ".join(
            f"{key} s: {value:.3f}" if key != "inf" else f"any delay: {value:.3f}"
            for key, value in report["f1_at_deadline"].items()))
    label_delay = report["label_delay_s"]
    if label_delay["median"] is not None:
        lines.append(f"emission after the labelled boundary s: median {label_delay['median']:.2f}, p90 "
                     f"{label_delay['p90']:.2f}, max {label_delay['max']:.2f}")
    if report["f1_at_delay"]:
        lines.append("F1 of the change points decided within B s of their reported boundary: " + ", ".join(
            f"{key} s: {value:.3f}" if key != "inf" else f"any delay: {value:.3f}"
            for key, value in report["f1_at_delay"].items()))
    if "labels" in report:
        named = report["labels"]
        gallery = named["gallery"]
        lines.append(f"building blocks named ({gallery['examples']} examples, {gallery['distance']}): "
                     f"accuracy on the labelled segments {_ratio(named['accuracy_true_segments'])}, "
                     f"on the detected segments {_ratio(named['accuracy_detected_segments'])}, "
                     f"macro F1 {named['macro_f1']:.3f}")
    if "forecast" in report:
        lines.append("forecast of each labelled end, s before it: " + ", ".join(
            f"{lead}: |error| {_ratio(f['median_abs_error_s'])} s, interval holds {_ratio(f['coverage'])} "
            f"({f['forecasts']} of {f['labels']})" for lead, f in report["forecast"]["by_lead"].items()))
    if "tentative" in report and report["tentative"]["delay_s"]["median"] is not None:
        t = report["tentative"]
        lines.append(f"tentative: {t['announced_true_positives']} of {t['true_positives']} true positives announced, "
                     f"median {t['delay_s']['median']:.2f} s, p90 {t['delay_s']['p90']:.2f} s; {t['retracted']} retracted")
    return "\n".join(lines)


def _ratio(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"
