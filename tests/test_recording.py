from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from foxglove_reading import assert_foxglove_reads
from vmci_services.cli import main as vmci
from vmci_stream.errors import FileFormatError
from vmci_stream.io.labels import read_labels
from vmci_stream.io.qtm_tsv import read_tsv
from vmci_stream.io.recording.reader import read_recording
from vmci_stream.io.recording.writer import RecordingWriter
from vmci_stream.wire.frames import MocapFrame
from vmci_stream.wire.messages import EndOfStream, Labels


def test_import_keeps_every_value_and_label(dataset_dir: Path, tmp_path: Path) -> None:
    tsv = dataset_dir / "subject2_run1.tsv"
    output = tmp_path / "demo.mcap"
    assert vmci(["import", str(tsv), "-o", str(output), "--rig", "lab"]) == 0
    recording = read_recording(output)
    assert not recording.truncated and recording.skipped == 0
    source = read_tsv(tsv)
    frames = recording.frames()
    assert [f.frame_number for f in frames] == source.frame_numbers.tolist()
    assert [f.time_ns / 1e9 for f in frames] == source.time_s.tolist()
    hand = np.array([f.markers["Hand top"] for f in frames])
    np.testing.assert_array_equal(hand, source.marker("Hand top"))
    assert {f.rig for f in frames} == {"lab"} and frames[0].rate_hz == 60.0
    (labels,) = recording.labels()
    assert labels.first_frame == source.frame_numbers[0] and labels.demo == "subject2_run1"
    truth = read_labels(dataset_dir / "subject2_run1_manually_segmented.json")
    assert [(s.start_frame, s.end_frame, s.label) for s in labels.segments] == [
        (s.start_frame, s.end_frame, s.label) for s in truth]
    assert recording.messages[0].message == labels
    assert recording.messages[-1].message == EndOfStream(rig="lab", demo="subject2_run1", frames=len(frames))


def test_imported_channels_parse_in_foxglove(dataset_dir: Path, tmp_path: Path) -> None:
    output = tmp_path / "demo.mcap"
    assert vmci(["import", str(dataset_dir / "subject2_run3.tsv"), "-o", str(output), "--markers", "Hand top",
                 "--json-only"]) == 0
    with output.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    topics = {channel.topic for channel in summary.channels.values()}
    assert topics == {"vmci/rig1/frames", "vmci/rig1/labels"}
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        assert json.loads(schema.data)["$schema"].startswith("https://json-schema.org/")
    assert set(read_recording(output).frames()[0].markers) == {"Hand top"}
    assert_foxglove_reads(output, {"vmci/rig1/frames", "vmci/rig1/labels"})


def frame(i: int) -> MocapFrame:
    hand = (math.nan,) * 3 if i % 50 == 7 else (float(i), 2.5 * i, -1.0)
    return MocapFrame(rig="r", frame_number=i, time_ns=i * 2_000_000, rate_hz=500.0, markers={"Hand top": hand})


