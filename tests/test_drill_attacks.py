"""``vmci drill --attack NAME --json`` for the attacks of issue 23 beyond the service's own (tests/test_fair_service.py,
tests/test_hostile_service.py and tests/test_session_lockout.py run those): each at a small size, through the real
command, its JSON's fields checked and its verdict recomputed from its figures. What a run must show whatever the
machine's load is asserted too; the CPU and timing limits, which a loaded machine moves, only through the verdict's
logic (the figures in docs/reliability.md come from full-size runs)."""

from __future__ import annotations

import json
import subprocess
import sys
from typing import Any

import pytest

from vmci_stream.bench import drill
from vmci_stream.wire.messages import EvaluatorDrops

VMCI = [sys.executable, "-m", "vmci_services.cli"]


def run(*arguments: str, timeout_s: float = 240) -> dict[str, Any]:
    """``vmci drill ARGUMENTS --json``: its report, with its exit status 0 exactly when it passed."""
    done = subprocess.run([*VMCI, "drill", *arguments, "--json"], capture_output=True, text=True, timeout=timeout_s)
    assert done.returncode in (0, 1) and done.stdout.startswith("{"), done.stderr[-3000:]
    report = json.loads(done.stdout)
    assert (done.returncode == 0) == report["passed"] == (report["failed_checks"] == []), report
    return report


def fields(model: type, report: dict[str, Any]) -> None:
    """Every field of ``model`` in ``report``, and the verdict's two."""
    assert set(model.__struct_fields__) | {"failed_checks", "passed"} == set(report), sorted(report)


def failed(checks: dict[str, bool]) -> list[str]:
    return [name for name, ok in checks.items() if not ok]


@pytest.mark.parametrize("attack,payloads", [("evaluator-junk-rigs", 20_000), ("evaluator-forged-streams", 20_000),
                                             ("evaluator-zero-rate", 2000)])
def test_an_evaluator_flood_leaves_it_bounded_and_still_scoring(attack: str, payloads: int) -> None:
    """The live evaluator scores a good rig's stream, is flooded, and scores the good rig's next stream with all
    its events; its growth stays within the limit; what it dropped or refused is counted."""
    report = run("--attack", attack, "--payloads", str(payloads))
    fields(drill.EvaluatorFloodReport, report)
    assert report["attack"] == attack and report["payloads"] == payloads
    assert report["good_scored_after_flood"] and report["good_events"] == drill.GOOD_EVENTS
    assert report["exit_code"] == 0
    assert report["rss_peak_bytes"] - report["rss_before_bytes"] < drill.MAX_RSS_GROWTH_EVALUATOR_BYTES
    assert {"inbox", "too_many_rigs", "admission_limited", "rigs_abandoned"} <= set(report["dropped"])
    if attack == "evaluator-junk-rigs":
        assert report["flood_report_dropped"] == {}
        # Each junk payload that reached it is counted: refused as no vmci message, or dropped unread from the
        # inbox (on a machine loaded enough to starve the evaluator for Zenoh's 5 s, the link itself may drop some).
        assert 0 < report["dropped"]["undecodable_new_rigs"] + report["dropped"]["inbox"] <= payloads
        assert report["dropped"]["live_rigs"] <= 1
    else:
        assert set(report["flood_report_dropped"]) == set(EvaluatorDrops.__struct_fields__)
    if attack == "evaluator-forged-streams":
        streams = report["flood_report_dropped"]["streams"]
        assert 0 < streams + report["dropped"]["inbox"] <= payloads - 16  # all it got but the 16 kept, or never read
    if attack == "evaluator-zero-rate":
        assert report["frames"] == payloads * drill.FLOOD_FRAMES_PER_PAYLOAD
        assert report["flood_report_dropped"]["points_decimated"] > 0
    assert report["failed_checks"] == failed({
        "rss_peak_bytes": report["rss_peak_bytes"] - report["rss_before_bytes"]
        < drill.MAX_RSS_GROWTH_EVALUATOR_BYTES,
        "rss_after_bytes": report["rss_after_bytes"] - report["rss_before_bytes"]
        < drill.MAX_RSS_GROWTH_EVALUATOR_BYTES,
        "cpu_after_flood": report["cpu_after_flood"] < drill.MAX_CPU_AFTER_EVALUATOR,
        "good_scored_after_flood": report["good_scored_after_flood"],
        "exit_code": report["exit_code"] == 0})


