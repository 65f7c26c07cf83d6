"""Several frames per message: the layout, its refusals, and a rig's stream taking them as if they came alone."""

from __future__ import annotations

import math
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service_helpers import LoopbackSessions, until
from vmci_services.programs.replay import replay
from vmci_services.transport.zenoh_config import free_loopback_endpoint
from vmci_stream.bench.stream_load import LoadSource
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.io.recording.reader import DEFAULT_RECORDING, read_recording
from vmci_stream.io.recording.replay import replay_plan
from vmci_stream.service.rig_stream import Outcome, RigStream
from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration
from vmci_stream.stream.pipeline import SegmenterParams
from vmci_stream.wire.frames import (
    MAX_FRAME_BYTES, MAX_FRAMES_PER_PAYLOAD, MAX_HELD_NS, MAX_PAYLOAD_BYTES, FrameBatcher, MarkerDecoder, decode_frame,
    decode_frames, encode_frame_values, frames_per_message, split_frames,
)
from vmci_stream.wire.keys import frames_key
from vmci_stream.wire.messages import EndOfStream, encode_message
from vmci_stream.wire.rejections import PayloadError

RIG = "rig1"
NAMES = ("Elbow", HAND_MARKER)
PERIOD_NS = 2_000_000


def frame(k: int, hand: tuple[float, float, float] = (1.0, 2.0, 3.0), names: tuple[str, ...] = NAMES) -> bytes:
    coordinates = [0.0, 0.0, 0.0] * (len(names) - 1) + [hand[0] + k, hand[1], hand[2]]
    return encode_frame_values(RIG, k, k * PERIOD_NS, 500.0, names, coordinates)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 2**31), min_size=1, max_size=MAX_FRAMES_PER_PAYLOAD), st.booleans())
def test_a_payload_of_frames_decodes_as_its_frames_one_by_one(numbers: list[int], learnt: bool) -> None:
    frames = [frame(n) for n in numbers]
    decoder = MarkerDecoder(HAND_MARKER)
    if learnt:  # the fixed-offset path: the layout is known from an earlier payload
        decoder.decode(frames[0])
    alone = MarkerDecoder(HAND_MARKER)
    assert decoder.decode_all(b"".join(frames)) == [alone.decode(f) for f in frames]
    assert decode_frames(b"".join(frames)) == [decode_frame(f) for f in frames]
    assert split_frames(b"".join(frames)) == frames


def test_frames_of_different_layouts_share_a_payload() -> None:
    frames = [frame(1), frame(2, names=(HAND_MARKER,)), frame(3, names=("Thumb", "Index", HAND_MARKER))]
    decoder = MarkerDecoder(HAND_MARKER)
    decoder.decode(frames[0])
    samples = decoder.decode_all(b"".join(frames))
    assert [s.frame_number for s in samples] == [1, 2, 3]
    assert [s.position_mm[0] for s in samples] == [2.0, 3.0, 4.0]


@pytest.mark.parametrize(("payload", "kind"), [
    (b"".join([frame(1), frame(2)])[:-1], "wrong_size"),  # the last frame cut short
    (b"".join([frame(1), frame(2), b"VMF1"]), "wrong_size"),  # a header cut short
    (b"".join([frame(1), b"junk", frame(2)]), "wrong_type"),  # bytes between frames
    (b"".join(frame(k) for k in range(MAX_FRAMES_PER_PAYLOAD + 1)), "malformed"),
    (b"".join([frame(1), frame(2, hand=(math.inf, 0.0, 0.0)), frame(3)]), "non_finite"),
])
def test_one_bad_frame_refuses_the_whole_payload(payload: bytes, kind: str) -> None:
    for learnt in (False, True):
        decoder = MarkerDecoder(HAND_MARKER)
        if learnt:
            decoder.decode(frame(0))
        with pytest.raises(PayloadError) as error:
            decoder.decode_all(payload)
        assert error.value.kind == kind
    stream = RigStream(RIG, SegmenterParams(), HAND_MARKER, None)
    stream.handle(frame(0), time.perf_counter_ns())
    outcome = stream.handle(payload, time.perf_counter_ns())
    assert outcome.rejected is not None and outcome.rejected.kind == kind
    assert (stream.frames_accepted, sum(stream.rejected.values())) == (1, 1)  # nothing of it was taken


