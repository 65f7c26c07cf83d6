"""Naming building blocks (1-NN against a gallery): features, distances, the gallery file, the stream, scoring."""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh

from service_helpers import UNPACED, LoopbackSessions, running, still_running, subscribed, until
from vmci_services.cli import main as vmci
from vmci_services.programs.evaluator import run_live_evaluation
from vmci_services.programs.replay import replay
from vmci_services.programs.serve import SegmenterService, add_arguments as add_serve_arguments, config_with_overrides
from vmci_services.programs.serve import main as serve_main
from vmci_services.transport.zenoh_config import free_loopback_endpoint, wait_listening
from vmci_stream.errors import FileFormatError
from vmci_stream.evaluation.demos import evaluate_demo, evaluate_demos
from vmci_stream.evaluation.label_scores import confusion, label_report
from vmci_stream.events import ChangePoint
from vmci_stream.io.recording.reader import read_recording
from vmci_stream.io.recording.replay import replay_plan
from vmci_stream.labelling.classifier import NearestNeighbour, StreamLabeller
from vmci_stream.labelling.distance import dtw_distances, euclidean_distances
from vmci_stream.labelling.examples import gallery_from_demos
from vmci_stream.labelling.features import trajectory_features
from vmci_stream.labelling.gallery import (
    UNKNOWN, Gallery, GalleryExample, make_gallery, parse_gallery, read_gallery, write_gallery,
)
from vmci_stream.service.config import ServiceConfig
from vmci_stream.service.rig_stream import RigStream
from vmci_stream.stream.pipeline import SegmenterParams
from vmci_stream.stream.history import SampleHistory
from vmci_stream.wire.messages import SegmentEvent, decode_message, encode_message

SUBJECT1_FIRST = [f"subject1_run{r}" for r in (1, 2, 3)]
SUBJECT2 = [f"subject2_run{r}" for r in range(1, 7)]


