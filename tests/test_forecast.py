"""The forecast of each building block's end: causal, without effect on the change points, scored as documented."""

from __future__ import annotations

import json
import math
from pathlib import Path

import msgspec
import numpy as np
import pytest

from vmci_services.cli import main as vmci
from vmci_stream.errors import InputError
from vmci_stream.evaluation.forecast_scores import (
    ForecastPick,
    by_lead,
    fit_interval_scale,
    forecast_report,
    labelled_times_s,
    pick_forecasts,
)
from vmci_stream.events import EndForecast
from vmci_stream.io.labels import LabelSegment
from vmci_stream.io.qtm_tsv import HAND_MARKER, read_tsv
from vmci_stream.model.engine import VmciSegmenter
from vmci_stream.model.evidence import RegressionPrior
from vmci_stream.model.forecast import ForecastParams
from vmci_stream.model.hypotheses import ModelPriors
from vmci_stream.params import SegmenterParams
from vmci_stream.service.rig_stream import Outcome, RigStream
from vmci_stream.stream.pipeline import StreamSegmenter, segment
from vmci_stream.wire.foxglove_rules import schema_problems
from vmci_stream.wire.frames import MocapFrame, encode_frame
from vmci_stream.wire.keys import CHANNELS, forecasts_key
from vmci_stream.wire.messages import SegmentEvent, SegmentForecast, decode_message, encode_message
from vmci_stream.wire.published import USUAL_CHANNEL
from vmci_stream.wire.schemas import SCHEMA_DIR, schema_of

DEMOS = ("subject1_run2", "subject2_run4")
MANY_PEAKS = tuple(k / 40 for k in range(1, 40))


def _frames(dataset_dir: Path, demo: str) -> tuple[np.ndarray, np.ndarray, float]:
    recording = read_tsv(dataset_dir / f"{demo}.tsv")
    return recording.time_s, recording.marker(HAND_MARKER), recording.rate_hz


def _forecasts_per_frame(time_s: np.ndarray, hand: np.ndarray, rate_hz: float) -> list[list[EndForecast]]:
    segmenter = StreamSegmenter(source_rate_hz=rate_hz, forecast=ForecastParams())
    per_frame = []
    for t, position in zip(time_s, hand):
        segmenter.push(float(t), position)
        per_frame.append(list(segmenter.forecasts))
    return per_frame