def test_the_view_flood_caps_the_rigs_shown_and_ends_with_a_clean_exit() -> None:
    pytest.importorskip("foxglove")
    report = run("--attack", "view-flood", "--payloads", "3000")
    fields(drill.ViewFloodReport, report)
    assert report["rigs_sent"] == 3000 and report["rigs_shown"] <= report["max_rigs"]
    assert report["good_rig_shown_after_flood"]
    assert report["advertisements"] == 1 and report["channels_advertised"] == report["channels"]
    assert report["advertisement_bytes"] > 0
    assert report["exit_code"] == 0 and not report["traceback"]
    assert report["failed_checks"] == failed({
        "rigs_shown": report["rigs_shown"] <= report["max_rigs"],
        "good_rig_shown_after_flood": report["good_rig_shown_after_flood"],
        "advertisements": report["advertisements"] == 1 and report["channels_advertised"] == report["channels"],
        "rss_peak_bytes": report["rss_peak_bytes"] - report["rss_before_bytes"] < drill.MAX_RSS_GROWTH_VIEW_BYTES,
        "exit_code": report["exit_code"] == 0 and not report["traceback"],
        "exit_s": report["exit_s"] < drill.VIEW_EXIT_S})


def test_the_junk_flood_counts_every_good_frame_segmented_or_dropped() -> None:
    """1-byte payloads on another rig's frames key beside a good rig in real time: whatever Zenoh's shared ring
    or the rigs' queues drop is counted (the good rig's ``dropped``, the junk rig's ``queue_dropped``)."""
    report = run("--attack", "junk-flood", "--seconds", "22", "--flood-seconds", "1")
    fields(drill.JunkFloodReport, report)
    assert report["flood_rig"] == drill.JUNK_RIG and report["flood_payloads"] > 0
    assert report["flood_frames_accepted"] == 0
    assert set(report["flood_rejected"]) <= {"wrong_type"}
    assert report["flood_frames_in"] == sum(report["flood_rejected"].values())
    uncounted = report["frames"] - report["frames_accepted"] - report["good_dropped"]
    assert uncounted == 0, "a good frame neither segmented nor counted as dropped"
    during = report["good_latency_ms_during_flood"]
    assert report["failed_checks"] == failed({
        "good_dropped": report["good_dropped"] == 0,
        "good_frames_uncounted": uncounted == 0,
        "change_points_match_offline": report["change_points_match_offline"],
        "good_latency_ms_during_flood": bool(during) and during[1] <= drill.MAX_GOOD_LATENCY_P99_MS,
        "cpu_after_flood": report["cpu_after_flood"] < drill.MAX_CPU_AFTER_RIG_FLOOD,
        "rss_peak_bytes": report["rss_peak_bytes"] - report["rss_before_bytes"] < drill.MAX_RSS_GROWTH_BYTES})


def test_every_hostile_file_is_refused_in_one_line_within_its_memory() -> None:
    """The hostile files of tests/test_hostile_files.py through the real commands: each exit status, first line of
    stderr, peak RSS and CPU seconds in the JSON."""
    report = run("--attack", "hostile-files")
    assert set(report) == {"files", "wall_s", "failed_checks", "passed"}
    cases = {result["case"]: result for result in report["files"]}
    assert len(cases) == len(report["files"]) >= 14
    for result in report["files"]:
        assert set(result) == set(drill.HostileFileResult.__struct_fields__)
        ok = (result["exit_code"] == result["expected_exit"]
              and (result["expected_exit"] == 0 or (result["stderr_lines"] == 1
                                                    and result["says"] in result["first_stderr_line"]))
              and "Traceback" not in result["first_stderr_line"]
              and result["peak_rss_bytes"] < drill.MAX_HOSTILE_RSS_BYTES and result["cpu_s"] < drill.MAX_HOSTILE_CPU_S)
        assert (result["case"] in report["failed_checks"]) == (not ok), result
        assert result["exit_code"] == result["expected_exit"], result
        assert result["peak_rss_bytes"] < drill.MAX_HOSTILE_RSS_BYTES, result
        assert result["command"].startswith("vmci ") and "vmci-drill-" not in result["first_stderr_line"]
    assert cases["a QTM export with 100 MB of blank lines (vmci import)"]["file_bytes"] > 10**8 - 10**6
    assert cases["MCAP, a zstd chunk that says it holds 1 TB"]["file_bytes"] < 200
