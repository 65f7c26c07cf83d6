from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from foxglove_reading import assert_foxglove_reads
from vmci_services.cli import main as vmci
from vmci_services.transport.zenoh_config import free_loopback_endpoint
from vmci_stream.io.recording import recording_parts
from vmci_stream.io.recording.reader import read_recording
from vmci_stream.io.recording.replay import replay_plan
from vmci_stream.io.recording.writer import RecordingWriter
from vmci_stream.sim.default_recording import DEFAULT_RECORDING, DEMO, RIG, SIMULATION, default_demonstration
from vmci_stream.wire.frames import MocapFrame
from vmci_stream.wire.messages import EndOfStream, SegmentEvent


def test_embedded_recording_is_what_its_recipe_makes() -> None:
    recording = read_recording(DEFAULT_RECORDING)
    assert not recording.truncated and DEFAULT_RECORDING.stat().st_size < 4e6
    source, labels = default_demonstration()
    frames = recording.frames()
    assert len(frames) == len(source.time_s) >= 60 * SIMULATION.rate_hz == 60 * 500
    assert {f.rig for f in frames} == {RIG} and frames[0].rate_hz == 500.0
    for name, trajectory in source.markers.items():
        np.testing.assert_array_equal(np.array([f.markers[name] for f in frames]), trajectory)
    assert [f.time_ns for f in frames] == np.round(source.time_s * 1e9).astype(np.int64).tolist()
    (recorded_labels,) = recording.labels()
    assert recorded_labels.demo == DEMO
    assert [(s.start_frame, s.end_frame, s.label) for s in recorded_labels.segments] == [
        (s.start_frame, s.end_frame, s.label) for s in labels]
    assert any(math.isnan(f.markers["Hand top"][0]) for f in frames), "the demo should show occlusion gaps"
    assert_foxglove_reads(DEFAULT_RECORDING, {f"vmci/{RIG}/frames", f"vmci/{RIG}/labels"})


def test_demo_replays_segments_and_scores_the_embedded_recording(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Bounded: a lost end of stream fails in a minute, naming the rig and key it waited on (issue 15).
    code = vmci(["demo", "--max", "--timeout", "60", "--output", str(tmp_path)])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert re.match(r"demo: Zenoh listening on (tcp/127\.0\.0\.1:\d+) \(vmci record --connect \1 ", out)
    assert f"{RIG} {DEMO}: F1 " in out and "37500 segmented, 0 dropped, 0 rejected" in out
    assert "event latency, frame arrival to publication (ms): p50" in out
    summary = json.loads((tmp_path / "summary.json").read_text())
    (report,) = summary["reports"]
    assert report["demo"] == DEMO and report["events"] > 20 and report["score"]["f1"] > 0.4
    png = Path(report["plot"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((tmp_path / f"{RIG}_{DEMO}.json").read_text())["truth"] == report["truth"]


def test_demo_tells_frames_the_recording_lacks_from_frames_the_service_dropped(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    recording = read_recording(DEFAULT_RECORDING)
    path = tmp_path / "with_a_hole.mcap"
    with RecordingWriter(path) as writer:
        for recorded in recording.messages[:6000]:
            message = recorded.message
            if not (isinstance(message, MocapFrame) and 3000 <= message.frame_number < 3040):  # as QTM loses frames
                writer.write(message, recorded.log_time_ns, topic=recorded.topic)
    assert replay_plan(read_recording(path)).frame_number_holes == 40
    assert vmci(["demo", str(path), "--max", "--output", str(tmp_path / "out")]) == 0
    assert "40 dropped (40 of them missing from the recording)" in capsys.readouterr().out


def test_demo_names_a_missing_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert vmci(["demo", str(tmp_path / "nope.mcap")]) == 2
    assert "nope.mcap" in capsys.readouterr().err


def test_a_recorder_connected_to_the_endpoint_the_demo_prints_records_the_demo(tmp_path: Path) -> None:
    source = read_recording(DEFAULT_RECORDING)
    short = tmp_path / "short.mcap"
    with RecordingWriter(short) as writer:  # the labels and the first 4 s: enough for a few events
        for recorded in source.messages[:2001]:
            writer.write(recorded.message, recorded.log_time_ns, topic=recorded.topic)
    endpoint = free_loopback_endpoint()
    vmci_command = [sys.executable, "-m", "vmci_services.cli"]
    demo = subprocess.Popen([*vmci_command, "demo", str(short), "--max", "--listen", endpoint, "--recorders", "1",
                             "--output", str(tmp_path / "out")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert demo.stdout is not None
        first = demo.stdout.readline()
        assert first == (f"demo: Zenoh listening on {endpoint} (vmci record --connect {endpoint} -o demo.mcap; "
                         f"vmci view --connect {endpoint})\n")
        output = tmp_path / "demo.mcap"
        record = subprocess.run([*vmci_command, "record", "--connect", endpoint, "-o", str(output), "--ends", "1"],
                                capture_output=True, text=True, timeout=120, check=False)
        out, err = demo.communicate(timeout=120)
    finally:
        demo.kill()
    assert record.returncode == 0, record.stderr
    assert demo.returncode == 0, err
    (part,) = recording_parts(output)  # vmci record splits into parts: a short demo is one
    recording = read_recording(part)
    assert recording.labels() == source.labels()
    assert [f.frame_number for f in recording.frames()] == [f.frame_number for f in read_recording(short).frames()]
    assert {item.topic for item in recording.of_type(EndOfStream)} == {f"vmci/{RIG}/frames", f"vmci/{RIG}/segments"}
    scored = re.search(r"\((\d+) events\)", out)
    assert scored and len(recording.of_type(SegmentEvent)) == int(scored.group(1)) > 0