def test_truncated_file_gives_every_whole_chunk(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    with RecordingWriter(path, chunk_bytes=4096) as writer:
        for i in range(2000):
            writer.write(frame(i), i * 2_000_000)
    data = path.read_bytes()
    complete = read_recording(path)
    assert not complete.truncated and len(complete.frames()) == 2000
    previous = -1
    for cut in (len(data) // 3, len(data) // 2, len(data) - 100, len(data) - 2):
        damaged = tmp_path / f"cut{cut}.mcap"
        damaged.write_bytes(data[:cut])
        recovered = read_recording(damaged)
        assert recovered.truncated and recovered.problem
        frames = recovered.frames()
        assert [f.frame_number for f in frames] == list(range(len(frames)))
        assert len(frames) >= previous
        previous = len(frames)
    # A 4 KiB chunk holds ~40 frames: a cut in the middle of the file loses only the chunk it hits.
    recovered_half = read_recording(tmp_path / f"cut{len(data) // 2}.mcap")
    assert len(recovered_half.frames()) > 800


def test_crashed_writer_loses_at_most_the_chunk_in_progress(tmp_path: Path) -> None:
    path = tmp_path / "crash.mcap"
    script = f"""
import os, math
from vmci_stream.io.recording.writer import RecordingWriter
from vmci_stream.wire.frames import MocapFrame
writer = RecordingWriter({str(path)!r}, chunk_bytes=1 << 20)
for i in range(300):
    writer.write(MocapFrame(rig="r", frame_number=i, time_ns=i, markers={{"Hand top": (1.0, 2.0, 3.0)}}), i)
    if i == 199:
        writer.flush()
os._exit(3)  # no close, no finish: as if the process was killed
"""
    result = subprocess.run([sys.executable, "-c", script], timeout=60)
    assert result.returncode == 3
    recovered = read_recording(path)
    assert recovered.truncated
    assert [f.frame_number for f in recovered.frames()] == list(range(200))


def test_not_an_mcap_file_is_named(tmp_path: Path) -> None:
    bogus = tmp_path / "bogus.mcap"
    bogus.write_text("hello")
    with pytest.raises(FileFormatError, match="bogus.mcap: not an MCAP file"):
        read_recording(bogus)
    with pytest.raises(FileFormatError, match="cannot read"):
        read_recording(tmp_path / "missing.mcap")


def test_import_reports_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    tsv = tmp_path / "broken.tsv"
    tsv.write_text("not a tsv\n")
    assert vmci(["import", str(tsv), "-o", str(tmp_path / "x.mcap")]) == 2
    assert "broken.tsv" in capsys.readouterr().err


def test_labels_survive_and_other_messages_keep_their_topics(tmp_path: Path) -> None:
    path = tmp_path / "mixed.mcap"
    labels = Labels(rig="r", demo="d", rate_hz=500.0, first_frame=0, segments=[])
    with RecordingWriter(path) as writer:
        writer.write(labels, 0)
        writer.write(frame(1), 1)
        writer.write(EndOfStream(rig="r", frames=1), 2, topic="vmci/r/segments")
    recording = read_recording(path)
    assert [(m.topic, type(m.message).__name__) for m in recording.messages] == [
        ("vmci/r/labels", "Labels"), ("vmci/r/frames", "MocapFrame"), ("vmci/r/segments", "EndOfStream")]
    assert read_recording(path, topics=["vmci/r/labels"]).labels() == [labels]


def test_one_flipped_bit_ends_the_readable_part_and_a_recording_that_yields_nothing_is_an_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from vmci_stream.io.recording.reader import DEFAULT_RECORDING

    data = DEFAULT_RECORDING.read_bytes()
    early = bytearray(data)
    early[2000] ^= 1  # inside the first chunk: every CRC-checked chunk after it is unreachable front to back
    (tmp_path / "early.mcap").write_bytes(early)
    with pytest.raises(FileFormatError, match="early.mcap: no message is readable.*CRCValidationError"):
        read_recording(tmp_path / "early.mcap")
    assert vmci(["replay", str(tmp_path / "early.mcap"), "--wait", "0.1"]) == 2
    assert "no message is readable" in capsys.readouterr().err

    path = tmp_path / "chunks.mcap"
    with RecordingWriter(path, chunk_bytes=4096) as writer:
        for i in range(2000):
            writer.write(frame(i), i * 2_000_000)
    late = bytearray(path.read_bytes())
    late[len(late) // 2] ^= 1
    (tmp_path / "late.mcap").write_bytes(late)
    recovered = read_recording(tmp_path / "late.mcap")
    frames = [f.frame_number for f in recovered.frames()]
    assert recovered.truncated and "CRCValidationError" in (recovered.problem or "")
    assert len(frames) > 800 and frames == list(range(len(frames)))  # a prefix (all of it when the bit hit an
    # index, which the data-section CRC still reports), nothing changed


def test_replaying_a_recording_without_frames_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "labels_only.mcap"
    with RecordingWriter(path) as writer:
        writer.write(Labels(rig="r", demo="d", rate_hz=60.0, first_frame=0, segments=[]), 0)
    assert vmci(["replay", str(path), "--wait", "0.1"]) == 2
    assert "labels_only.mcap: no frames to replay" in capsys.readouterr().err


def test_import_stamps_the_recording_with_the_measurement_wall_clock(
    dataset_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The TSV's TIME_STAMP (2015-11-12, 11:44:43 for subject2_run1) plus each frame's Time is the MCAP log time:
    Foxglove's timeline shows the day it was recorded, not 1970. The frames keep their own times."""
    from datetime import datetime, timezone

    tsv = dataset_dir / "subject2_run1.tsv"
    source = read_tsv(tsv)
    assert source.measurement_start == datetime(2015, 11, 12, 11, 44, 43)
    start_ns = int(datetime(2015, 11, 12, 11, 44, 43, tzinfo=timezone.utc).timestamp()) * 10**9
    for zone, offset_h in (("UTC", 0), ("Europe/Berlin", 1)):  # Berlin is UTC+1 in November
        output = tmp_path / f"{offset_h}.mcap"
        assert vmci(["import", str(tsv), "-o", str(output), "--time-zone", zone]) == 0
        recording = read_recording(output)
        first = start_ns - offset_h * 3600 * 10**9 + round(source.time_s[0] * 1e9)
        assert recording.messages[0].log_time_ns == first  # the labels, at the first frame
        frames = [item for item in recording.messages if isinstance(item.message, MocapFrame)]
        assert [item.log_time_ns - item.message.time_ns for item in frames] == [first - frames[0].message.time_ns] * len(frames)
        assert [item.message.time_ns for item in frames] == [round(t * 1e9) for t in source.time_s]
    assert vmci(["import", str(tsv), "-o", str(tmp_path / "x.mcap"), "--time-zone", "Mars/Olympus"]) == 2
    assert "unknown time zone 'Mars/Olympus'" in capsys.readouterr().err
    broken = tmp_path / "broken_stamp.tsv"
    broken.write_text(tsv.read_text().replace("2015-11-12, 11:44:43", "yesterday"))
    with pytest.raises(FileFormatError, match="broken_stamp.tsv, line 8: TIME_STAMP should be"):
        read_tsv(broken)


def test_with_the_foxglove_extra_a_recording_shows_markers_speed_and_events(
    dataset_dir: Path, tmp_path: Path
) -> None:
    from foxglove_reading import protobuf_class
    from vmci_stream.io.foxglove_channels import FoxgloveChannels
    from vmci_stream.wire.messages import SegmentEvent

    output = tmp_path / "shown.mcap"
    assert vmci(["import", str(dataset_dir / "subject2_run1.tsv"), "-o", str(output)]) == 0
    assert_foxglove_reads(output, {"vmci/rig1/markers", "vmci/rig1/transforms", "vmci/rig1/hand_speed"})
    recording = read_recording(output)
    assert recording.skipped == 0 and recording.views > 0  # the views do not disturb a reader of vmci messages
    frames = recording.frames()
    with output.open("rb") as stream:
        shown = [(schema, message) for schema, channel, message in make_reader(stream).iter_messages(
            topics=["vmci/rig1/markers", "vmci/rig1/hand_speed"], log_time_order=False)]
    scenes = [(schema, m) for schema, m in shown if schema.name == "foxglove.SceneUpdate"]
    assert len(frames) // 2 <= len(scenes) <= len(frames)  # 60 Hz frames, scenes at most 50 Hz
    schema, first = scenes[0]
    (entity,) = protobuf_class(schema).FromString(first.data).entities
    hand = frames[0].markers["Hand top"]
    positions = [(s.pose.position.x, s.pose.position.y, s.pose.position.z) for s in entity.spheres]
    assert len(positions) == len(frames[0].markers) and entity.frame_id == "qualisys"
    assert min(math.dist(p, [c / 1e3 for c in hand]) for p in positions) < 1e-9  # the hand, in metres
    speeds = [json.loads(m.data)["speed_mm_s"] for schema, m in shown if schema.name == "vmci.view.hand_speed"]
    assert len(speeds) == len(frames) - 1 and 100 < max(speeds) < 5000  # a reach, in mm/s

    # Recorded events go to Foxglove's log panel.
    path = tmp_path / "events.mcap"
    events = [SegmentEvent(rig="r", sequence=i, epoch=0, status="final", sample_index=10 * i, time_s=i / 2,
                           segment_start_index=0, segment_start_s=0.0, segment_end_index=10 * i,
                           segment_end_s=i / 2, centre=2, posterior=0.9, forced=i == 2, emitted_at_s=i / 2 + 0.3,
                           detection_delay_s=0.3, sample_rate_hz=20.0, trigger_frame_number=i,
                           processing_latency_ms=1.0) for i in range(1, 4)]
    with RecordingWriter(path) as writer:
        view = FoxgloveChannels(writer)
        for i, event in enumerate(events):
            writer.write(event, i)
            view.add(event, i)
    assert_foxglove_reads(path, {"vmci/r/log"})
    with path.open("rb") as stream:
        logs = [protobuf_class(schema).FromString(m.data) for schema, _, m in make_reader(stream).iter_messages(
            topics=["vmci/r/log"])]
    assert [log.message.split(" (")[0] for log in logs] == ["final change point at 0.50 s",
                                                             "final change point at 1.00 s",
                                                             "final change point at 1.50 s"]
    assert [log.level for log in logs] == [2, 3, 2]  # INFO, WARNING for the forced one