@pytest.mark.parametrize("demo", DEMOS)
def test_a_forecast_uses_no_sample_after_the_one_it_is_published_at(dataset_dir: Path, demo: str) -> None:
    time_s, hand, rate_hz = _frames(dataset_dir, demo)
    full = _forecasts_per_frame(time_s, hand, rate_hz)
    assert sum(map(len, full)) > 50
    for cut in (len(time_s) // 3, len(time_s) // 2, 2 * len(time_s) // 3):
        # Everything after the cut replaced by another movement: what was forecast by the cut cannot change.
        other = hand.copy()
        other[cut:] = hand[cut:][::-1] + np.array([80.0, -40.0, 20.0])
        changed = _forecasts_per_frame(time_s, other, rate_hz)
        assert changed[:cut] == full[:cut], cut
        assert changed[cut:] != full[cut:]
        truncated = _forecasts_per_frame(time_s[:cut], hand[:cut], rate_hz)
        assert truncated == full[:cut], cut
    # Each is issued at a sample the stream had when it came out: of this frame's time or earlier.
    for t, forecasts in zip(time_s, full):
        for forecast in forecasts:
            assert forecast.issued_at_s <= t + 1e-9
            # (A segment the MAP began after its movement's peak starts at its own fastest sample.)
            assert forecast.segment_start_s <= forecast.peak_s < forecast.issued_at_s <= forecast.lower_s
            assert forecast.lower_s <= forecast.end_s <= forecast.upper_s


@pytest.mark.parametrize("priors", ["physical", "warmup"])
def test_the_change_points_are_the_same_with_and_without_forecasts(dataset_dir: Path, priors: str) -> None:
    params = SegmenterParams(priors=priors)
    for demo in DEMOS:
        time_s, hand, rate_hz = _frames(dataset_dir, demo)
        without = segment(time_s, hand, params, source_rate_hz=rate_hz)
        with_forecasts = segment(time_s, hand, params, source_rate_hz=rate_hz, forecast=ForecastParams())
        assert with_forecasts.events == without.events and with_forecasts.change_points == without.change_points
        assert len(with_forecasts.forecasts) > 20 and not without.forecasts


def test_without_forecast_settings_nothing_is_forecast_and_the_state_is_the_same(dataset_dir: Path) -> None:
    time_s, hand, rate_hz = _frames(dataset_dir, DEMOS[0])
    plain = StreamSegmenter(source_rate_hz=rate_hz)
    forecasting = StreamSegmenter(source_rate_hz=rate_hz, forecast=ForecastParams())
    most = 0
    for t, position in zip(time_s, hand):
        plain.push(float(t), position)
        forecasting.push(float(t), position)
        assert not plain.forecasts
        most = max(most, len(forecasting.forecasts))
    # One per engine step at most, and only the latest push's kept: the forecasts hold no history.
    assert most == 1 and plain.state_bytes == forecasting.state_bytes
    assert plain._engine is not None and plain._engine.forecast_end() is None


def _run(engine: VmciSegmenter, speed: np.ndarray) -> list[EndForecast | None]:
    """``speed`` (normalised, per sample) through ``engine`` at 20 Hz along x; the forecast after each sample."""
    forecasts = []
    for k, (v, x) in enumerate(zip(speed, np.cumsum(speed))):
        engine.update(0.05 * k, np.array([x, 0.0, 0.0]), float(v))
        forecasts.append(engine.forecast_end())
    return forecasts


def test_a_service_behind_its_stream_skips_the_forecasts_a_waiting_payload_supersedes(dataset_dir: Path) -> None:
    time_s, hand, rate_hz = _frames(dataset_dir, DEMOS[1])
    payloads = [encode_frame(MocapFrame(rig="rig", frame_number=i, time_ns=round(t * 1e9), rate_hz=rate_hz,
                                        markers={HAND_MARKER: tuple(p)})) for i, (t, p) in enumerate(zip(time_s, hand))]
    keeping, skipping = (RigStream("rig", SegmenterParams(), HAND_MARKER, None, run_id=0) for _ in range(2))
    kept, skipped = [], []
    for i, payload in enumerate(payloads):
        kept.append(keeping.handle(payload, 0))
        skipped.append(skipping.handle(payload, 0, forecast=i % 2 == 0))  # every other payload "behind"
    def forecasts(outcomes: list[Outcome], which: range) -> list[SegmentForecast]:
        return [f for i in which for part in outcomes[i].in_order() for f in part.forecasts]
    def events(outcomes: list[Outcome]) -> list[SegmentEvent]:
        return [e for o in outcomes for part in o.in_order() for e in part.events]
    assert forecasts(kept, range(0, len(payloads), 2)) == forecasts(skipped, range(0, len(payloads), 2))
    assert not forecasts(skipped, range(1, len(payloads), 2)) and forecasts(kept, range(1, len(payloads), 2))
    assert [msgspec.structs.replace(e, processing_latency_ms=0.0) for e in events(kept)] == [
        msgspec.structs.replace(e, processing_latency_ms=0.0) for e in events(skipped)]


def _bell_engine(**changes: object) -> VmciSegmenter:
    priors = ModelPriors(RegressionPrior(100 * np.eye(3), 5.0, np.eye(3)),
                         RegressionPrior(16 * np.eye(2), 3.0, 0.04 * np.eye(1)))
    return VmciSegmenter(priors, forecast=ForecastParams(**changes).settings(rate_hz=20.0, speed_per_mm_s=1 / 300))


def test_a_clean_bell_is_forecast_to_end_where_it_ends_once_its_peak_has_passed() -> None:
    u = np.linspace(0.0, 1.0, 31)  # a 1.5 s minimum-jerk reach at 20 Hz, peak 1200 mm/s at 0.75 s, after rest
    speed = np.concatenate([np.zeros(10), 64 * u**2 * (1 - u) ** 2])
    forecasts = _run(_bell_engine(), speed[:36])
    peak = 10 + 15
    assert all(f is None for f in forecasts[: peak + 2])  # not before the peak is 0.1 s old
    for f in forecasts[peak + 4 :]:
        assert f is not None
        assert f.peak_s == pytest.approx(0.05 * peak) and f.segment_start_s == pytest.approx(0.05 * 10)
        assert f.end_s == pytest.approx(2.0, abs=0.05) and f.lower_s < 2.0 < f.upper_s
        assert f.probability == 0.8
    # The interval is the posterior's widened by interval_scale, about the same end.
    wide, tight = forecasts[-1], _run(_bell_engine(interval_scale=1.0), speed[:36])[-1]
    assert wide is not None and tight is not None and tight.end_s == wide.end_s
    assert wide.upper_s - wide.end_s == pytest.approx(ForecastParams().interval_scale * (tight.upper_s - tight.end_s))


def test_a_slow_or_too_long_segment_gets_no_forecast() -> None:
    u = np.linspace(0.0, 1.0, 31)
    bell = 64 * u**2 * (1 - u) ** 2
    assert _run(_bell_engine(), 0.3 * bell[:28])[-1] is not None  # a peak of 360 mm/s ...
    assert _run(_bell_engine(min_peak_speed_mm_s=400.0), 0.3 * bell[:28])[-1] is None  # ... below a floor of 400
    assert _run(_bell_engine(longest_s=1.0), bell[:28])[-1] is None  # the open segment has lasted 1.35 s


def test_forecast_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="interval_scale"):
        ForecastParams(interval_scale=0.5)
    with pytest.raises(ValueError, match="probability"):
        ForecastParams(probability=1.0)
    with pytest.raises(InputError, match="speed model"):
        StreamSegmenter(SegmenterParams(method="mci"), source_rate_hz=60.0, forecast=ForecastParams())
    with pytest.raises(InputError, match="online"):
        segment(np.arange(10) / 60, np.zeros((10, 3)), source_rate_hz=60.0, reference=True, forecast=ForecastParams())
    # The bell table grows with the square of its samples: a setting is input, and may not cost gigabytes.
    with pytest.raises(InputError, match="MiB"):
        StreamSegmenter(SegmenterParams(rate_hz=250.0), source_rate_hz=500.0, forecast=ForecastParams())
    with pytest.raises(InputError, match="MiB"):
        StreamSegmenter(source_rate_hz=60.0, forecast=ForecastParams(longest_s=20.0, horizon_s=10.0, peaks=MANY_PEAKS))
    # The service forecasts where it can, and segments at any rate all the same.
    assert RigStream("rig", SegmenterParams(rate_hz=250.0), HAND_MARKER, 500.0).forecast is None
    assert RigStream("rig", SegmenterParams(), HAND_MARKER, 500.0).forecast == ForecastParams()
    assert RigStream("rig", SegmenterParams(method="mci"), HAND_MARKER, 500.0).forecast is None


