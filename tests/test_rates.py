"""Any capture rate at or above the segmentation rate: 125, 150 and 250 Hz as well as the integer multiples.

The sampling instants between two frames come from the same anti-aliasing filter as on an integer ratio,
interpolated between the filtered frames around them (checked against scipy's filter on the whole signal); the
resampler is causal and its state bounded; a 250 Hz stream goes through the real service path over loopback
Zenoh; impossible rates are still refused, each with a message that says why.
"""

from __future__ import annotations

import asyncio
import json
import math
import pickle
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import zenoh
from scipy import signal as scipy_signal

from vmci_services.programs.serve import SegmenterService
from vmci_stream.errors import InputError
from vmci_stream.evaluation.resampled import resample_recording
from vmci_stream.io.qtm_tsv import HAND_MARKER, read_tsv, write_tsv
from vmci_stream.params import SegmenterParams
from vmci_stream.service.config import ServiceConfig
from vmci_stream.service.rig_stream import RigStream
from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration
from vmci_stream.stream.pipeline import StreamSegmenter, segment
from vmci_stream.stream.signal import Downsampler, rate_ratio, sample_positions, sampled_frames
from vmci_stream.wire.frames import FrameBatcher, encode_frame_values, frames_per_message
from vmci_stream.wire.messages import EndOfStream, SegmentEvent, decode_message, encode_message

from service_helpers import UNPACED, LoopbackSessions, running, subscribed, until

RATES = [125.0, 150.0, 250.0]


def _walk(frames: int, seed: int = 0) -> np.ndarray:
    """A hand that wanders smoothly (mm), frames x 3."""
    steps = np.random.default_rng(seed).normal(0.0, 1.0, (frames, 3))
    return 400.0 + np.cumsum(np.cumsum(steps, axis=0), axis=0) * 0.01


@pytest.mark.parametrize("rate_hz", [*RATES, 60.0, 500.0])
def test_samples_are_the_anti_aliasing_filter_at_each_instant(rate_hz: float) -> None:
    # The filter of the integer path, run by scipy over the whole signal, then read at the instants m / 20 s:
    # on a frame where the ratio is an integer; else from the last frame before the instant, along the line
    # through the one before it.
    hand = _walk(2000)
    down = Downsampler(rate_hz, 20.0)
    got = np.array([sample for position in hand.tolist() if (sample := down.push(position)) is not None])
    sos = scipy_signal.butter(2, 8.0, fs=rate_hz, output="sos")
    filtered = scipy_signal.sosfilt(sos, hand, axis=0, zi=scipy_signal.sosfilt_zi(sos)[:, :, None] * hand[0])[0]
    instants = sample_positions(rate_ratio(rate_hz, 20.0), len(got))
    before = np.floor(instants).astype(int)
    lead = (instants - before)[:, None]
    expected = filtered[before] + lead * (filtered[before] - filtered[np.maximum(before - 1, 0)])
    assert len(got) == math.ceil(len(hand) * 20.0 / rate_hz)
    assert np.allclose(got, expected, rtol=0, atol=1e-9)
    # Where an instant falls between two frames, the extrapolated sample is on the filtered path there.
    between = np.column_stack([np.interp(instants, np.arange(len(hand)), filtered[:, axis]) for axis in range(3)])
    assert np.abs(got - between).max() < 0.01 * np.abs(np.diff(filtered, axis=0)).max()