def _sizes(sent: list[bytes | None]) -> list[int]:
    return [len(split_frames(p)) if p else 0 for p in sent]


def test_the_batcher_sends_a_streams_first_frame_alone_then_groups_on_the_grid_of_frame_numbers() -> None:
    batcher = FrameBatcher(3)
    assert _sizes([batcher.add(frame(k)) for k in range(100, 108)]) == [1, 0, 0, 3, 0, 0, 3, 0]
    assert batcher.held == 1 and len(split_frames(batcher.flush())) == 1 and batcher.flush() is None
    assert batcher.add(frame(108)) is None  # still the stream's grid: 108 is held, 109 ends its group
    # Frame 109, which would end the group, is lost: the next group's first frame sends the held one on.
    assert _sizes([batcher.add(frame(k)) for k in (110, 111, 112)]) == [1, 0, 3]
    assert _sizes([batcher.end_stream(), batcher.add(frame(7))]) == [0, 1]  # a new stream's first frame: at once
    assert _sizes([batcher.add(frame(3))]) == [1]  # numbers that go back: a new numbering, a new grid
    assert FrameBatcher(1).add(frame(1)) == frame(1)
    for bad in (0, MAX_FRAMES_PER_PAYLOAD + 1, 2.0):
        with pytest.raises(ValueError):
            FrameBatcher(bad)  # type: ignore[arg-type]


def test_a_frame_in_which_a_marker_reappears_goes_at_once_and_the_grid_stays() -> None:
    batcher = FrameBatcher(5)
    hidden = (math.nan,) * 3
    sent = [batcher.add(frame(k, hand=hidden if k in (2, 3) else (1.0, 2.0, 3.0))) for k in range(12)]
    # 0 alone; 1-3 held (2 and 3 occluded); 4: the hand is back, so 1-4 go now; 5 ends its group; 10 too.
    assert _sizes(sent) == [1, 0, 0, 0, 4, 1, 0, 0, 0, 0, 5, 0]


def test_frames_per_message_keeps_every_frame_within_its_hold() -> None:
    # The default hold is one 20 Hz segmentation period: a message per segmentation sample at any rate.
    assert [frames_per_message(r) for r in (20.0, 60.0, 100.0, 500.0, 1000.0, 1e9)] == [1, 3, 5, 25, 50,
                                                                                        MAX_FRAMES_PER_PAYLOAD]
    assert frames_per_message(500.0, hold_s=0.01) == 5
    assert frames_per_message(500.0, hold_s=0.0) == 1
    for rate, hold in ((0.0, 0.01), (math.nan, 0.01), (500.0, -1.0), (500.0, math.inf)):
        with pytest.raises(ValueError):
            frames_per_message(rate, hold)


def _run(frames_per: int, payloads: list[bytes]) -> tuple[RigStream, list[Outcome], list[int]]:
    """A rig's stream fed ``payloads`` sent ``frames_per`` to a message; outcomes and each message's arrival."""
    stream = RigStream(RIG, SegmenterParams(), HAND_MARKER, None, run_id=1)
    batcher = FrameBatcher(frames_per)
    outcomes: list[Outcome] = []
    arrivals: list[int] = []
    messages = [m for m in (batcher.add(p) for p in payloads) if m is not None]
    messages += [m for m in (batcher.end_stream(), encode_message(EndOfStream(rig=RIG, frames=len(payloads))))
                 if m is not None]
    start = time.perf_counter_ns()
    for message in messages:
        arrival = start + len(decode_frames(message)) * PERIOD_NS if message[:1] != b"{" else start
        start = arrival
        arrivals.append(arrival)
        outcomes += stream.handle(message, arrival).in_order()
    return stream, outcomes, arrivals