def test_vmci_evaluate_refuses_bad_forecast_settings(dataset_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    demo = str(dataset_dir / f"{DEMOS[0]}.tsv")
    for settings, message in ((["nope=1"], "unknown field `nope`"), (["peaks=[1.5]"], "peaks"),
                              (["longest_s=20", "horizon_s=10", f"peaks={list(MANY_PEAKS)}"], "MiB")):
        assert vmci(["evaluate", demo, *(f"--forecast={setting}" for setting in settings)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("vmci evaluate: ") and message in err and "Traceback" not in err


def _forecast(issued: float, end: float, lower: float, upper: float) -> EndForecast:
    return EndForecast(sample_index=int(issued * 20), issued_at_s=issued, segment_start_index=0, segment_start_s=0.0,
                       peak_s=issued - 0.1, end_s=end, lower_s=lower, upper_s=upper, probability=0.8)


def test_the_forecast_block_on_a_hand_computed_case() -> None:
    # Labelled boundaries at 1, 2 and 3 s: the block [1, 2] ends at 2 s, [2, 3] at 3 s (the sequence's last is
    # not scored). Forecasts, oldest first:
    forecasts = [
        _forecast(0.95, 9.0, 8.0, 10.0),  # before the boundary at 1 s: about another block, never scored
        _forecast(1.70, 2.10, 1.90, 2.30),  # 0.3 s before 2 s
        _forecast(1.80, 1.95, 1.90, 2.00),  # 0.2 s before 2 s: at the lead exactly, it counts
        _forecast(1.85, 2.40, 2.20, 2.60),  # 0.15 s before
        _forecast(2.75, 3.20, 3.05, 3.10),  # 0.25 s before 3 s: its interval misses
    ]
    picks = pick_forecasts(forecasts, ends_s=[2.0, 3.0], boundaries_s=[1.0, 2.0, 3.0, 3.5], leads_s=(0.1, 0.2, 0.3))
    table = {(p.boundary_s, p.lead_s): (p.issued_at_s, p.error_s, p.covered) for p in picks}
    assert table[(2.0, 0.1)] == (1.85, pytest.approx(0.40), False)
    assert table[(2.0, 0.2)] == (1.80, pytest.approx(-0.05), True)
    assert table[(2.0, 0.3)] == (1.70, pytest.approx(0.10), True)
    assert table[(3.0, 0.1)] == table[(3.0, 0.2)] == (2.75, pytest.approx(0.20), False)
    assert table[(3.0, 0.3)] == (None, None, False)  # nothing was issued 0.3 s before 3 s after 2 s
    summary = by_lead(picks, (0.1, 0.2, 0.3))
    assert summary["0.2"] == {"labels": 2, "forecasts": 2, "median_abs_error_s": pytest.approx(0.125),
                              "median_error_s": pytest.approx(0.075), "coverage": 0.5}
    assert summary["0.3"] == {"labels": 2, "forecasts": 1, "median_abs_error_s": pytest.approx(0.10),
                              "median_error_s": pytest.approx(0.10), "coverage": 1.0}
    # The widening that covers 80 % at 0.2 s: the 3 s pick's lower end, 0.15 s below 3.2, must reach 3.0: x 4/3.
    assert fit_interval_scale([p for p in picks if p.lead_s == 0.2], 0.8) == pytest.approx(4 / 3, rel=0.01)
    assert fit_interval_scale([ForecastPick(1.0, 0.2)], 0.8) is None


def test_the_block_is_reported_per_subject_and_leave_one_subject_out() -> None:
    def pick(boundary: float, end: float, half_width: float) -> ForecastPick:
        return ForecastPick(boundary, 0.2, boundary - 0.2, end, end - half_width, end + half_width)

    # Subject a's labels lie 0.1 s from the forecast ends, b's 0.3 s; every posterior interval is +-0.1 s.
    posterior = {"a": [pick(2.0, 2.1, 0.1), pick(4.0, 3.9, 0.1)], "b": [pick(2.0, 2.3, 0.1), pick(5.0, 4.7, 0.1)]}
    report = forecast_report(posterior, [p for picks in posterior.values() for p in picks], interval_scale=2.0,
                             probability=0.8, params={}, leads_s=(0.2,))
    assert report["by_subject"]["a"]["0.2"]["coverage"] == 1.0 and report["by_subject"]["b"]["0.2"]["coverage"] == 0
    assert report["by_lead"]["0.2"]["median_abs_error_s"] == pytest.approx(0.2)
    assert report["fitted_interval_scale"] == pytest.approx(3.0, rel=0.01)
    # Fitted on a alone (x 1 covers it), b is missed; fitted on b (x 3), a is covered.
    assert report["held_out"]["a"]["interval_scale"] == pytest.approx(3.0, rel=0.01)
    assert report["held_out"]["a"]["by_lead"]["0.2"]["coverage"] == 1.0
    assert report["held_out"]["b"]["interval_scale"] == 1.0
    assert report["held_out"]["b"]["by_lead"]["0.2"]["coverage"] == 0.0
    assert report["all_boundaries"] == report["by_lead"]


def test_the_labelled_ends_are_the_blocks_ends_but_the_sequences_last() -> None:
    segments = [LabelSegment(10, 20, "reach"), LabelSegment(20, 30, "place"), LabelSegment(35, 50, "back"),
                LabelSegment(10, 30, "whole")]
    frames = np.arange(10, 60)
    ends, boundaries = labelled_times_s(segments, frames, frames / 10.0)
    assert boundaries == [1.0, 2.0, 3.0, 3.5, 5.0]
    assert ends == [2.0, 3.0]  # 35 starts a block after a gap; 50 ends the sequence


def test_the_forecast_message_has_a_key_a_channel_and_a_schema_foxglove_reads() -> None:
    assert "forecasts" in CHANNELS and forecasts_key("lab") == "vmci/lab/forecasts"
    assert USUAL_CHANNEL["segment_forecast"] == "forecasts"
    schema = json.loads((SCHEMA_DIR / "segment_forecast.schema.json").read_text(encoding="utf-8"))
    assert schema == schema_of(SegmentForecast) and schema_problems(schema) == []
    message = SegmentForecast.from_forecast(_forecast(1.8, 1.95, 1.9, 2.0), rig="lab", epoch=2, run_id=7,
                                            sample_rate_hz=20.0, trigger_frame_number=108)
    assert decode_message(encode_message(message)) == message
    assert b"wall_time_ns" not in encode_message(message)  # absent, not null


def test_vmci_evaluate_json_has_the_forecast_block(dataset_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert vmci(["evaluate", *(str(dataset_dir / f"{demo}.tsv") for demo in DEMOS), "--json", "-"]) == 0
    report = json.loads(capsys.readouterr().out)
    block = report["forecast"]
    assert block["leads_s"] == [0.1, 0.2, 0.3] and block["interval_scale"] == ForecastParams().interval_scale
    assert set(block["by_subject"]) == {"subject1", "subject2"} == set(block["held_out"])
    for lead in ("0.1", "0.2", "0.3"):
        figures = block["by_lead"][lead]
        assert 0 < figures["forecasts"] <= figures["labels"]
        assert 0 <= figures["median_abs_error_s"] < 1 and 0 <= figures["coverage"] <= 1
    picks = [pick for demo in report["demos"] for pick in demo["forecast_picks"]]
    assert len(picks) == 3 * sum(block["by_subject"][s]["0.2"]["labels"] for s in block["by_subject"])
    assert all(math.isfinite(p["end_s"]) for p in picks if p["end_s"] is not None)
    locmin = json.loads(_evaluate_json(dataset_dir, capsys, "--method", "locmin"))
    assert "forecast" not in locmin


def _evaluate_json(dataset_dir: Path, capsys: pytest.CaptureFixture[str], *options: str) -> str:
    assert vmci(["evaluate", str(dataset_dir / f"{DEMOS[0]}.tsv"), "--json", "-", *options]) == 0
    return capsys.readouterr().out
