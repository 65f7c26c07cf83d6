from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vmci_services.cli import main as cli_main
from vmci_stream.io.labels import change_point_frames, labels_path_for, read_labels, write_labels
from vmci_stream.io.qtm_tsv import read_tsv, write_tsv
from vmci_stream.sim.simulate import (
    ELBOW_MARKER,
    HAND_MARKER,
    IDLE_LABEL,
    REACH_LABEL,
    SHOULDER_MARKER,
    SimulationParams,
    iter_demonstration_chunks,
    iter_demonstration_labels,
    simulate_demonstration,
)


def test_tsv_and_labels_round_trip(tmp_path: Path) -> None:
    params = SimulationParams(rate_hz=60.0, reaches=4, first_frame=690, occlusion_prob=0.5)
    recording, labels = simulate_demonstration(params, seed=3)
    path = tmp_path / "sim.tsv"
    write_tsv(path, recording)
    write_labels(labels_path_for(path), labels)

    loaded = read_tsv(path)
    assert loaded.rate_hz == 60.0
    assert list(loaded.markers) == [SHOULDER_MARKER, ELBOW_MARKER, HAND_MARKER]
    np.testing.assert_array_equal(loaded.frame_numbers, recording.frame_numbers)
    np.testing.assert_allclose(loaded.time_s, recording.time_s, atol=1e-5)
    for name, positions in recording.markers.items():
        # write_tsv keeps 3 decimals, like QTM.
        np.testing.assert_allclose(loaded.marker(name), positions, atol=5e-4)
        np.testing.assert_array_equal(np.isnan(loaded.marker(name)), np.isnan(positions))
    assert read_labels(labels_path_for(path)) == labels


def test_labels_tile_the_recording_in_qtm_frames() -> None:
    params = SimulationParams(rate_hz=20.0, reaches=6, first_frame=690)
    recording, labels = simulate_demonstration(params, seed=1)
    assert recording.frame_numbers[0] == 690
    assert recording.time_s[0] == pytest.approx(689 / 20.0)
    assert labels[0].start_frame == 690 and labels[-1].end_frame == recording.frame_numbers[-1]
    assert all(a.end_frame == b.start_frame for a, b in zip(labels, labels[1:]))
    assert labels[0].label == labels[-1].label == IDLE_LABEL
    assert sum(s.label == REACH_LABEL for s in labels) == 6
    assert not any(a.label == b.label == IDLE_LABEL for a, b in zip(labels, labels[1:]))
    assert len(change_point_frames(labels)) == len(labels) + 1


@pytest.mark.parametrize("pause_probability", [0.0, 1.0])
def test_pause_probability_sets_pauses_between_reaches(pause_probability: float) -> None:
    params = SimulationParams(reaches=5, pause_probability=pause_probability)
    _, labels = simulate_demonstration(params, seed=0)
    between = [s.label for s in labels[1:-1]]
    expected = [REACH_LABEL] * 5 if pause_probability == 0.0 else [REACH_LABEL, IDLE_LABEL] * 4 + [REACH_LABEL]
    assert between == expected


def test_arm_markers_follow_the_hand() -> None:
    recording, _ = simulate_demonstration(SimulationParams(reaches=5, noise_mm=0.0), seed=0)
    shoulder, elbow = recording.marker(SHOULDER_MARKER), recording.marker(ELBOW_MARKER)
    np.testing.assert_allclose(np.linalg.norm(elbow - shoulder, axis=1), 300.0)
    assert np.ptp(elbow, axis=0).max() > 100.0
    assert np.ptp(shoulder, axis=0).max() < np.ptp(elbow, axis=0).max()


def test_duration_gives_exact_frame_count_and_complete_reaches() -> None:
    params = SimulationParams(rate_hz=500.0, duration_s=60.0)
    recording, labels = simulate_demonstration(params, seed=2)
    assert len(recording.frame_numbers) == 30_000
    assert labels[-1].end_frame == recording.frame_numbers[-1]
    reaches = [s for s in labels if s.label == REACH_LABEL]
    assert 20 < len(reaches) < 100
    assert all(0.6 * 500 - 1 <= s.end_frame - s.start_frame <= 1.6 * 500 + 1 for s in reaches)


def test_same_seed_same_demonstration_other_seed_differs() -> None:
    params = SimulationParams(rate_hz=60.0, reaches=3)
    first, first_labels = simulate_demonstration(params, seed=7)
    again, again_labels = simulate_demonstration(params, seed=7)
    _, other_labels = simulate_demonstration(params, seed=8)
    assert first_labels == again_labels
    for name in first.markers:
        np.testing.assert_array_equal(first.marker(name), again.marker(name))
    assert other_labels != first_labels


@pytest.mark.parametrize("rate_hz", [1.0, 20.0, 60.0, 500.0])
def test_rates_up_to_500_hz_are_accepted(rate_hz: float) -> None:
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=rate_hz, reaches=1), seed=0)
    assert recording.rate_hz == rate_hz
    np.testing.assert_allclose(np.diff(recording.time_s), 1.0 / rate_hz)


@pytest.mark.parametrize("rate_hz", [0.0, -20.0, 500.5, float("nan"), float("inf")])
def test_rate_outside_0_to_500_hz_is_rejected(rate_hz: float) -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        SimulationParams(rate_hz=rate_hz)


@pytest.mark.parametrize(
    ("changes", "name"),
    [
        ({"reaches": 3, "duration_s": 10.0}, "not both"),
        ({"reaches": 0}, "reaches"),
        ({"duration_s": -1.0}, "duration_s"),
        ({"noise_mm": -0.1}, "noise_mm"),
        ({"occlusion_prob": 1.5}, "occlusion_prob"),
        ({"reach_duration_s": (1.6, 0.6)}, "reach_duration_s"),
        ({"reach_amplitude_mm": (150.0, 900.0)}, "reach_amplitude_mm"),
        ({"first_frame": 0}, "first_frame"),
    ],
)
def test_invalid_params_name_the_problem(changes: dict[str, object], name: str) -> None:
    with pytest.raises(ValueError, match=name):
        SimulationParams(**changes)  # type: ignore[arg-type]