def _events(outcomes: list[Outcome]) -> list[tuple[object, ...]]:
    return [(e.status, e.sample_index, e.segment_start_index, e.trigger_frame_number, e.sequence)
            for o in outcomes for e in o.events]


def test_a_rigs_stream_decides_the_same_however_its_frames_are_grouped() -> None:
    source = LoadSource(500.0)
    payloads = [source.payload(RIG, 0, i) for i in range(500 * 40)]
    alone, alone_outcomes, _ = _run(1, payloads)
    assert len(_events(alone_outcomes)) > 10
    for frames_per in (frames_per_message(500.0), 7, MAX_FRAMES_PER_PAYLOAD):
        grouped, outcomes, arrivals = _run(frames_per, payloads)
        assert _events(outcomes) == _events(alone_outcomes), frames_per
        assert [o.started.first_frame_number for o in outcomes if o.started] == [1]
        assert (grouped.frames_in, grouped.frames_accepted, grouped.dropped) == (
            alone.frames_in, alone.frames_accepted, 0)
        assert len(grouped.processing_us.interval) == min(alone.frames_in, 1 << 14)  # one figure per frame


@pytest.mark.parametrize("occluded_at_start", [0, 103])
def test_at_500_hz_every_frame_that_triggers_events_ends_its_message_even_after_a_long_occlusion(
    occluded_at_start: int,
) -> None:
    # 25 frames per message, the 25 frames between segmentation samples: a frame that triggers events waited
    # for no later frame, so its latency counts from its message's arrival. A long occlusion restarts the
    # segmenter; it restarts on the stream's sampling grid, so that still holds after it, and a stream that
    # begins occluded samples on the grid of its first frame.
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=500.0, reaches=12), seed=3)
    hand = recording.marker(HAND_MARKER).copy()
    hand[:occluded_at_start] = math.nan
    middle = len(hand) // 2
    gap = 751  # 1.5 s: longer than the 1 s bridged
    assert len(hand) > middle + gap + 3000
    hand[middle : middle + gap] = math.nan
    payloads = [encode_frame_values(RIG, k + 1, k * PERIOD_NS, 500.0, (HAND_MARKER,), list(map(float, hand[k])))
                for k in range(len(hand))]
    stream, outcomes, arrivals = _run(frames_per_message(500.0), payloads)
    assert stream.metrics(interval_s=1.0, queue_depth=0, queue_capacity=1).gaps == 1
    triggering = [(o.events[0].trigger_frame_number, o.arrival_ns) for o in outcomes if o.events and o.end is None]
    after = [frame for frame, _ in triggering if frame > middle + gap]
    assert len(triggering) > 10 and len(after) > 3
    assert {arrival for _, arrival in triggering} <= set(arrivals)


def test_a_frames_latency_counts_from_when_it_would_have_come_alone_within_a_bound() -> None:
    stream = RigStream(RIG, SegmenterParams(), HAND_MARKER, None)
    stream.handle(frame(0), time.perf_counter_ns())
    arrival = time.perf_counter_ns()
    forged_span = [encode_frame_values(RIG, 1, 1, 500.0, NAMES, [0.0] * 6),
                   encode_frame_values(RIG, 2, 10**10, 500.0, NAMES, [0.0] * 6)]  # 10 s of source time apart
    stream.handle(b"".join(forged_span), arrival)
    latencies = list(stream.frame_latency_ms.interval)[-2:]
    assert MAX_HELD_NS - 10**7 <= latencies[0] - latencies[1] <= MAX_HELD_NS  # held 10 s, counted 0.25 s


