"""Property-based tests (hypothesis) of the service entry points: payloads on a rig's frames key (RigStream, and
the running service over Zenoh), MCAP files cut or damaged, service configuration files, QTM byte streams.
Each bad input gets a clear error or a documented correction, is counted, and what comes after still works."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service_helpers import LoopbackSessions, wait_for
from vmci_services.programs.serve import SegmenterService
from vmci_services.transport.zenoh_config import free_loopback_endpoint
from vmci_stream.errors import FileFormatError
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.io.recording.reader import Recorded, read_recording
from vmci_stream.io.recording.replay import replay_plan
from vmci_stream.io.recording.writer import RecordingWriter
from vmci_stream.qtm.framing import HEADER, PacketDecoder, QtmProtocolError, encode_packet
from vmci_stream.qtm.packets import parse_data_3d, parse_event, parse_text
from vmci_stream.qtm.parameters import parse_parameters
from vmci_stream.service.config import ServiceConfig, load_config, parse_config
from vmci_stream.service.rig_stream import RigStream
from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration
from vmci_stream.stream.pipeline import SegmenterParams, StreamSegmenter
from vmci_stream.wire.frames import (
    FRAME_MAGIC, MAX_PAYLOAD_BYTES, MocapFrame, decode_frame, decode_marker, encode_frame_values, frame_to_json,
)
from vmci_stream.wire.messages import (
    EndOfStream, Labels, Metrics, SegmentEvent, StreamStarted, decode_message, encode_message,
)
from vmci_stream.wire.rejections import PAYLOAD_ERROR_KINDS

pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                       HealthCheck.function_scoped_fixture])
PARAMS = SegmenterParams(max_segment_s=2.0)
RIG = "prop"

# ---------------------------------------------------------------- payloads for a rig's frames key
names = st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), min_size=1, max_size=12).filter(
    lambda name: len(name.encode()) < 256)
finite = st.floats(-2000, 2000)
wild = st.one_of(finite, st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1.5e12, 5e-324]))
xyz = st.one_of(st.tuples(finite, finite, finite), st.just((math.nan,) * 3), st.tuples(wild, wild, wild))
rates = st.one_of(st.sampled_from([0.0, 20.0, 20.0, 60.0, 500.0, 7.5, 1e300, -20.0]),
                  st.floats(allow_nan=True, allow_infinity=True))
times = st.one_of(st.integers(0, 10**11), st.integers(-(2**63), 2**63 - 1))


def frames_for(rig: str) -> st.SearchStrategy[bytes]:
    markers = st.dictionaries(st.one_of(st.sampled_from([HAND_MARKER, HAND_MARKER, "Elbow"]), names), xyz, max_size=4)
    return st.builds(
        lambda frame_rig, number, time_ns, rate, chosen: encode_frame_values(
            frame_rig, number, time_ns, rate, tuple(chosen), [c for position in chosen.values() for c in position]),
        st.one_of(st.just(rig), st.just(rig), names), st.integers(0, 2**32 - 1), times, rates, markers)


@st.composite
def damaged(draw: st.DrawFn, frames: st.SearchStrategy[bytes]) -> bytes:
    payload = draw(frames)
    how = draw(st.sampled_from(["truncate", "extend", "overwrite"]))
    if how == "truncate":
        return payload[:draw(st.integers(0, len(payload) - 1))]
    if how == "extend":
        return payload + draw(st.binary(min_size=1, max_size=40))
    at = draw(st.integers(0, len(payload) - 1))
    return payload[:at] + bytes([draw(st.integers(0, 255))]) + payload[at + 1:]


json_value = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=10), children, max_size=4),
    max_leaves=10)


def json_for(rig: str) -> st.SearchStrategy[bytes]:
    kinds = st.sampled_from(["end_of_stream", "labels", "segment_event", "metrics", "stream_started", "nope"])
    loose = st.builds(lambda kind, rest: json.dumps({"kind": kind, **rest}).encode(), kinds,
                      st.dictionaries(st.sampled_from(["rig", "frames", "demo", "epoch", "x"]), json_value, max_size=4))
    return st.one_of(
        st.builds(lambda demo: encode_message(EndOfStream(rig=rig, demo=demo, frames=0)), st.none() | names),
        st.just(encode_message(EndOfStream(rig="someone-else", frames=3))),
        st.just(encode_message(Labels(rig=rig, demo="d", rate_hz=20.0, first_frame=1, segments=[]))),
        loose,
        st.builds(lambda value: b"{" + json.dumps(value).encode(), json_value),
        st.builds(lambda tail: b"{" + tail, st.binary(max_size=30)),
    )


huge = st.builds(lambda prefix, pattern, count: prefix + pattern * count,
                 st.sampled_from([b"", FRAME_MAGIC, b"{"]), st.binary(min_size=1, max_size=4),
                 st.integers(10_000, 400_000))


def payloads_for(rig: str, huge_ones: bool = True) -> st.SearchStrategy[bytes]:
    frames = frames_for(rig)
    choices = [frames, frames, damaged(frames), json_for(rig), st.binary(max_size=120)]
    return st.one_of(*choices, *([huge] if huge_ones else []))


def good_stream(rig: str) -> list[bytes]:
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=20.0, reaches=4), seed=4)
    hand = recording.marker(HAND_MARKER)
    return [encode_frame_values(rig, int(n), int(round(t * 1e9)), 20.0, (HAND_MARKER,), hand[i].tolist())
            for i, (n, t) in enumerate(zip(recording.frame_numbers, recording.time_s))]


GOOD = good_stream(RIG)


def offline_of(payloads: list[bytes]) -> list[tuple[object, ...]]:
    segmenter = StreamSegmenter(PARAMS, source_rate_hz=20.0)
    points = []
    for payload in payloads:
        sample = decode_marker(payload, HAND_MARKER)
        points += segmenter.push(sample.time_ns / 1e9, sample.position_mm)
    return [(p.status, p.sample_index, p.segment_start_index, p.centre) for p in points + segmenter.finish()]


GOOD_EVENTS = offline_of(GOOD)


def fields(events: list[SegmentEvent]) -> list[tuple[object, ...]]:
    return [(e.status, e.sample_index, e.segment_start_index, e.centre) for e in events]


@FAST
@given(st.lists(payloads_for(RIG), max_size=40))
def test_any_payloads_into_a_rig_stream_are_counted_and_a_good_stream_after_them_is_unaffected(
    payloads: list[bytes],
) -> None:
    stream = RigStream(RIG, PARAMS, HAND_MARKER, None)
    events: list[SegmentEvent] = []
    ends = 0
    first_kinds: list[str] = []
    for payload in [*payloads, encode_message(EndOfStream(rig=RIG, frames=0))]:
        outcome = stream.handle(payload, time.perf_counter_ns())
        if outcome.rejected is not None:
            assert outcome.rejected.kind in PAYLOAD_ERROR_KINDS and str(outcome.rejected)
            if outcome.first_of_kind:
                first_kinds.append(outcome.rejected.kind)
        if outcome.started is not None:
            assert outcome.started.sequence == len(events) and outcome.started.run_id == stream.run_id
        events += outcome.events
        ends += outcome.end is not None
        for event in events:
            assert math.isfinite(event.time_s) and 0 <= event.posterior <= 1
    assert stream.frames_in == len(payloads) + 1
    assert stream.frames_accepted + sum(stream.rejected.values()) + ends == stream.frames_in
    assert sorted(first_kinds) == sorted(stream.rejected)  # each kind is logged once
    assert [e.sequence for e in events] == list(range(len(events)))
    # The stream's state after all that: a fresh stream segments exactly as the library does.
    epoch = stream.epoch
    after: list[SegmentEvent] = []
    starts: list[StreamStarted] = []
    for payload in [*GOOD, encode_message(EndOfStream(rig=RIG, frames=len(GOOD)))]:
        outcome = stream.handle(payload, time.perf_counter_ns())
        assert outcome.rejected is None
        after += outcome.events
        starts += [outcome.started] if outcome.started is not None else []
    assert fields(after) == GOOD_EVENTS
    assert [(s.reason, s.epoch) for s in starts] == [("end_of_stream", epoch)]


indices = st.lists(st.integers(0, len(GOOD) - 1), max_size=250)


@FAST
@given(st.one_of(indices, indices.map(sorted), indices.map(lambda i: sorted(i, reverse=True))))
def test_duplicated_reordered_and_reversed_frames_keep_the_increasing_ones(order: list[int]) -> None:
    """The documented correction: a frame not after the last accepted one is refused, the rest is one stream."""
    stream = RigStream(RIG, PARAMS, HAND_MARKER, None)
    accepted: list[bytes] = []
    events: list[SegmentEvent] = []
    for i in order:
        outcome = stream.handle(GOOD[i], time.perf_counter_ns())
        if outcome.rejected is None:
            accepted.append(GOOD[i])
        else:
            assert outcome.rejected.kind == "time_backwards"
        events += outcome.events
    events += stream.handle(encode_message(EndOfStream(rig=RIG, frames=0)), time.perf_counter_ns()).events
    times = [decode_marker(payload, HAND_MARKER).time_ns for payload in accepted]
    assert times == sorted(set(times)) and stream.rejected.get("time_backwards", 0) == len(order) - len(accepted)
    assert fields(events) == (offline_of(accepted) if accepted else [])


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**62))
def test_timestamps_far_from_zero_segment_alike(offset_ns: int) -> None:
    """A source may stamp frames with wall-clock or uptime nanoseconds: only the differences matter."""
    stream = RigStream(RIG, PARAMS, HAND_MARKER, None)
    events: list[SegmentEvent] = []
    for payload in [*GOOD, encode_message(EndOfStream(rig=RIG, frames=len(GOOD)))]:
        if payload[:4] == FRAME_MAGIC:
            sample = decode_marker(payload, HAND_MARKER)
            payload = encode_frame_values(RIG, sample.frame_number, sample.time_ns + offset_ns, 20.0, (HAND_MARKER,),
                                          list(sample.position_mm))
        outcome = stream.handle(payload, time.perf_counter_ns())
        assert outcome.rejected is None
        events += outcome.events
    assert fields(events) == GOOD_EVENTS


class ServiceThread:
    """A SegmenterService on its own event loop thread, so that synchronous hypothesis tests can drive it."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        # The good stream after the bad payloads is put all at once, far ahead of the wall clock.
        self.service = SegmenterService(self.session, ServiceConfig(metrics_interval_s=0.05, segmenter=PARAMS,
                                                                    unpaced_rigs=["good-after-bad"]))
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        asyncio.run_coroutine_threadsafe(self._start(), self.loop).result(10)

    async def _start(self) -> None:
        self.task = asyncio.create_task(self.service.run())
        await self.service.ready.wait()

    async def _stop(self) -> None:
        self.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self.task

    def stop(self) -> None:
        asyncio.run_coroutine_threadsafe(self._stop(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()


class Listener:
    """Segments and metrics of every rig, by rig, for a synchronous test."""

    def __init__(self, session: zenoh.Session) -> None:
        self.by_rig: dict[str, list[object]] = {}
        self._changed = threading.Condition()
        self._subscribers = [session.declare_subscriber(f"vmci/*/{channel}", self._callback)
                             for channel in ("segments", "metrics")]

    def _callback(self, sample: zenoh.Sample) -> None:
        message = decode_message(sample.payload.to_bytes())
        with self._changed:
            self.by_rig.setdefault(message.rig, []).append(message)
            self._changed.notify_all()

    def wait(self, rig: str, condition: Callable[[list[object]], bool], timeout_s: float = 60.0) -> list[object]:
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not condition(self.by_rig.get(rig, [])):
                left = deadline - time.monotonic()
                assert left > 0, f"rig {rig}: timed out"
                self._changed.wait(left)
            return list(self.by_rig[rig])


@pytest.fixture(scope="module")
def served() -> Iterator[tuple[ServiceThread, zenoh.Session, Listener]]:
    """One service for the module's many examples (the conftest ``sessions`` fixture is per test)."""
    endpoint = free_loopback_endpoint()
    sessions = LoopbackSessions()
    service = ServiceThread(sessions([endpoint], []))
    client = sessions(connect=[endpoint], timestamping=False)
    try:
        yield service, client, Listener(client)
    finally:
        service.stop()
        sessions.close()


_rigs = iter(range(10**6))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(st.data())
def test_the_service_counts_any_payloads_on_a_frames_key_as_the_library_does_and_keeps_serving(
    served: tuple[ServiceThread, zenoh.Session, Listener], data: st.DataObject,
) -> None:
    service, client, listener = served
    rig = f"p{next(_rigs)}"
    sent = data.draw(st.lists(payloads_for(rig), max_size=20))
    # Those over the size limit the service refuses by their length, before the rig (``too_large``).
    payloads = [p for p in sent if len(p) <= MAX_PAYLOAD_BYTES]
    too_large_before = service.service.refused["too_large"]
    closing = encode_message(EndOfStream(rig=rig, demo="closing", frames=0))
    expected = RigStream(rig, PARAMS, HAND_MARKER, None)
    expected_events: list[SegmentEvent] = []
    for payload in [*payloads, closing]:
        try:
            expected_events += expected.handle(payload, time.perf_counter_ns()).events
        except Exception:  # what the service does with a segmenter defect (the RigStream test above finds them)
            expected.abandon()
    publisher = client.declare_publisher(f"vmci/{rig}/frames", congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        wait_for(lambda: bool(publisher.matching_status.matching), what=f"the service's subscription to {rig}'s frames")
        for payload in [*sent, closing]:
            publisher.put(payload)
        messages = listener.wait(rig, lambda ms: any(isinstance(m, EndOfStream) and m.demo == "closing" for m in ms)
                                 and any(isinstance(m, Metrics) and m.frames_in == len(payloads) + 1 for m in ms))
    finally:
        publisher.undeclare()
    metrics = [m for m in messages if isinstance(m, Metrics) and m.frames_in == len(payloads) + 1][-1]
    assert metrics.rejected == dict(expected.rejected) and metrics.frames_accepted == expected.frames_accepted
    assert metrics.dropped == 0
    assert fields([m for m in messages if isinstance(m, SegmentEvent)]) == fields(expected_events)
    assert service.service.refused["too_large"] - too_large_before == len(sent) - len(payloads)
    assert not service.task.done()  # still serving


def test_after_the_bad_payloads_the_service_segments_a_good_stream(
    served: tuple[ServiceThread, zenoh.Session, Listener],
) -> None:
    _, client, listener = served
    rig = "good-after-bad"
    publisher = client.declare_publisher(f"vmci/{rig}/frames", congestion_control=zenoh.CongestionControl.BLOCK)
    wait_for(lambda: bool(publisher.matching_status.matching), what=f"the service's subscription to {rig}'s frames")
    for payload in [*good_stream(rig), encode_message(EndOfStream(rig=rig, frames=0))]:
        publisher.put(payload)
    messages = listener.wait(rig, lambda ms: any(isinstance(m, EndOfStream) for m in ms))
    publisher.undeclare()
    assert fields([m for m in messages if isinstance(m, SegmentEvent)]) == GOOD_EVENTS


# ---------------------------------------------------------------- MCAP files cut short or damaged
def key(item: Recorded) -> tuple[object, ...]:
    message = item.message
    body = frame_to_json(message) if isinstance(message, MocapFrame) else encode_message(message)
    return item.topic, item.log_time_ns, type(message).__name__, body


@dataclass(frozen=True)
class McapSource:
    data: bytes
    messages: list[tuple[object, ...]]

    def __repr__(self) -> str:  # hypothesis prints the fixture with every failing example
        return f"<MCAP file of {len(self.data)} bytes, {len(self.messages)} messages>"


@pytest.fixture(scope="module")
def recording_bytes(tmp_path_factory: pytest.TempPathFactory) -> McapSource:
    path = tmp_path_factory.mktemp("mcap") / "source.mcap"
    service = RigStream("r", PARAMS, HAND_MARKER, None)
    with RecordingWriter(path, chunk_bytes=2048) as writer:  # small chunks: damage can land in any of many
        writer.write(Labels(rig="r", demo="d", rate_hz=20.0, first_frame=1, segments=[]), 0)
        for i, payload in enumerate(good_stream("r")):
            outcome = service.handle(payload, 0)
            writer.write(decode_frame(payload), 10 + i)
            for message in [*([outcome.started] if outcome.started else []), *outcome.events]:
                writer.write(message, 10 + i)
        writer.write(EndOfStream(rig="r", frames=len(GOOD)), 10**6)
    data = path.read_bytes()
    original = read_recording(path)
    assert not original.truncated and len(original.messages) > len(GOOD)
    return McapSource(data, [key(item) for item in original.messages])


def read_bytes(tmp_path_factory: pytest.TempPathFactory, data: bytes):
    path = tmp_path_factory.mktemp("damaged") / "damaged.mcap"
    path.write_bytes(data)
    return path, read_recording(path)


def is_subsequence(part: list[object], whole: list[object]) -> bool:
    remaining = iter(whole)
    return all(any(item == candidate for candidate in remaining) for item in part)


@FAST
@given(st.data())
def test_a_cut_mcap_file_gives_its_messages_up_to_the_cut(
    recording_bytes: McapSource, tmp_path_factory: pytest.TempPathFactory, data: st.DataObject,
) -> None:
    original, messages = recording_bytes.data, recording_bytes.messages
    cut = data.draw(st.one_of(st.integers(0, len(original)), st.integers(len(original) - 64, len(original))))
    try:
        _, recording = read_bytes(tmp_path_factory, original[:cut])
    except FileFormatError as error:
        # Only a file without its magic is not MCAP; one cut before its first whole chunk yields nothing.
        assert (cut < 8 and "not an MCAP file" in str(error)) or (
            cut < len(original) and "no message is readable" in str(error))
        return
    got = [key(item) for item in recording.messages]
    assert got == messages[:len(got)]  # a prefix: nothing changed, nothing out of order
    assert recording.truncated == (cut < len(original)) and (recording.problem is not None) == recording.truncated
    replay_plan(recording)  # what was recovered replays


@FAST
@given(st.data())
def test_damaged_bytes_in_an_mcap_file_never_change_a_message(
    recording_bytes: McapSource, tmp_path_factory: pytest.TempPathFactory, data: st.DataObject,
) -> None:
    original, messages = recording_bytes.data, recording_bytes.messages
    damaged_bytes = bytearray(original)
    for _ in range(data.draw(st.integers(1, 3))):
        damaged_bytes[data.draw(st.integers(0, len(original) - 1))] = data.draw(st.integers(0, 255))
    try:
        _, recording = read_bytes(tmp_path_factory, bytes(damaged_bytes))
    except FileFormatError as error:
        assert "damaged.mcap" in str(error)
        return
    got = [key(item) for item in recording.messages]
    assert is_subsequence(got, messages)
    if got != messages:
        assert recording.truncated or recording.skipped  # a loss is always reported


@FAST
@given(st.one_of(st.binary(max_size=300), st.builds(lambda tail: b"\x89MCAP0\r\n" + tail, st.binary(max_size=300))))
def test_garbage_is_not_an_mcap_file_or_an_empty_truncated_one(
    tmp_path_factory: pytest.TempPathFactory, garbage: bytes,
) -> None:
    try:
        _, recording = read_bytes(tmp_path_factory, garbage)
    except FileFormatError as error:
        assert "damaged.mcap" in str(error)
        return
    assert recording.messages == [] and recording.truncated


# ---------------------------------------------------------------- service configuration files
config_keys = st.sampled_from(["rigs", "hand_marker", "source_rate_hz", "queue_capacity", "metrics_interval_s",
                               "idle_end_s", "key_prefix", "zenoh", "segmenter", "bogus"])
config_values = st.one_of(
    json_value,
    st.lists(st.one_of(names, st.sampled_from(["*", "lab-$*", "$*$*", "a/b", "**", "#", "x$*y"])), max_size=3),
    st.sampled_from(["vmci", "a//b", "/x", "x/", "lab/vmci", "*", ""]),
    st.dictionaries(st.sampled_from(["mode", "listen", "connect", "rate_hz", "particles", "warmup_s", "nope"]),
                    st.one_of(json_value, st.lists(st.sampled_from(["tcp/127.0.0.1:7447", "nonsense", "udp/x:1"]))),
                    max_size=3),
)


@FAST
@given(st.dictionaries(config_keys, config_values, max_size=5))
def test_any_configuration_is_valid_or_a_clear_error_and_valid_ones_give_usable_key_expressions(
    tmp_path_factory: pytest.TempPathFactory, payload: dict[str, object],
) -> None:
    path = tmp_path_factory.mktemp("config") / "serve.json"
    path.write_text(json.dumps(payload))
    try:
        config = load_config(path)
    except FileFormatError as error:
        assert str(error).startswith(f"{path}: ")
        return
    assert config == parse_config(payload)
    for expression in config.frames_key_expressions():
        zenoh.KeyExpr(expression)  # a configuration that validates must not fail when the service subscribes


@FAST
@given(st.one_of(st.text(max_size=200), st.binary(max_size=200).map(lambda b: b.decode("latin-1"))),
       st.sampled_from(["serve.toml", "serve.json"]))
def test_any_config_file_text_is_valid_or_names_the_file(
    tmp_path_factory: pytest.TempPathFactory, text: str, name: str,
) -> None:
    path = tmp_path_factory.mktemp("config") / name
    path.write_text(text, encoding="utf-8")
    try:
        assert isinstance(load_config(path), ServiceConfig)
    except FileFormatError as error:
        assert str(error).startswith(f"{path}")


# ---------------------------------------------------------------- QTM RT byte streams
@settings(max_examples=80, deadline=None)
@given(st.binary(max_size=400), st.lists(st.integers(0, 400), max_size=8),
       st.sampled_from([64, 256, 1 << 24]))
def test_any_qtm_byte_stream_cut_anywhere_gives_the_same_packets_or_the_same_error(
    stream: bytes, cuts: list[int], limit: int,
) -> None:
    def decode(pieces: list[bytes]) -> tuple[list[bytes], str | None]:
        decoder = PacketDecoder(max_packet_size=limit)
        packets: list[bytes] = []
        try:
            for piece in pieces:
                decoder.feed(piece)
                packets += [encode_packet(p.type, p.payload) for p in decoder.packets()]
                assert decoder.buffered < max(limit, HEADER.size)  # never more than one packet held back
            decoder.close()
        except QtmProtocolError as error:
            return packets, str(error)
        return packets, None

    bounds = sorted({0, len(stream), *(min(c, len(stream)) for c in cuts)})
    whole = decode([stream])
    assert decode([stream[a:b] for a, b in zip(bounds, bounds[1:])]) == whole
    packets, error = whole
    assert stream.startswith(b"".join(packets))  # every packet is the bytes it was cut from
    assert (error is None) == (b"".join(packets) == stream)


@FAST
@given(st.binary(max_size=200))
def test_any_qtm_payload_parses_or_is_a_protocol_error(payload: bytes) -> None:
    for parse in (parse_data_3d, parse_text, parse_event, parse_parameters):
        with contextlib.suppress(QtmProtocolError):
            parse(payload)


@FAST
@given(st.binary(max_size=60), st.integers(0, 20))
def test_a_3d_component_with_any_marker_count_is_read_exactly_or_refused(tail: bytes, markers: int) -> None:
    component = struct.pack("<IHH", markers, 0, 0) + tail
    payload = struct.pack("<qII", 1, 2, 1) + struct.pack("<II", 8 + len(component), 1) + component
    try:
        frame = parse_data_3d(payload)
    except QtmProtocolError as error:
        assert "frame 2" in str(error) and len(tail) != 12 * markers
        return
    assert frame.positions.shape == (markers, 3) and len(tail) == 12 * markers
    assert frame.positions.tobytes() == tail