def test_a_hand_path_sampled_between_frames_is_within_a_tenth_of_a_millimetre(dataset_dir: Path) -> None:
    # A recorded hand at 60 Hz, made a 250 Hz stream (linear between its frames), sampled at 20 Hz: against the
    # same stream at 240 Hz, whose instants fall on frames, the samples differ by the filters' discretisation and
    # by the extrapolation between frames, both far below a marker's noise (0.03 mm here; 120 Hz against 240 Hz,
    # both on frames, differ by 0.35 mm: the discretisation of the filter at the lower rate).
    recording = read_tsv(dataset_dir / "subject1_run1.tsv")
    samples = {}
    for rate_hz in (240.0, 250.0):
        stream = resample_recording(recording, rate_hz, (HAND_MARKER,)).marker(HAND_MARKER)
        down = Downsampler(rate_hz, 20.0)
        samples[rate_hz] = np.array([s for p in stream.tolist() if (s := down.push(p)) is not None])
    count = min(len(s) for s in samples.values())
    assert count > 200
    assert np.abs(samples[250.0][:count] - samples[240.0][:count]).max() < 0.1


@pytest.mark.parametrize("rate_hz", RATES)
def test_plain_decimation_keeps_the_frame_at_or_before_each_instant(rate_hz: float) -> None:
    hand = _walk(500)
    down = Downsampler(rate_hz, 20.0, mode="pick")
    got = np.array([sample for position in hand.tolist() if (sample := down.push(position)) is not None])
    picked = sampled_frames(rate_ratio(rate_hz, 20.0), len(hand))
    instants = sample_positions(rate_ratio(rate_hz, 20.0), len(picked))
    assert np.all((picked <= instants) & (instants < picked + 1))
    assert np.array_equal(got, hand[picked])


@pytest.mark.parametrize("rate_hz", RATES)
def test_the_resampler_is_causal_and_waits_for_no_frame_after_an_instant(rate_hz: float) -> None:
    ratio = rate_ratio(rate_hz, 20.0)
    hand = _walk(600, seed=1)
    # Two streams that agree up to frame `cut` and differ wildly after it.
    cut = 301
    other = hand.copy()
    other[cut + 1:] += 1000.0
    outputs = []
    for stream in (hand, other):
        down = Downsampler(rate_hz, 20.0)
        outputs.append([(frame, sample) for frame, position in enumerate(stream.tolist())
                        if (sample := down.push(position)) is not None])
    for (frame, sample), (other_frame, other_sample) in zip(*outputs):
        assert frame == other_frame
        if frame <= cut:
            assert np.array_equal(sample, other_sample)  # nothing after its frame changed it
    # Each sample comes with the last frame at or before its instant: no later frame is waited for.
    frames = [frame for frame, _ in outputs[0]]
    assert frames == [math.floor(position) for position in sample_positions(ratio, len(frames))]


@pytest.mark.parametrize("rate_hz", RATES)
def test_the_resampler_state_is_bounded_and_its_grid_does_not_drift(rate_hz: float) -> None:
    down = Downsampler(rate_hz, 20.0)
    position = [400.0, 250.0, -300.0]
    sizes = []
    samples = 0
    frames = 0
    for checkpoint in (1_000, 200_000):  # 4 s and 13 min at 250 Hz
        while frames < checkpoint:
            samples += down.push(position) is not None
            frames += 1
        sizes.append((down.state_bytes, len(pickle.dumps(down))))
    assert sizes[0] == sizes[1]  # no counter or buffer that grows with the stream
    # Exact arithmetic: after 200 000 frames the samples are those of the ratio, not one more or less.
    ratio = rate_ratio(rate_hz, 20.0)
    assert samples == (frames * ratio.denominator - 1) // ratio.numerator + 1


def test_rates_are_kept_as_exact_fractions_of_a_frame() -> None:
    assert rate_ratio(250.0, 20.0) == Fraction(25, 2)
    assert rate_ratio(125.0, 20.0) == Fraction(25, 4)
    assert rate_ratio(150.0, 20.0) == Fraction(15, 2)
    assert rate_ratio(59.99999, 20.0) == 3  # a clock's rounding stays the integer path
    assert rate_ratio(119.88, 20.0) == Fraction(2997, 500)


