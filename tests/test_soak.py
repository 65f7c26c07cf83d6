"""``vmci soak`` on a short stream through the real path (three processes, loopback Zenoh), and its verdict logic."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from foxglove_reading import assert_foxglove_reads
from vmci_stream.bench.soak import OfflineReference, compare_events, soak_chunks, soak_simulation
from vmci_stream.events import ChangePoint
from vmci_stream.io.recording import recording_parts
from vmci_stream.stream.pipeline import SegmenterParams
from vmci_stream.wire.messages import SegmentEvent, decode_message, encode_message

REQUIRED = {"stream_hours", "rate_hz", "frames", "events", "dropped", "rss_bytes_first_hour", "rss_bytes_end",
            "state_bytes_first_hour", "state_bytes_end", "events_match_offline", "wall_s"}


def soak(tmp_path: Path, *arguments: str) -> tuple[subprocess.CompletedProcess[str], dict[str, object]]:
    report = tmp_path / "soak.json"
    result = subprocess.run([sys.executable, "-m", "vmci_services.cli", "soak", *arguments, "--json", str(report),
                             "--keep", str(tmp_path / "work")], capture_output=True, text=True, timeout=180,
                            check=False)
    return result, json.loads(report.read_text()) if report.exists() else {}


def test_a_few_stream_minutes_through_replayer_zenoh_segmenter_recorder(tmp_path: Path) -> None:
    result, report = soak(tmp_path, "--hours", "0.05")
    assert result.returncode == 0, result.stdout + result.stderr
    assert REQUIRED <= set(report)
    assert report["stream_hours"] == 0.05 and report["rate_hz"] == 60.0
    assert report["frames"] == report["frames_segmented"] == 0.05 * 3600 * 60
    assert report["dropped"] == 0 and report["rejected"] == {} and report["events_lost"] == 0
    assert report["events"] == report["events_published"] == report["events_offline"] > 50
    assert report["events_match_offline"] is True and report["passed"] is True
    assert report["checkpoint_hours"] == 0.025  # half the stream: it is shorter than the first hour
    assert report["rss_bytes_end"] > 50 * 2**20 and abs(report["rss_growth"]) <= 0.10
    assert 0 < report["state_bytes_end"] < 1 << 20 and report["state_bytes_first_hour"] > 0
    # How fast it went is the soak command's figure, not a test's: here only that the report is consistent.
    assert report["wall_s"] > 0 and report["stream_speedup"] == pytest.approx(0.05 * 3600 / report["wall_s"])
    assert "0.05 h of stream at 60 Hz" in result.stdout  # the source rate is stated
    assert "soak: 0.05 of 0.05 stream hours at 60 Hz" in result.stderr  # progress on stderr
    # The recorder's MCAP is the evidence: it is kept with --keep (one part: the stream is short).
    assert recording_parts(tmp_path / "work" / "soak.mcap") == [tmp_path / "work" / "soak.mcap"]
    assert_foxglove_reads(tmp_path / "work" / "soak.mcap", {"vmci/soak/segments"})


def test_the_source_rate_is_configurable(tmp_path: Path) -> None:
    result, report = soak(tmp_path, "--hours", "0.02", "--rate", "100")
    assert result.returncode == 0, result.stdout + result.stderr
    assert report["rate_hz"] == 100.0 and report["frames"] == 0.02 * 3600 * 100
    assert report["events_match_offline"] is True and report["dropped"] == 0


def test_bad_arguments_are_refused_before_anything_starts(tmp_path: Path) -> None:
    result, _ = soak(tmp_path, "--hours", "0.01", "--lead", "0")
    assert result.returncode == 2 and "--lead must be" in result.stderr and result.stdout == ""
    result, _ = soak(tmp_path, "--hours", "0.01", "--rate", "10")  # below the 20 Hz segmentation rate
    assert result.returncode == 2 and "10 Hz" in result.stderr and result.stdout == ""


@pytest.fixture(scope="module")
def offline_points() -> list[ChangePoint]:
    simulation = soak_simulation(2 / 60, 60.0)
    reference = OfflineReference(SegmenterParams(), 60.0)
    for chunk in soak_chunks(simulation, seed=3):
        reference.push(chunk)
    points = reference.finish()
    assert len(points) > 10
    return points


def as_received(points: list[ChangePoint]) -> list[SegmentEvent]:
    """What the recorder holds for these change points: published events, through their JSON."""
    return [decode_message(encode_message(SegmentEvent.from_change_point(
        point, rig="soak", sequence=i, epoch=0, run_id=123, sample_rate_hz=20.0, trigger_frame_number=7 * i,
        processing_latency_ms=0.5))) for i, point in enumerate(points)]


def test_events_match_offline_when_every_field_of_every_change_point_is_equal(
    offline_points: list[ChangePoint],
) -> None:
    comparison = compare_events(as_received(offline_points), offline_points, 20.0)
    assert comparison.match and comparison.live == comparison.offline == len(offline_points)


@pytest.mark.parametrize("damage", ["missing_last", "extra", "swapped", "posterior_ulp", "moved", "status"])
def test_events_do_not_match_offline_after_any_difference(offline_points: list[ChangePoint], damage: str) -> None:
    live = as_received(offline_points)
    where = {"missing_last": len(live) - 1, "extra": len(live), "swapped": 3}.get(damage, 5)
    if damage == "missing_last":
        live.pop()
    elif damage == "extra":
        live.append(live[-1])
    elif damage == "swapped":
        live[3], live[4] = live[4], live[3]
    else:
        point = offline_points[5]
        changed = {"posterior_ulp": dataclasses.replace(point, posterior=math.nextafter(point.posterior, 0.5)),
                   "moved": dataclasses.replace(point, sample_index=point.sample_index + 1),
                   "status": dataclasses.replace(point, status="tentative")}[damage]
        live[5] = as_received([changed])[0]
    comparison = compare_events(live, offline_points, 20.0)
    assert not comparison.match and comparison.first_difference == where
    assert f"event {where}" in comparison.detail