def textbook_dtw(a: np.ndarray, b: np.ndarray) -> float:
    """The O(n m) recursion cell by cell, as textbooks write it."""
    n, m = len(a), len(b)
    table = np.full((n + 1, m + 1), math.inf)
    table[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            cost = float(np.linalg.norm(a[i - 1] - b[j - 1]))
            table[i, j] = cost + min(table[i - 1, j - 1], table[i - 1, j], table[i, j - 1])
    return table[n, m] / (n + m)


@pytest.mark.parametrize(("n", "examples"), [(2, 1), (5, 7), (16, 18)])
def test_dtw_equals_the_textbook_recursion(n: int, examples: int) -> None:
    rng = np.random.default_rng(n)
    query, gallery = rng.normal(0, 300, (n, 3)), rng.normal(0, 300, (examples, n, 3))
    expected = [textbook_dtw(query, example) for example in gallery]
    assert dtw_distances(query, gallery) == pytest.approx(expected, rel=1e-12, abs=1e-9)


def test_dtw_forgives_timing_that_euclidean_does_not() -> None:
    times = np.linspace(0, 1, 16)
    reach = np.stack([600 * times, np.zeros(16), np.zeros(16)], axis=1)
    late = np.stack([600 * times**3, np.zeros(16), np.zeros(16)], axis=1)  # same path, slow start
    assert dtw_distances(reach, late[None])[0] < 0.5 * euclidean_distances(reach, late[None])[0]


def test_features_are_relative_to_the_start_and_resampled_over_the_segment() -> None:
    positions = np.array([[10.0, 20, 30], [20, 20, 30], [40, 20, 30], [70, 20, 30]])
    features = trajectory_features(positions, points=4)
    assert features[0].tolist() == [0.0, 0.0, 0.0] and features[-1].tolist() == [60.0, 0.0, 0.0]
    assert features.shape == (4, 3)
    with pytest.raises(ValueError):
        trajectory_features(positions[:1])


def two_class_gallery() -> Gallery:
    def line(x: float, y: float) -> np.ndarray:
        return np.array([[0.0, 0, 0], [x, y, 0]])

    return make_gallery([GalleryExample("reach_left", "d", 0, 9, line(-300, 0)),
                         GalleryExample("reach_right", "d", 9, 20, line(300, 0)),
                         GalleryExample("lift", "d", 20, 30, line(0, 300))], "euclidean", 2, 20.0)


def test_a_segment_unlike_every_example_is_unknown_and_the_nearest_class_is_its_runner_up() -> None:
    classifier = NearestNeighbour(two_class_gallery())
    near = classifier.classify(np.array([[0.0, 0, 0], [280, 30, 0]]))
    assert (near.label, near.runner_up) == ("reach_right", "lift") and near.label_distance < near.runner_up_distance
    far = classifier.classify(np.array([[0.0, 0, 0], [0, 0, 2000]]))
    assert far.label == UNKNOWN and far.runner_up in classifier.classes
    assert far.label_distance == far.runner_up_distance > classifier.gallery.threshold_mm


def test_the_stream_labeller_names_each_segment_from_the_previous_final_change_point() -> None:
    history = SampleHistory(64)
    for k in range(40):  # right until sample 20, then up
        history.append(np.array([min(k, 20) * 15.0, max(0, k - 20) * 15.0, 0.0]))
    labeller = StreamLabeller(NearestNeighbour(two_class_gallery()), history, max_segment_samples=30)

    def point(status: str, k: int) -> ChangePoint:
        return ChangePoint(status, k, k / 20, 0, 0.0, 2, 0.9, k / 20 + 0.3)  # type: ignore[arg-type]

    assert labeller.label(point("tentative", 20)).label == "reach_right"
    assert labeller.label(point("retracted", 20)) is None
    assert labeller.label(point("final", 20)).label == "reach_right"
    assert labeller.label(point("final", 39)).label == "lift"  # from 20, not from 0


@pytest.fixture(scope="module")
def subject1_gallery(dataset_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("gallery") / "subject1.json"
    assert vmci(["gallery", "-o", str(path), "--per-class", "1",
                 *(str(dataset_dir / f"{demo}.tsv") for demo in SUBJECT1_FIRST)]) == 0
    return path


def test_the_gallery_keeps_the_first_k_of_each_class_in_the_order_given(dataset_dir: Path, tmp_path: Path) -> None:
    paths = [dataset_dir / f"{demo}.tsv" for demo in SUBJECT1_FIRST]
    gallery = gallery_from_demos(paths, per_class=2)
    assert gallery.classes == sorted(["approach_forward", "move_obj_table", "move_to_rest_right", "approach_right",
                                      "move_obj_shelf", "move_to_rest_down"])
    for name in gallery.classes:
        demos = [e.demo for e in gallery.examples if e.label == name]
        assert demos == ["subject1_run1", "subject1_run2"], name  # each demo holds every class once
    write_gallery(tmp_path / "g.json", gallery)
    again = read_gallery(tmp_path / "g.json")
    assert again.threshold_mm == gallery.threshold_mm and again.classes == gallery.classes
    assert all(np.array_equal(a.features, b.features) for a, b in zip(again.examples, gallery.examples))


def valid_payload() -> dict:
    return two_class_gallery().as_dict()


@pytest.mark.parametrize(("change", "problem"), [
    (lambda p: p.update(kind="labels"), "not a gallery"),
    (lambda p: p.update(distance="cosine"), "distance"),
    (lambda p: p.update(points=1), "points"),
    (lambda p: p.update(threshold_mm=-1), "threshold_mm"),
    (lambda p: p.update(extra=1), "unknown fields"),
    (lambda p: p["examples"][0].update(label="unknown"), "class"),
    (lambda p: p["examples"][0].update(label="Bad Name\n"), "class"),
    (lambda p: p["examples"][0].update(label="reach_left_part"), "class"),
    (lambda p: p["examples"][0].update(features=[[0, 0, 0]]), "features"),
    (lambda p: p["examples"][0].update(features=[[0, 0, 0], [1, 2]]), "features"),
    (lambda p: p["examples"][0].update(features=[[0, 0, 0], [1e9, 0, 0]]), "features"),
    (lambda p: p["examples"][0].update(features=[[5, 0, 0], [1, 0, 0]]), "features"),
    (lambda p: p["examples"][0].update(features=[[0, 0, 0], ["1", 0, 0]]), "features"),
    (lambda p: p["examples"][0].update(start_index=9, end_index=3), "start_index"),
    (lambda p: p.update(examples=[p["examples"][0], {**p["examples"][0], "start_index": 1}]), "at least 2 classes"),
    (lambda p: p.update(examples="all"), "examples"),
    (lambda p: p.update(examples=p["examples"] * 400), "examples"),
    (lambda p: p.update(points=65), "points"),
])
def test_hostile_gallery_files_are_refused_naming_the_problem(change: Callable[[dict], None], problem: str) -> None:
    payload = valid_payload()
    change(payload)
    with pytest.raises(FileFormatError, match=problem):
        parse_gallery(payload, "g.json")


@pytest.mark.parametrize("text", ['{"kind": "vmci_gallery", "threshold_mm": NaN}', "[1, 2", "\xff"])
def test_unreadable_gallery_files_exit_2_with_the_reason_on_stderr(
    text: str, dataset_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "g.json"
    path.write_bytes(text.encode("latin-1"))
    assert vmci(["evaluate", "--gallery", str(path), str(dataset_dir / "subject2_run1.tsv")]) == 2
    assert "g.json" in capsys.readouterr().err


def test_a_gallery_file_too_large_is_refused_before_it_is_read(tmp_path: Path) -> None:
    path = tmp_path / "g.json"
    with path.open("wb") as f:
        f.truncate((16 << 20) + 1)
    with pytest.raises(FileFormatError, match="bytes"):
        read_gallery(path)


def test_a_gallery_of_another_rate_is_refused(subject1_gallery: Path, dataset_dir: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    assert vmci(["evaluate", "--rate", "30", "--gallery", str(subject1_gallery),
                 str(dataset_dir / "subject2_run1.tsv")]) == 2
    assert "vmci gallery --rate 30" in capsys.readouterr().err


def test_subject1_gallery_names_subject2_building_blocks(subject1_gallery: Path, dataset_dir: Path,
                                                         tmp_path: Path) -> None:
    """The issue's acceptance: one example per class from subject 1, scored on every subject-2 demo."""
    report_path = tmp_path / "report.json"
    assert vmci(["evaluate", "--gallery", str(subject1_gallery), "--json", str(report_path),
                 *(str(dataset_dir / f"{demo}.tsv") for demo in SUBJECT2)]) == 0
    labels = json.loads(report_path.read_text())["labels"]
    assert labels["true_segments"] == 36  # six building blocks in each of six demos
    assert labels["accuracy_true_segments"] >= 0.90
    assert labels["accuracy_detected_segments"] >= 0.85
    assert sum(map(sum, (row.values() for row in labels["confusion"].values()))) == labels["detected_segments_scored"]


def test_without_a_gallery_the_report_and_events_carry_no_names(dataset_dir: Path) -> None:
    report = evaluate_demos([dataset_dir / "subject2_run1.tsv"])
    assert "labels" not in report and "labels" not in report["demos"][0]
    event = SegmentEvent.from_change_point(ChangePoint("final", 12, 0.6, 0, 0.0, 2, 0.9, 0.9), rig="r", sequence=0,
                                           epoch=0, sample_rate_hz=20.0, trigger_frame_number=1,
                                           processing_latency_ms=0.1)
    assert "label" not in json.loads(encode_message(event))
    named = msgspec.structs.replace(event, label="lift", label_distance=1.0, runner_up="reach",
                                    runner_up_distance=2.0)
    assert decode_message(encode_message(named)) == named


def test_label_scores_count_unknown_as_a_wrong_name() -> None:
    report = label_report([("reach", "reach"), ("lift", UNKNOWN)], [("reach", "lift")], ["reach", "lift"])
    assert report["accuracy_true_segments"] == 0.5 and report["accuracy_detected_segments"] == 0.0
    assert confusion([("lift", UNKNOWN)], ["lift"]) == {"lift": {"lift": 0, UNKNOWN: 1}}


async def test_serve_with_a_gallery_names_segments_as_evaluate_does(
    subject1_gallery: Path, dataset_dir: Path, tmp_path: Path, sessions: LoopbackSessions
) -> None:
    endpoint = free_loopback_endpoint()
    server = sessions([endpoint], [])
    client, evaluator_session = sessions(connect=[endpoint]), sessions(connect=[endpoint])
    gallery = read_gallery(subject1_gallery)
    # The service takes rig lab alone, the evaluator every rig: a probe of another rig matches the evaluator's
    # subscriptions only.
    service = SegmenterService(server, ServiceConfig(unpaced_rigs=UNPACED, rigs=["lab"], gallery=str(subject1_gallery)), gallery)
    received: list[SegmentEvent] = []
    ends: list[object] = []

    def on_segment(sample: zenoh.Sample) -> None:
        message = decode_message(sample.payload.to_bytes())
        (received if isinstance(message, SegmentEvent) else ends).append(message)

    subscriber = client.declare_subscriber("vmci/lab/segments", on_segment)
    demos = SUBJECT2[:3]
    evaluator_ready = asyncio.Event()
    output = tmp_path / "evaluation"
    async with running(service):
        await subscribed(client, "vmci/lab/frames")  # the service's: nobody else takes frames yet
        evaluation = asyncio.create_task(run_live_evaluation(
            evaluator_session, demos=len(demos), ready=evaluator_ready, timeout_s=120, output_dir=output,
            gallery=gallery))
        await asyncio.wait_for(evaluator_ready.wait(), 10)
        await subscribed(client, "vmci/probe/frames")
        await subscribed(server, "vmci/probe/segments")
        for demo in demos:
            mcap = tmp_path / f"{demo}.mcap"
            assert vmci(["import", str(dataset_dir / f"{demo}.tsv"), "-o", str(mcap)]) == 0
            await replay(client, replay_plan(read_recording(mcap), rig="lab"), speed=math.inf,
                         wait_for=("frames", "labels"))
        try:
            await until(lambda: sum(getattr(m, "kind", "") == "end_of_stream" for m in ends) == len(demos), 60)
        except TimeoutError:
            pytest.fail(f"waited 60 s for the service's end of {len(demos)} streams on vmci/lab/segments")
        live = await evaluation
    subscriber.undeclare()
    # The live evaluator scores the names the events carried as `vmci evaluate --gallery` scores its own.
    offline = evaluate_demos([dataset_dir / f"{demo}.tsv" for demo in demos], gallery=gallery)["labels"]
    summary = live.summary()["labels"]
    assert summary["accuracy_detected_segments"] == pytest.approx(offline["accuracy_detected_segments"])
    assert summary["accuracy_true_segments"] == pytest.approx(offline["accuracy_true_segments"])
    assert summary["true_segments"] == offline["true_segments"] == 6 * len(demos)
    assert summary["macro_f1"] == pytest.approx(offline["macro_f1"])
    assert summary["detected_segments_scored"] == offline["detected_segments_scored"]
    assert all(Path(r.confusion_plot).stat().st_size > 1000 for r in live.reports)
    assert (output / "confusion.png").stat().st_size > 1000
    for epoch, demo in enumerate(demos):
        expected = evaluate_demo(dataset_dir / f"{demo}.tsv", gallery=gallery).labels["detected_segments"]
        got = [e for e in received if e.epoch == epoch and e.status == "final"]
        assert [e.sample_index for e in got] == [d["end_index"] for d in expected], demo
        assert [(e.label, e.label_distance, e.runner_up, e.runner_up_distance) for e in got] == [
            (d["label"], d["label_distance"], d["runner_up"], d["runner_up_distance"]) for d in expected], demo
        assert all(e.label is not None for e in got), demo


def test_tentative_events_carry_a_provisional_name_and_retracted_ones_none(subject1_gallery: Path,
                                                                          dataset_dir: Path, tmp_path: Path) -> None:
    mcap = tmp_path / "demo.mcap"
    assert vmci(["import", str(dataset_dir / "subject2_run4.tsv"), "-o", str(mcap)]) == 0
    params = SegmenterParams(tentative=True, decision_lag_s=None)
    stream = RigStream("lab", params, "Hand top", None, classifier=NearestNeighbour(read_gallery(subject1_gallery)))
    events: list[SegmentEvent] = []
    for item in replay_plan(read_recording(mcap), rig="lab").items:
        outcome = stream.handle(item.payload, time.perf_counter_ns())
        events += outcome.events
    by_status = {status: [e for e in events if e.status == status] for status in ("final", "tentative", "retracted")}
    assert by_status["tentative"] and by_status["final"]
    assert all(e.label is not None and e.runner_up is not None for e in by_status["tentative"] + by_status["final"])
    assert all(e.label is None for e in by_status["retracted"])


async def test_the_vmci_serve_program_with_gallery_names_a_replayed_demo_as_evaluate_does(
    subject1_gallery: Path, dataset_dir: Path, tmp_path: Path, sessions: LoopbackSessions
) -> None:
    """The program itself, as a process: `vmci serve --gallery` over loopback Zenoh."""
    endpoint = free_loopback_endpoint()
    process = subprocess.Popen([sys.executable, "-m", "vmci_services.cli", "serve", "--gallery", str(subject1_gallery),
                                "--listen", endpoint, "--rig", "lab", "--unpaced-rig", "lab"], stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    try:
        wait_listening(endpoint, 30.0, check=still_running(process))
        client = sessions(connect=[endpoint])
        received: list[object] = []
        def on_segment(sample: zenoh.Sample) -> None:
            received.append(decode_message(sample.payload.to_bytes()))

        subscriber = client.declare_subscriber("vmci/lab/segments", on_segment)
        mcap = tmp_path / "demo.mcap"
        assert vmci(["import", str(dataset_dir / "subject2_run5.tsv"), "-o", str(mcap)]) == 0
        await replay(client, replay_plan(read_recording(mcap), rig="lab"), speed=math.inf, wait_s=20.0)
        try:
            await until(lambda: any(getattr(m, "kind", "") == "end_of_stream" for m in received), 60)
        except TimeoutError:
            pytest.fail("waited 60 s for vmci serve's end of stream on vmci/lab/segments")
        subscriber.undeclare()
    finally:
        process.terminate()
        process.wait(timeout=15)
    expected = evaluate_demo(dataset_dir / "subject2_run5.tsv", gallery=read_gallery(subject1_gallery))
    got = [m for m in received if isinstance(m, SegmentEvent) and m.status == "final"]
    assert [(e.sample_index, e.label, e.label_distance, e.runner_up, e.runner_up_distance) for e in got] == [
        (d["end_index"], d["label"], d["label_distance"], d["runner_up"], d["runner_up_distance"])
        for d in expected.labels["detected_segments"]]