@pytest.mark.parametrize("rate_hz", RATES)
def test_a_stream_at_any_rate_is_segmented_online_as_offline(rate_hz: float) -> None:
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=rate_hz, reaches=6), seed=4)
    hand = recording.marker(HAND_MARKER).copy()
    hand[400:410] = np.nan  # bridged
    hand[1500:1900] = np.nan  # a long gap: the segmenter restarts on the stream's grid
    result = segment(recording.time_s, hand, SegmenterParams(), source_rate_hz=rate_hz)
    finals = [cp for cp in result.events if cp.status == "final"]
    assert len(finals) >= 6
    segmenter = StreamSegmenter(SegmenterParams(), source_rate_hz=rate_hz)
    online = [cp for t, p in zip(recording.time_s, hand) for cp in segmenter.push(t, p)] + segmenter.finish()
    assert online == result.events
    # Each change point's time is its instant's: a multiple of 1/20 s after the first frame, between frames.
    for cp in finals:
        assert cp.time_s == pytest.approx(recording.time_s[0] + round((cp.time_s - recording.time_s[0]) * 20) / 20,
                                          abs=1e-9)


# ------------------------------------------------------------------ impossible rates
@pytest.mark.parametrize("rate_hz, message", [
    (0.0, "positive number of Hz"), (-250.0, "positive number of Hz"), (math.nan, "positive number of Hz"),
    (math.inf, "positive number of Hz"), (1e9, "up to 100000"), (10.0, "below the segmentation rate 20 Hz"),
])
def test_impossible_rates_are_refused_with_a_message_that_says_why(rate_hz: float, message: str) -> None:
    with pytest.raises(InputError, match=message):
        StreamSegmenter(SegmenterParams(), source_rate_hz=rate_hz)
    # A frame that carries it is refused by the service's stream, with the same words, and counted.
    stream = RigStream("rig", SegmenterParams(), HAND_MARKER, None)
    outcome = stream.handle(encode_frame_values("rig", 0, 0, rate_hz, (HAND_MARKER,), [1.0, 2.0, 3.0]), 0)
    if outcome.rejected is None:  # NaN and negative rates are refused by the frame decoder itself
        pytest.fail(f"a frame at {rate_hz} Hz was accepted")
    assert sum(stream.rejected.values()) == 1


def _vmci(*arguments: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "vmci_services.cli", *arguments], capture_output=True, text=True,
                          timeout=120, cwd=cwd, check=False)


def test_vmci_evaluate_refuses_an_impossible_rate_in_a_file_or_on_the_command_line(
        tmp_path: Path, dataset_dir: Path) -> None:
    recording = read_tsv(dataset_dir / "subject1_run1.tsv")
    fast = tmp_path / "fast.tsv"
    write_tsv(fast, recording.__class__(recording.frame_numbers, recording.time_s, recording.markers, 1e9))
    (tmp_path / "fast_manually_segmented.json").write_text("[]")
    refused = _vmci("evaluate", str(fast))
    assert refused.returncode == 2 and "source rate must be a positive number of Hz up to 100000, got 1e+09" in (
        refused.stderr), refused.stderr
    for bad in ("0", "-5", "nan", "1e9"):
        result = _vmci("evaluate", "--resample-to", bad, str(dataset_dir / "subject1_run1.tsv"))
        assert result.returncode == 2 and result.stdout == "", (bad, result.stdout)
        assert "vmci evaluate: a rate to resample to must be a positive number of Hz up to 2000" in result.stderr