async def test_replay_sends_a_500_hz_recordings_frames_a_segmentation_period_to_a_message_in_order_on_time(
    sessions: LoopbackSessions,
) -> None:
    """At 1x a 500 Hz replay sends its frames in order, a segmentation period's worth to a message (none held
    past its hold), and takes the recording's own time: never less, and no more than it says it was late."""
    endpoint = free_loopback_endpoint()
    publisher_side = sessions([endpoint], [], timestamping=False)
    subscriber_side = sessions(connect=[endpoint], timestamping=False)
    received: list[tuple[int, bytes]] = []
    subscriber = subscriber_side.declare_subscriber(
        frames_key(RIG), lambda sample: received.append((time.perf_counter_ns(), sample.payload.to_bytes())))
    try:
        recording = read_recording(DEFAULT_RECORDING)
        plan = replay_plan(recording, rig=RIG, frame_limit=500)
        assert decode_frame(next(i.payload for i in plan.items if i.is_frame)).rate_hz == 500.0
        for hold_s, per_message in ((0.05, 25), (0.01, 5), (0.0, 1)):
            received.clear()
            summary = await replay(publisher_side, plan, speed=1.0, batch_hold_s=hold_s)
            await until(lambda: bool(received) and received[-1][1][:1] == b"{", 30,
                        what="the replay's end of stream on the frames key")
            frames = [decode_frame(f) for _, payload in received if payload[:1] != b"{" for f in split_frames(payload)]
            assert [f.frame_number for f in frames] == [decode_frame(i.payload).frame_number
                                                        for i in plan.items if i.is_frame]
            sizes = [len(split_frames(p)) for _, p in received if p[:1] != b"{"]
            # Whole groups, but where a marker reappears (the recording has occlusions): that frame goes at once.
            assert sizes[0] == 1 and max(sizes) == per_message, hold_s
            assert sizes.count(per_message) >= 0.8 * len(frames) / per_message, hold_s
            # Real time: the last frame is due 499/500 s after the first. The replay sleeps until each is due
            # (never sooner), and what it took beyond that is the lateness it reports, but for the end's puts.
            assert 499 / 500 <= summary.wall_s <= 499 / 500 + summary.late_s + 0.25, (summary, hold_s)
    finally:
        subscriber.undeclare()


def test_payloads_of_the_largest_frames_stay_within_the_size_limit_and_end_on_the_sampled_frames() -> None:
    """255 markers with 255-byte names: 72 kB a frame, so a message holds one, never two (25 has no divisor
    between); 2 kB frames go 25 a message; a frame of another size mid-stream starts a new grid."""
    names = tuple(f"{k:03d}".ljust(255, "m") for k in range(255))
    big = [encode_frame_values("rig", n, n * 2_000_000, 500.0, names, [float(n)] * 765) for n in range(1, 8)]
    assert len(big[0]) == MAX_FRAME_BYTES - 255 + 3
    batcher = FrameBatcher(25)
    payloads = [p for f in big if (p := batcher.add(f)) is not None]
    assert payloads == big  # each alone
    small_names = tuple(f"marker{k:02d}" for k in range(50))
    small = [encode_frame_values("rig", n, n * 2_000_000, 500.0, small_names, [float(n)] * 150) for n in range(8, 108)]
    payloads = [p for f in small if (p := batcher.add(f)) is not None]
    # The new size starts a grid at frame 8: it goes alone, then groups end at 33, 58, 83.
    assert [len(MarkerDecoder("marker00").decode_all(p)) for p in payloads] == [1, 25, 25, 25]
    assert all(len(p) <= MAX_PAYLOAD_BYTES for p in payloads)
    assert max(len(p) for p in payloads) > 25 * 1500


def test_a_payload_over_the_size_limit_is_refused_whole() -> None:
    frames = [encode_frame_values("rig", n, n * 2_000_000, 500.0, ("hand",), [0.0, 0.0, float(n)]) for n in range(1, 65)]
    payload = b"".join(frames) + bytes(MAX_PAYLOAD_BYTES)
    with pytest.raises(PayloadError, match="over the 131072 bytes") as refused:
        split_frames(payload)
    assert refused.value.kind == "wrong_size"
    with pytest.raises(PayloadError, match="over the 131072 bytes"):
        MarkerDecoder("hand").decode_all(payload)
