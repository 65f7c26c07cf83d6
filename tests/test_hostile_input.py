"""Payloads an attacker on the same network would send to one rig's stream (issue 15): a forged far-future
frame, a frame-number jump, nested JSON; label and configuration files built the same way. Each is refused or
corrected without costing the good stream its state: its events stay those of the offline path."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from vmci_services.cli import main as vmci
from vmci_stream.errors import FileFormatError
from vmci_stream.io.labels import read_labels
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.service.config import load_config, parse_config
from vmci_stream.service.rig_stream import Outcome, RigStream
from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration
from vmci_stream.stream.pipeline import SegmenterParams, StreamSegmenter
from vmci_stream.wire.frames import decode_marker, encode_frame_values
from vmci_stream.wire.keys import is_literal_rig, rig_of_key
from vmci_stream.wire.messages import EndOfStream, SegmentEvent, StreamStarted, decode_message, encode_message
from vmci_stream.wire.rejections import PayloadError

PARAMS = SegmenterParams(max_segment_s=2.0)
RIG = "good"
RATE_HZ = 20.0
PERIOD_NS = round(1e9 / RATE_HZ)
NESTED = b'{"a":' * 100_000


def good_stream() -> list[bytes]:
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=RATE_HZ, reaches=4), seed=4)
    hand = recording.marker(HAND_MARKER)
    return [encode_frame_values(RIG, int(n), int(round(t * 1e9)), RATE_HZ, (HAND_MARKER,), hand[i].tolist())
            for i, (n, t) in enumerate(zip(recording.frame_numbers, recording.time_s))]


GOOD = good_stream()


def fields(events: list[SegmentEvent]) -> list[tuple[object, ...]]:
    return [(e.status, e.sample_index, e.segment_start_index, e.centre) for e in events]


def offline_of(payloads: list[bytes]) -> list[tuple[object, ...]]:
    segmenter = StreamSegmenter(PARAMS, source_rate_hz=RATE_HZ)
    points = []
    for payload in payloads:
        sample = decode_marker(payload, HAND_MARKER)
        points += segmenter.push(sample.time_ns / 1e9, sample.position_mm)
    return [(p.status, p.sample_index, p.segment_start_index, p.centre) for p in points + segmenter.finish()]


def live(payloads: list[bytes], *, real_time: bool = True) -> tuple[RigStream, list[Outcome]]:
    """``payloads`` through one RigStream, arriving a frame period apart (as a live rig's do) or all at once
    (a recording replayed as fast as possible); then an end of stream."""
    stream = RigStream(RIG, PARAMS, HAND_MARKER, None)
    start = time.perf_counter_ns()
    outcomes = [stream.handle(payload, start + i * PERIOD_NS if real_time else time.perf_counter_ns())
                for i, payload in enumerate(payloads)]
    outcomes.append(stream.handle(encode_message(EndOfStream(rig=RIG, frames=len(payloads))),
                                  start + len(payloads) * PERIOD_NS))
    return stream, outcomes


def messages(outcomes: list[Outcome]) -> list[object]:
    out: list[object] = []
    for outcome in outcomes:
        for part in outcome.in_order():
            out += [*([part.started] if part.started else []), *part.events, *([part.end] if part.end else [])]
    return out


def forged(payload: bytes, *, time_ns: int | None = None, frame_number: int | None = None) -> bytes:
    sample = decode_marker(payload, HAND_MARKER)
    return encode_frame_values(RIG, sample.frame_number if frame_number is None else frame_number,
                               sample.time_ns if time_ns is None else time_ns, RATE_HZ, (HAND_MARKER,),
                               list(sample.position_mm))


@pytest.mark.parametrize("real_time", [True, False], ids=["live", "replayed-fast"])
def test_one_forged_far_future_frame_is_refused_and_the_real_frames_go_on(real_time: bool) -> None:
    at = len(GOOD) // 3
    attack = forged(GOOD[at], time_ns=2**62, frame_number=decode_marker(GOOD[at - 1], HAND_MARKER).frame_number + 1)
    stream, outcomes = live([*GOOD[:at], attack, *GOOD[at:]], real_time=real_time)
    assert dict(stream.rejected) == {"time_jump": 1}
    assert stream.frames_accepted == len(GOOD) and stream.epoch == 1
    events = [m for m in messages(outcomes) if isinstance(m, SegmentEvent)]
    assert fields(events) == offline_of(GOOD)


def test_a_source_whose_clock_restarts_gets_a_new_stream_after_a_short_run_of_agreeing_frames() -> None:
    half = len(GOOD) // 2
    # The second half again, with the source's clock and numbers started over (as a restarted QTM would).
    first = decode_marker(GOOD[half], HAND_MARKER)
    restarted = [forged(p, time_ns=decode_marker(p, HAND_MARKER).time_ns - first.time_ns,
                        frame_number=decode_marker(p, HAND_MARKER).frame_number - first.frame_number)
                 for p in GOOD[half:]]
    stream, outcomes = live([*GOOD[:half], *restarted])
    refused = stream.rejected["time_backwards"]
    assert refused == 9 and dict(stream.rejected) == {"time_backwards": 9}
    starts = [m for m in messages(outcomes) if isinstance(m, StreamStarted)]
    assert [s.reason for s in starts] == ["service_started", "clock_changed"]
    assert starts[1].first_frame_number == 9 and starts[1].first_time_ns == 9 * PERIOD_NS
    published = messages(outcomes)
    ends = [i for i, m in enumerate(published) if isinstance(m, EndOfStream)]
    second = [m for m in published[ends[0]:] if isinstance(m, SegmentEvent)]
    assert fields(second) == offline_of(restarted[refused:])


def test_a_frame_number_jump_is_a_new_numbering_not_four_billion_drops() -> None:
    at = len(GOOD) // 2
    attack = forged(GOOD[at], frame_number=2**32 - 1, time_ns=decode_marker(GOOD[at - 1], HAND_MARKER).time_ns + 1)
    stream, outcomes = live([*GOOD[:at], attack, *GOOD[at:]])
    assert stream.dropped == 0 and not stream.rejected
    assert stream.metrics(interval_s=1.0, queue_depth=0, queue_capacity=1).dropped == 0


def test_real_holes_in_the_frame_numbers_still_count_as_drops() -> None:
    stream, _ = live([*GOOD[:100], *GOOD[140:]])
    assert stream.dropped == 40


def test_deeply_nested_json_on_a_frames_key_is_malformed_and_leaves_the_stream_alone() -> None:
    at = len(GOOD) // 2
    stream, outcomes = live([*GOOD[:at], NESTED, b'{"kind": ' + b"[" * 50 + b"]" * 50 + b"}", *GOOD[at:]])
    assert dict(stream.rejected) == {"malformed": 2} and stream.epoch == 1
    events = [m for m in messages(outcomes) if isinstance(m, SegmentEvent)]
    assert fields(events) == offline_of(GOOD)


def test_json_too_large_or_too_deep_is_refused_before_parsing() -> None:
    with pytest.raises(PayloadError, match="malformed: JSON nested more than 16 levels"):
        decode_message(NESTED)
    with pytest.raises(PayloadError, match="malformed: .* bytes of JSON, more than"):
        decode_message(b'{"kind": "labels", "x": "' + b"y" * (2 << 20) + b'"}')
    # Brackets inside strings are text, not nesting.
    message = EndOfStream(rig="r", demo="[" * 100 + "{" * 100, frames=1)
    assert decode_message(encode_message(message)) == message


@pytest.mark.parametrize("key,rig", [
    ("vmci/*/frames", None), ("vmci/**/frames", None), ("vmci/a$*/frames", None), ("vmci/a?b/frames", None),
    ("vmci/#/frames", None), ("vmci/@admin/frames", None), ("vmci/lab-a/frames", "lab-a"),
])
def test_only_literal_rig_chunks_are_rigs(key: str, rig: str | None) -> None:
    found = rig_of_key(key, "frames")
    assert (found if found is not None and is_literal_rig(found) else None) == rig


def test_a_nested_label_file_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    labels = tmp_path / "demo_manually_segmented.json"
    labels.write_bytes(b"[" + NESTED)
    with pytest.raises(FileFormatError, match="nested more than"):
        read_labels(labels)
    tsv = tmp_path / "demo.tsv"
    assert vmci(["simulate", "-o", str(tsv), "--reaches", "2"]) == 0
    labels.write_bytes(b"[" + NESTED)
    code = vmci(["evaluate", str(tsv)])
    captured = capsys.readouterr()
    assert code == 2 and "nested more than" in captured.err + captured.out and "Traceback" not in captured.err


@pytest.mark.parametrize("field,value", [
    ("queue_capacity", 100_000_000_000), ("metrics_interval_s", 1e-9), ("idle_end_s", 1e12), ("max_rigs", 10**9),
    ("source_rate_hz", 1e300), ("new_rigs_per_s", 0), ("clock_change_frames", 1),
])
def test_every_size_in_the_service_config_is_bounded(field: str, value: float) -> None:
    with pytest.raises(FileFormatError, match=field):
        parse_config({field: value})


@pytest.mark.parametrize("field,value", [("particles", 10**7), ("max_segment_s", 1000.0)])
def test_the_segmenters_sizes_in_the_service_config_are_bounded(field: str, value: float) -> None:
    """Unbounded, 10**7 particles with a 1000 s horizon took over a minute for 200 samples."""
    with pytest.raises(FileFormatError, match=f"segmenter.{field}"):
        parse_config({"segmenter": {field: value}})


def test_a_nested_config_file_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "serve.json"
    path.write_bytes(NESTED)
    with pytest.raises(FileFormatError, match="nested more than"):
        load_config(path)
    path.write_text(json.dumps({"queue_capacity": 100_000_000_000}))
    with pytest.raises(FileFormatError, match="queue_capacity"):
        load_config(path)


def test_a_lagging_service_does_not_end_a_live_stream_whose_frames_wait_in_its_queue() -> None:
    """Under a flood the service takes in frames that arrived seconds ago: the idle limit counts from when
    the last one was taken in too, or the live stream would end (timed out) with its frames still queued."""
    stream = RigStream(RIG, PARAMS, HAND_MARKER, None)
    arrived = time.perf_counter_ns() - 5 * 10**9  # every frame waited 5 s in the queue
    for i, payload in enumerate(GOOD[:100]):
        stream.handle(payload, arrived + i * 1000)
    assert stream.expire(time.perf_counter_ns(), idle_ns=10**9) is None
    assert stream.expire(time.perf_counter_ns() + 2 * 10**9, idle_ns=10**9) is not None
