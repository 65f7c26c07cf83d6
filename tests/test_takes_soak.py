"""``vmci soak --takes``: a short lab day through serve with the recorder and the viewer attached, and the plan,
streams and verdict it is built on."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from vmci_stream.bench.takes import (
    LAB_RIGS, TAKE_ENDINGS, EventLatency, KindCounts, ProcessMemory, TakeResult, TakesReport, offline_change_points, plan_takes,
    rss_reference, take_of_time, take_streams,
)
from vmci_stream.io.recording import recording_parts
from vmci_stream.stream.pipeline import SegmenterParams
from vmci_stream.wire.frames import decode_frames

SHORT_DAY_TAKES = 30


def test_a_short_lab_day_loses_nothing_and_keeps_memory_flat(tmp_path: Path) -> None:
    """30 takes of 2-5 s (every ending, guests coming and going): every take's messages are in the recording's parts,
    the viewer's client gets every channel of every rig in every take, and every take's events are the
    offline path's; no process grows by more than the limit from the reference take to the last."""
    report_path = tmp_path / "takes.json"
    result = subprocess.run([sys.executable, "-m", "vmci_services.cli", "soak", "--takes", str(SHORT_DAY_TAKES),
                             "--take-seconds", "2", "5", "--json", str(report_path), "--keep", str(tmp_path / "work")],
                            capture_output=True, text=True, timeout=600, check=False)
    assert report_path.exists(), result.stdout + result.stderr
    report = json.loads(report_path.read_text())
    results = report["results"]
    assert len(results) == SHORT_DAY_TAKES and Counter(r["ending"] for r in results) == {
        ending: SHORT_DAY_TAKES // len(TAKE_ENDINGS) for ending in TAKE_ENDINGS}
    for take in results:
        assert take["recorded"] == take["published"], take
        assert take["published"]["frames"] > 0 and take["published"]["labels"] == len(take["rigs"])
        assert take["published"]["events"] > 0 and take["published"]["metrics"] > 0
        assert take["view_channels_missing"] == [], take
        assert take["events_match_offline"] and take["recorded_events_match_offline"], take["comparison"]
    assert report["memory_flat"], report["rss_growth_bytes"]
    assert report["passed"] and result.returncode == 0, result.stdout + result.stderr
    # The recorder's file rotated under the load, and the counts above are across its parts.
    assert len(recording_parts(tmp_path / "work" / "takes.mcap")) >= 3
    assert f"takes: {SHORT_DAY_TAKES}/{SHORT_DAY_TAKES}" in result.stderr  # progress, take by take
    assert "passed" in result.stdout


def test_takes_cover_every_ending_and_rigs_that_come_and_go() -> None:
    takes = plan_takes(60, seed=3)
    assert takes == plan_takes(60, seed=3), "a seed gives the same day"
    assert {take.ending for take in takes} == set(TAKE_ENDINGS)
    rigs = [rig for take in takes for rig in take.rigs]
    assert set(LAB_RIGS) <= set(rigs)
    guests = [rig for rig in rigs if rig not in LAB_RIGS]
    assert guests and len(guests) == len(set(guests)), "a guest rig streams in one take only"
    assert all(2.0 <= take.duration_s <= 60.0 for take in takes)
    for take in takes:
        assert take_of_time(takes, take.clock_ns) == take.index
        assert take_of_time(takes, take.clock_ns - 1) == (take.index - 1 if take.index else None)


def test_bad_take_plans_are_refused() -> None:
    with pytest.raises(ValueError, match="at least one take"):
        plan_takes(0, seed=0)
    with pytest.raises(ValueError, match="0 < min <= max"):
        plan_takes(3, seed=0, min_s=5.0, max_s=2.0)


def test_a_restarted_source_numbers_and_clocks_its_frames_from_the_start_again() -> None:
    take = next(take for take in plan_takes(9, seed=1, min_s=2.0, max_s=3.0) if take.ending == "restart")
    for stream in take_streams(take, clock_change_frames=10):
        first, again = stream.parts
        assert first.accepted_from == 0 and again.accepted_from == 9
        head = [next(iter(decode_frames(payload))) for payload in (first.payloads[0], again.payloads[0])]
        assert head[0].frame_number == head[1].frame_number == stream.labels.first_frame
        assert head[0].time_ns == head[1].time_ns == again.time_ns[0] == take.clock_ns
        assert again.time_ns[-1] < first.time_ns[-1] + 10**9 * take.duration_s
        assert stream.frames == len(first.payloads) + len(again.payloads)


def test_the_offline_path_skips_the_frames_the_service_refuses() -> None:
    take = next(take for take in plan_takes(9, seed=1, min_s=4.0, max_s=5.0) if take.ending == "restart")
    again = take_streams(take, clock_change_frames=10)[0].parts[1]
    params = SegmenterParams()
    points = offline_change_points(again, params, take.rate_hz)
    assert points and points[0].time_s * 1e9 >= again.time_ns[again.accepted_from] - 1


def _result(index: int, **changes: object) -> TakeResult:
    counts = KindCounts(frames=10, labels=1, events=3, metrics=2)
    fields = dict(index=index, rigs=["lab1"], ending="end_of_stream", rate_hz=60.0, stream_s=2.0,
                  rss_after=ProcessMemory(serve=50 << 20, view=60 << 20, record=60 << 20), published=counts,
                  recorded=KindCounts(frames=10, labels=1, events=3, metrics=2), viewed=KindCounts(frames=10),
                  view_channels_missing=[], events_offline=2, events_match_offline=True,
                  recorded_events_match_offline=True, comparison="equal", event_latency_ms=EventLatency.of([1.0, 2.0]),
                  stalled=[])
    fields.update(changes)
    return TakeResult(**fields)  # type: ignore[arg-type]


def test_the_verdict_fails_a_lost_message_a_missing_channel_a_different_event_or_growth() -> None:
    def report(*results: TakeResult, growth_mb: int = 0) -> TakesReport:
        grown = ProcessMemory(serve=growth_mb << 20, view=0, record=0)
        return TakesReport(takes=len(results), seed=0, speed=20.0, stalls=[], results=list(results),
                           rss_reference_take=0,
                           rss_growth_bytes=grown, rss_limit_bytes=5 << 20, wall_s=1.0)

    assert report(_result(0), _result(1)).passed
    assert report(_result(0), _result(1, recorded=KindCounts(frames=9, labels=1, events=3, metrics=2))).failed_takes == [1]
    assert report(_result(0, view_channels_missing=["vmci/lab1/metrics"])).failed_takes == [0]
    assert report(_result(0, events_match_offline=False)).failed_takes == [0]
    assert report(_result(0, recorded_events_match_offline=False)).failed_takes == [0]
    stalled = _result(0, stalled=["recorder"], recorded=KindCounts())
    assert report(stalled).passed, "a stalled recorder may miss what it did not read; the events must still come"
    assert report(_result(0, stalled=["recorder"], events_match_offline=False)).failed_takes == [0]
    grown = report(_result(0), growth_mb=6)
    assert not grown.failed_takes and not grown.memory_flat and not grown.passed
    totals = report(_result(0), _result(1)).as_json()["totals"]
    assert totals["published"] == {"frames": 20, "labels": 2, "events": 6, "metrics": 4}


def test_memory_is_first_measured_after_take_20_or_mid_run() -> None:
    assert rss_reference(500) == 19 and rss_reference(40) == 19 and rss_reference(30) == 15