# ------------------------------------------------------------------ vmci evaluate --resample-to
def test_vmci_evaluate_resamples_the_demos_to_a_rate_and_says_so(dataset_dir: Path) -> None:
    demos = [str(dataset_dir / f"subject{s}_run1.tsv") for s in (1, 2)]
    reports = {}
    for rate in (None, "60", "250"):
        result = _vmci("evaluate", *demos, "--json", "-", *(["--resample-to", rate] if rate else []))
        assert result.returncode == 0, result.stderr
        reports[rate] = json.loads(result.stdout)
    # Resampled to its own rate, a demonstration is itself: the same change points as not resampled.
    assert [d["change_points"] for d in reports["60"]["demos"]] == [d["change_points"] for d in reports[None]["demos"]]
    assert reports["250"]["resampled_to_hz"] == 250.0 and "resampled_to_hz" not in reports[None]
    # The labels moved with the frames: the ground truth at 20 Hz is the 60 Hz one.
    assert [d["ground_truth"] for d in reports["250"]["demos"]] == [d["ground_truth"] for d in reports[None]["demos"]]
    assert all(d["f1"] > 0.5 for d in reports["250"]["demos"])


def test_vmci_evaluate_scores_a_take_captured_at_250_hz(tmp_path: Path) -> None:
    # A TSV whose FREQUENCY is 250 (simulated, labelled): segmented and scored as it is, not resampled.
    assert _vmci("simulate", "-o", "take.tsv", "--rate", "250", "--reaches", "6", "--seed", "3",
                 cwd=tmp_path).returncode == 0
    result = _vmci("evaluate", "take.tsv", "--json", "-", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    (demo,) = json.loads(result.stdout)["demos"]
    assert demo["f1"] >= 0.8 and demo["samples"] == math.ceil(len(read_tsv(tmp_path / "take.tsv").time_s) / 12.5)


# ------------------------------------------------------------------ the service at 250 Hz
async def test_a_250_hz_stream_through_the_service_is_accepted_and_segmented_as_offline(
        endpoint: str, sessions: LoopbackSessions) -> None:
    rate_hz = 250.0
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=rate_hz, reaches=6), seed=7)
    hand = recording.marker(HAND_MARKER)
    service = SegmenterService(sessions([endpoint]), ServiceConfig(rigs=["rig250"], unpaced_rigs=UNPACED,
                                                                   queue_capacity=1 << 16))
    client = sessions(connect=[endpoint])
    events: list[SegmentEvent] = []
    ends: list[EndOfStream] = []
    loop = asyncio.get_running_loop()

    def received(sample: zenoh.Sample) -> None:
        message = decode_message(sample.payload.to_bytes())
        if isinstance(message, SegmentEvent):
            loop.call_soon_threadsafe(events.append, message)
        elif isinstance(message, EndOfStream):
            loop.call_soon_threadsafe(ends.append, message)

    client.declare_subscriber("vmci/rig250/segments", received)
    publisher = client.declare_publisher("vmci/rig250/frames", congestion_control=zenoh.CongestionControl.BLOCK)
    async with running(service):
        await subscribed(client, "vmci/rig250/frames")
        await subscribed(service.session, "vmci/rig250/segments")
        # As a source sends it: a hold's worth of frames per message (12 at 250 Hz), stamped with its rate.
        batcher = FrameBatcher(frames_per_message(rate_hz))
        for number, (time_s, position) in enumerate(zip(recording.time_s, hand.tolist()), start=1):
            payload = batcher.add(encode_frame_values("rig250", number, round(time_s * 1e9), rate_hz,
                                                      (HAND_MARKER,), position))
            if payload is not None:
                publisher.put(payload)
        if (rest := batcher.end_stream()) is not None:
            publisher.put(rest)
        publisher.put(encode_message(EndOfStream(rig="rig250", frames=len(hand))))
        await until(lambda: len(ends) == 1, 60, what="the service's end of the 250 Hz stream")
    stream = service.streams["rig250"]
    assert ends[0].frames == len(hand) and stream.frames_accepted == len(hand) and not stream.rejected
    offline = segment(recording.time_s, hand, SegmenterParams(), source_rate_hz=rate_hz)
    got = [(e.status, e.sample_index, e.segment_start_index, e.centre) for e in events]
    assert got == [(cp.status, cp.sample_index, cp.segment_start_index, cp.centre) for cp in offline.events]
    assert sum(e.status == "final" for e in events) >= 6