def test_hand_speed_within_each_reach_is_one_bell() -> None:
    params = SimulationParams(rate_hz=60.0, reaches=12, noise_mm=0.0, reach_curvature=0.25)
    recording, labels = simulate_demonstration(params, seed=4)
    hand = recording.marker(HAND_MARKER)
    first = recording.frame_numbers[0]
    for reach in (s for s in labels if s.label == REACH_LABEL):
        positions = hand[reach.start_frame - first : reach.end_frame - first + 1]
        speed = np.linalg.norm(np.diff(positions, axis=0), axis=1) * params.rate_hz
        peak = int(np.argmax(speed))
        assert abs((peak + 0.5) / len(speed) - 0.5) < 0.1, reach
        assert speed[0] < 0.1 * speed[peak] and speed[-1] < 0.1 * speed[peak], reach
        # One peak: rising up to it and falling after it, with no dip between.
        assert np.all(np.diff(speed[: peak + 1]) >= 0) and np.all(np.diff(speed[peak:]) <= 0), reach
        amplitude = np.linalg.norm(positions[-1] - positions[0])
        assert 150.0 - 1e-6 <= amplitude <= 500.0 + 1e-6


def test_pauses_hold_nearly_still() -> None:
    params = SimulationParams(rate_hz=60.0, reaches=8, noise_mm=0.0)
    recording, labels = simulate_demonstration(params, seed=5)
    hand = recording.marker(HAND_MARKER)
    first = recording.frame_numbers[0]
    for pause in (s for s in labels if s.label == IDLE_LABEL):
        positions = hand[pause.start_frame - first : pause.end_frame - first + 1]
        assert np.ptp(positions, axis=0).max() < 20.0, pause


def test_occlusion_gaps_are_nan_rows_of_the_hand_only_when_enabled() -> None:
    occluded, _ = simulate_demonstration(SimulationParams(reaches=6, occlusion_prob=1.0), seed=6)
    hand = occluded.marker(HAND_MARKER)
    missing = np.isnan(hand)
    assert missing.any()
    assert np.array_equal(missing.any(axis=1), missing.all(axis=1))
    assert not np.isnan(occluded.marker(ELBOW_MARKER)).any()
    assert not np.isnan(occluded.marker(SHOULDER_MARKER)).any()

    clear, _ = simulate_demonstration(SimulationParams(reaches=6, occlusion_prob=0.0), seed=6)
    assert not any(np.isnan(positions).any() for positions in clear.markers.values())
    # Occlusions come from their own generator: the movements stay the same.
    np.testing.assert_allclose(hand[~missing], clear.marker(HAND_MARKER)[~missing])


def test_chunks_concatenate_to_the_whole_recording() -> None:
    params = SimulationParams(rate_hz=60.0, reaches=10, occlusion_prob=0.5)
    recording, labels = simulate_demonstration(params, seed=9)
    chunks = list(iter_demonstration_chunks(params, seed=9, chunk_s=0.37))
    assert len(chunks) > 10
    times, hands, frames = (np.concatenate(parts) for parts in zip(*chunks))
    np.testing.assert_array_equal(frames, recording.frame_numbers)
    np.testing.assert_array_equal(times, recording.time_s)
    np.testing.assert_array_equal(hands, recording.marker(HAND_MARKER))
    assert list(iter_demonstration_labels(params, seed=9)) == labels


def test_hour_long_stream_in_chunks() -> None:
    params = SimulationParams(rate_hz=20.0, duration_s=3600.0)
    sizes = [len(frames) for _, hand, frames in iter_demonstration_chunks(params, seed=0, chunk_s=60.0)]
    assert sum(sizes) == 72_000 and max(sizes) == 1200
    with pytest.raises(ValueError, match="chunk_s"):
        next(iter_demonstration_chunks(params, seed=0, chunk_s=0.0))


def test_cli_writes_tsv_and_labels(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo.tsv"
    assert cli_main(["simulate", "--reaches", "3", "--rate", "20", "--seed", "2", "--occlusion-prob", "0.3",
                     "-o", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    recording = read_tsv(out)
    labels = read_labels(tmp_path / "demo_manually_segmented.json")
    assert summary == {
        "path": str(out),
        "labels_path": str(tmp_path / "demo_manually_segmented.json"),
        "rate_hz": 20.0,
        "frames": len(recording.frame_numbers),
        "reaches": 3,
        "change_points": len(change_point_frames(labels)),
    }
    assert recording.rate_hz == 20.0
    assert sum(s.label == REACH_LABEL for s in labels) == 3


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--rate", "600"], "rate_hz"),
        (["--seconds", "0"], "duration_s"),
        (["--noise-mm", "-1"], "noise_mm"),
    ],
)
def test_cli_rejects_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str],
                                   message: str) -> None:
    out = tmp_path / "bad.tsv"
    assert cli_main(["simulate", *argv, "-o", str(out)]) == 2
    captured = capsys.readouterr()
    assert message in captured.err and captured.out == ""
    assert not out.exists()


def test_cli_rejects_seconds_with_reaches(tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["simulate", "--seconds", "10", "--reaches", "3", "-o", str(tmp_path / "x.tsv")])
    assert exit_info.value.code == 2


def test_cli_reports_unwritable_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["simulate", "--reaches", "1", "-o", str(tmp_path / "missing" / "x.tsv")]) == 2
    assert "cannot write" in capsys.readouterr().err
