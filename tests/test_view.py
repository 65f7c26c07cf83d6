"""``vmci view`` watched with a WebSocket client written from the Foxglove WebSocket protocol's spec
(https://github.com/foxglove/ws-protocol, docs/spec.md), not with the SDK's code: it subscribes to the channels
the server advertises and receives the markers, the hand speed, the segment events (JSON and in the log) and the
metrics of a replay, in fresh sessions, with the handshake Lichtblick makes, and beside a client that stops
reading."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import re
import socket
import struct
import subprocess
import sys
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path

import pytest
import websockets
import zenoh
from mcap.records import Schema

from foxglove_reading import protobuf_class
from service_helpers import running, until
from vmci_services.programs.replay import replay
from vmci_services.programs.serve import SegmenterService
from vmci_services.programs.view import View, channel_specs, topic
from vmci_services.transport.zenoh_config import ANY_LOOPBACK_PORT, free_loopback_endpoint, session_config
from vmci_stream.io.foxglove_channels import START_WORDS, FoxgloveChannels
from vmci_stream.io.recording.reader import read_recording
from vmci_stream.io.recording.replay import replay_plan
from vmci_stream.service.config import ServiceConfig
from vmci_stream.sim.default_recording import DEFAULT_RECORDING
from vmci_stream.wire.foxglove_rules import schema_problems, value_problems
from vmci_stream.wire.frames import MocapFrame, decode_frame, encode_frame_values
from vmci_stream.wire.messages import (
    EndOfStream, Metrics, Percentiles, RejectionCounts, SegmentEvent, StartReason, StreamStarted, decode_message,
    encode_message,
)

MESSAGE_DATA = 0x01
"""Opcode of a server's binary messageData: u32 subscription id, u64 log time (ns), the payload."""
FOXGLOVE = ["foxglove.sdk.v1"]
LICHTBLICK = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
"""What Lichtblick's FoxgloveWebSocketPlayer offers, in its order: the older protocol first."""
TOPICS = {topic(spec.name) for spec in channel_specs()}
HAND = "Hand top"


@pytest.fixture
def session() -> Iterator[Callable[..., zenoh.Session]]:
    opened: list[zenoh.Session] = []

    def open_(listen: list[str] | None = None, connect: list[str] | None = None) -> zenoh.Session:
        opened.append(zenoh.open(session_config(listen or [ANY_LOOPBACK_PORT], connect or [], timestamping=True)))
        return opened[-1]

    yield open_
    for each in opened:
        each.close()


class FoxgloveClient:
    """Subscribes to every channel the server advertises, in one request as Foxglove does, as soon as it is
    advertised; keeps each message's log time and payload by topic, and every status the server sends."""

    def __init__(self, socket: websockets.ClientConnection) -> None:
        self.socket = socket
        self.server_info: dict[str, object] = {}
        self.channels: dict[str, dict[str, object]] = {}
        self.received: dict[str, list[tuple[int, bytes]]] = {}
        self.statuses: list[dict[str, object]] = []
        self.subscribed = asyncio.Event()
        """Set once the server has taken every subscription sent so far."""
        self._topic_of: dict[int, str] = {}
        self._pongs: set[asyncio.Task[None]] = set()

    async def run(self) -> None:
        async for frame in self.socket:
            if isinstance(frame, str):
                message = json.loads(frame)
                if message["op"] == "serverInfo":
                    self.server_info = message
                elif message["op"] == "advertise":
                    await self._subscribe(message["channels"])
                elif message["op"] == "status":
                    self.statuses.append(message)
            elif frame[0] == MESSAGE_DATA:
                subscription, log_time_ns = struct.unpack_from("<IQ", frame, 1)
                self.received.setdefault(self._topic_of[subscription], []).append((log_time_ns, bytes(frame[13:])))

    async def _subscribe(self, channels: list[dict[str, object]]) -> None:
        subscriptions = []
        for channel in channels:
            self.channels[str(channel["topic"])] = channel
            self._topic_of[len(self._topic_of) + 1] = str(channel["topic"])
            subscriptions.append({"id": len(self._topic_of), "channelId": channel["id"]})
        self.subscribed.clear()
        await self.socket.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
        # The protocol acknowledges no subscription, but the server handles a client's messages in order: the
        # pong to a ping sent after it says the subscription is in place. Awaited aside, so that reading goes on.
        pong = asyncio.create_task(self._subscribed_at(await self.socket.ping()))
        self._pongs.add(pong)
        pong.add_done_callback(self._pongs.discard)

    async def _subscribed_at(self, pong: asyncio.Future[float]) -> None:
        await pong
        self.subscribed.set()

    def payloads(self, topic: str) -> list[bytes]:
        return [data for _, data in self.received.get(topic, [])]

    def json(self, topic: str) -> list[dict[str, object]]:
        return [json.loads(data) for data in self.payloads(topic)]

    def decoded(self, topic: str) -> list[object]:
        """The protobuf messages of ``topic``, decoded with the schema the server advertised, as a reader does."""
        channel = self.channels[topic]
        schema = Schema(id=1, name=str(channel["schemaName"]), encoding="protobuf",
                        data=base64.b64decode(str(channel["schema"])))
        message_class = protobuf_class(schema)
        return [message_class.FromString(data) for data in self.payloads(topic)]


@contextlib.asynccontextmanager
async def watching(port: int, subprotocols: list[str] = FOXGLOVE) -> AsyncIterator[FoxgloveClient]:
    """A client connected to ``port``, subscribed to every channel advertised at its connection."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=subprotocols) as socket:
        client = FoxgloveClient(socket)
        reading = asyncio.create_task(client.run())
        await asyncio.wait_for(client.subscribed.wait(), 20)
        try:
            yield client
        finally:
            reading.cancel()


@contextlib.asynccontextmanager
async def running_view(endpoint: str, port: int, *options: str) -> AsyncIterator[subprocess.Popen[str]]:
    """``vmci view`` on ``port``, connected to ``endpoint``, as a user starts it."""
    view = subprocess.Popen([sys.executable, "-m", "vmci_services.cli", "view", "--port", str(port),
                             "--connect", endpoint, *options], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        line = await asyncio.wait_for(asyncio.to_thread(view.stdout.readline), 30)  # type: ignore[union-attr]
        assert f"on ws://127.0.0.1:{port}" in line, f"vmci view did not start: {line!r}"
        yield view
    finally:
        view.terminate()
        _, errors = view.communicate(timeout=20)
    assert view.returncode == 0, errors


def _frames(rig: str, count: int, *, first: int = 0) -> list[bytes]:
    """``count`` 500 Hz frames of a hand moving 1 mm a frame (500 mm/s) and one other marker."""
    return [encode_frame_values(rig, k, k * 2_000_000, 500.0, (HAND, "Elbow"), [float(k), 0.0, 0.0, 0.0, 100.0, 0.0])
            for k in range(first, first + count)]


async def _matched(session: zenoh.Session, key: str, what: str) -> None:
    """Once a publisher on ``key`` in ``session`` has a subscriber."""
    probe = session.declare_publisher(key)
    try:
        await until(lambda: probe.matching_status.matching, 10, what)
    finally:
        probe.undeclare()


async def _publishers(source: zenoh.Session, rig: str) -> dict[str, zenoh.Publisher]:
    """Publishers of ``rig``'s relayed keys, once the view subscribes to each (publications before are lost)."""
    publishers = {key: source.declare_publisher(f"vmci/{rig}/{key}", congestion_control=zenoh.CongestionControl.BLOCK)
                  for key in ("frames", "segments", "metrics")}
    await until(lambda: all(p.matching_status.matching for p in publishers.values()), 10, f"the view on {rig}'s keys")
    return publishers


def _event(rig: str, sequence: int, *, run_id: int = 1, epoch: int = 0) -> SegmentEvent:
    return SegmentEvent(rig=rig, sequence=sequence, epoch=epoch, run_id=run_id, status="final",
                        sample_index=10 * sequence, time_s=sequence / 2, segment_start_index=0, segment_start_s=0.0,
                        segment_end_index=10 * sequence, segment_end_s=sequence / 2, centre=2, posterior=0.9,
                        forced=False, emitted_at_s=sequence / 2 + 0.3, detection_delay_s=0.3, sample_rate_hz=20.0,
                        trigger_frame_number=sequence, processing_latency_ms=1.0)


def _metrics(rig: str) -> Metrics:
    return Metrics(rig=rig, sequence=0, wall_time_ns=1, interval_s=1.0, epoch=0, run_id=1, frames_in=25,
                   frames_accepted=25, dropped=0, occluded_frames=0, gaps=0, rejected=RejectionCounts(),
                   queue_depth=0, queue_capacity=1, events_published=1, processing_us=Percentiles(count=0),
                   frame_latency_ms=Percentiles(count=0), latency_ms=Percentiles(count=0), alive_particles=1,
                   state_bytes=1)


async def test_every_advertised_channel_delivers_in_20_fresh_sessions(
    session: Callable[..., zenoh.Session]
) -> None:
    """A fresh view each time, and a client that subscribes the moment a channel is advertised: no channel is
    refused (``Unknown channel ID``) and every channel delivers. One payload's 25 frames show 2 ms apart."""
    endpoint = free_loopback_endpoint()
    source = session([endpoint])
    for attempt in range(20):
        rig = f"fresh{attempt}"
        with contextlib.ExitStack() as stack:
            viewer = zenoh.open(session_config([ANY_LOOPBACK_PORT], [endpoint], timestamping=True))
            stack.callback(viewer.close)
            view = View(viewer, ["*"], port=0)
            stack.callback(view.close)
            async with running(view), watching(view.port) as client:
                assert set(client.channels) == TOPICS
                publishers = await _publishers(source, rig)
                publishers["segments"].put(encode_message(StreamStarted(
                    rig=rig, run_id=1, epoch=0, sequence=0, reason="service_started", first_frame_number=0,
                    first_time_ns=0)))
                publishers["frames"].put(b"".join(_frames(rig, 25)))
                publishers["segments"].put(encode_message(_event(rig, 0)))
                publishers["metrics"].put(encode_message(_metrics(rig)))
                publishers["segments"].put(encode_message(EndOfStream(rig=rig, frames=25, run_id=1)))
                await until(lambda: set(client.received) == TOPICS and len(client.payloads(topic("log"))) == 3
                            and len(client.payloads(topic("markers"))) == 25,
                            20, f"every channel of session {attempt}, and all 25 frames")
                for publisher in publishers.values():
                    publisher.undeclare()
        assert not client.statuses, f"session {attempt}: {client.statuses}"
        scene_times = [log_time for log_time, _ in client.received[topic("markers")]]
        assert [b - a for a, b in zip(scene_times, scene_times[1:])] == [2_000_000] * 24, f"session {attempt}"


async def test_lichtblicks_handshake_gets_the_same_session(session: Callable[..., zenoh.Session]) -> None:
    """Lichtblick offers ``foxglove.websocket.v1`` and ``foxglove.sdk.v1``: the server takes ``foxglove.sdk.v1`` and
    serves the same channels. Offered ``foxglove.websocket.v1`` alone (older Lichtblick), it refuses the handshake."""
    endpoint = free_loopback_endpoint()
    source = session([endpoint])
    viewer = session(connect=[endpoint])
    view = View(viewer, ["*"], port=0)
    try:
        async with running(view), watching(view.port, LICHTBLICK) as client:
            assert client.socket.subprotocol == "foxglove.sdk.v1"
            assert client.server_info["name"] == "vmci" and set(client.channels) == TOPICS
            publishers = await _publishers(source, "lab")
            publishers["frames"].put(b"".join(_frames("lab", 3)))
            await until(lambda: len(client.payloads(topic("markers"))) == 3, 20, "the markers of 3 frames")
            assert not client.statuses
        with pytest.raises(websockets.InvalidStatus, match="400"):
            async with websockets.connect(f"ws://127.0.0.1:{view.port}", subprotocols=LICHTBLICK[:1]):
                pass
    finally:
        view.close()


def test_every_start_reason_has_its_words() -> None:
    assert set(START_WORDS) == set(StartReason.__args__)  # type: ignore[attr-defined]


class Shown:
    """A :class:`~vmci_stream.io.foxglove_channels.ViewSink` keeping what it is given, by topic."""

    def __init__(self) -> None:
        self.written: dict[str, list[bytes]] = {}

    def write_view(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                   message_encoding: str, data: bytes, log_time_ns: int) -> None:
        self.written.setdefault(topic, []).append(data)

    def lines(self, rig: str) -> list[str]:
        import foxglove.messages

        log_class = protobuf_class(Schema(id=1, name="foxglove.Log", encoding="protobuf",
                                          data=bytes(foxglove.messages.Log.get_schema().data)))
        return [log_class.FromString(data).message for data in self.written.get(f"vmci/{rig}/log", [])]


def test_a_stream_ends_once_in_the_log() -> None:
    """Served by a segmenter, a rig's stream ends with the segmenter's end of stream, after the stream's last
    event, however late that comes; the source's end of stream (run_id 0, on its frames key) is shown only for a
    rig that no segmenter serves."""
    shown = Shown()
    view = FoxgloveChannels(shown)
    source_end = EndOfStream(rig="r", frames=3)

    def frames(rig: str = "r") -> list[MocapFrame]:
        return [decode_frame(f) for f in _frames(rig, 3)]

    def started(epoch: int, reason: StartReason) -> StreamStarted:
        return StreamStarted(rig="r", run_id=7, epoch=epoch, sequence=0, reason=reason, first_frame_number=0,
                             first_time_ns=0)

    def segmenter_end(epoch: int, timed_out: bool = False) -> EndOfStream:
        return EndOfStream(rig="r", frames=3, run_id=7, epoch=epoch, timed_out=timed_out)

    messages = [*frames(), started(0, "service_started"), source_end, segmenter_end(0),  # the source's end first
                *frames(), started(1, "end_of_stream"), segmenter_end(1), source_end,  # the segmenter's first
                *frames(), source_end, *frames(),  # the segmenter a stream behind
                started(2, "end_of_stream"), _event("r", 0, run_id=7, epoch=2), segmenter_end(2),
                started(3, "end_of_stream"), segmenter_end(3, timed_out=True), started(4, "idle_timeout"),
                *frames("alone"), EndOfStream(rig="alone", frames=3), *frames("alone"),
                EndOfStream(rig="alone", frames=3)]
    for at, message in enumerate(messages):
        view.add(message, at)
    again = ["stream restarted after its end of stream at frame 0", "end of stream after 3 frames"]
    event = shown.lines("r")[5]
    assert event.startswith("final change point at 0.00 s")
    assert shown.lines("r") == ["stream started at frame 0", "end of stream after 3 frames", *again,
                                again[0], event, again[1],
                                again[0], "end of stream after 3 frames (timed out)",
                                "stream restarted after its frames had stopped (idle timeout) at frame 0"]
    assert shown.lines("alone") == ["end of stream after 3 frames"] * 2


def test_the_hand_speed_starts_afresh_when_the_source_starts_again() -> None:
    """A second stream from time 0, without any end of stream between: no speed from the first stream's
    positions (whose times are later), so none negative."""
    shown = Shown()
    view = FoxgloveChannels(shown)
    again = [encode_frame_values("r", k, k * 2_000_000, 500.0, (HAND,), [1000.0 - k, 0.0, 0.0]) for k in range(50)]
    for at, frame in enumerate([*_frames("r", 50), *again]):
        view.add(decode_frame(frame), at)
    speeds = [json.loads(data)["speed_mm_s"] for data in shown.written["vmci/r/hand_speed"]]
    assert len(speeds) == 2 * 49 and speeds == pytest.approx([500.0] * 98)


def test_rig_names_from_the_network_are_remembered_up_to_a_cap() -> None:
    view = FoxgloveChannels(Shown(), max_rigs=8)
    for k in range(1000):
        view.add(decode_frame(_frames(f"rig{k}", 1)[0]), k)
        view.add(decode_frame(_frames("watched", 1, first=k + 1)[0]), k)  # heard from all along: kept
    assert list(view._rigs) == [f"rig{k}" for k in range(993, 1000)] + ["watched"]


def _topics_of_layout() -> set[str]:
    layout = (Path(__file__).parents[1] / "docs" / "foxglove-layout.json").read_text()
    return set(re.findall(r"vmci/\w+", layout))


async def test_view_relays_two_streams_of_a_replay_to_a_foxglove_websocket_client(
    session: Callable[..., zenoh.Session], unused_tcp_port: int
) -> None:
    """``vmci view`` as a user runs it, beside the segmenter, watched by a client making Lichtblick's handshake
    while a recording is replayed twice: each frame shows at its own time, every event arrives (JSON and log
    line) in order, each stream has one start and one end line, and the second stream's speed is not negative."""
    endpoint = free_loopback_endpoint()
    serving = session([endpoint])
    service = SegmenterService(serving, ServiceConfig(metrics_interval_s=0.2))
    client = session(connect=[endpoint])
    recording = read_recording(DEFAULT_RECORDING)
    plan = replay_plan(recording, frame_limit=2500)  # 5 s of 500 Hz frames
    first = recording.frames()[0].frame_number
    events: list[SegmentEvent] = []

    def end_lines() -> list[str]:
        return [line.message for line in watcher.decoded(topic("log"))  # type: ignore[attr-defined]
                if line.message.startswith("end of stream")]  # type: ignore[attr-defined]

    sink = client.declare_subscriber("vmci/*/segments", lambda sample: events.append(
        m) if isinstance(m := decode_message(sample.payload.to_bytes()), SegmentEvent) else None)
    async with running(service):
        # Publications before a subscription reaches the publisher's session are lost to it: the segmenter's
        # reaches the replayer's and the test's reaches the segmenter's (nothing else subscribes yet), then the
        # view's reach both (it alone subscribes to metrics, which it declares last).
        await _matched(client, "vmci/probe/frames", "the segmenter subscribed to the frames keys")
        await _matched(serving, "vmci/probe/segments", "the test subscribed to the segments keys")
        async with running_view(endpoint, unused_tcp_port), watching(unused_tcp_port, LICHTBLICK) as watcher:
            await _matched(serving, "vmci/probe/metrics", "the view subscribed, at the segmenter")
            await _matched(client, "vmci/probe/metrics", "the view subscribed, at the replayer")
            for stream in (1, 2):
                await replay(client, plan, speed=4.0)
                await until(lambda: len(end_lines()) >= stream, 30, f"the end line of stream {stream}")
            await until(lambda: len(watcher.payloads(topic("segment_events"))) == len(events)
                        and len(watcher.payloads(topic("markers"))) == 2 * 2500, 20, "every event and frame")
    sink.undeclare()
    assert not watcher.statuses
    assert set(watcher.channels) == TOPICS and _topics_of_layout() <= TOPICS, sorted(_topics_of_layout())
    assert watcher.channels[topic("markers")]["schemaName"] == "foxglove.SceneUpdate"
    for name, channel in watcher.channels.items():  # what Foxglove's JSON-schema parser takes
        if channel["encoding"] == "json":
            schema = json.loads(str(channel["schema"]))
            assert not schema_problems(schema), name
            assert not [p for message in watcher.json(name) for p in value_problems(schema, message)], name

    # Every frame is relayed at its own time: one scene and one speed each, in order.
    scene_times = [log_time for log_time, _ in watcher.received[topic("markers")]]
    assert scene_times == sorted(set(scene_times))
    assert all(len(s.entities[0].spheres) <= 3 for s in watcher.decoded(topic("markers")))  # type: ignore[attr-defined]
    speeds = watcher.json(topic("hand_speed"))
    assert len(speeds) > 2 * 2400 and min(s["speed_mm_s"] for s in speeds) >= 0  # type: ignore[operator]
    assert max(s["speed_mm_s"] for s in speeds) > 100  # type: ignore[operator]

    # Every event arrives as published, in order: as JSON, and as a log line.
    assert len(events) >= 4 and [SegmentEvent(**e) for e in watcher.json(topic("segment_events"))] == events
    lines = [line.message for line in watcher.decoded(topic("log"))]  # type: ignore[attr-defined]
    shown = [line for line in lines if "change point at" in line]
    assert shown == [f"final change point at {e.time_s:.2f} s (segment {e.segment_start_s:.2f}-"
                     f"{e.segment_end_s:.2f} s, centre {e.centre}, posterior {e.posterior:.2f}, decided "
                     f"{e.detection_delay_s:.2f} s later{', forced' if e.forced else ''})" for e in events]
    # Each stream: its start line, its events, its end line (after its last event), whatever the segmenter's lag.
    epochs = iter(e.epoch for e in events)
    outline = [f"an event of epoch {next(epochs)}" if "change point at" in line else
               re.sub(r"after \d+ frames", "after N frames", line) for line in lines]  # N: what the segmenter took
    per_epoch = [sum(e.epoch == epoch for e in events) for epoch in (0, 1)]
    assert outline == [f"stream started at frame {first}", *["an event of epoch 0"] * per_epoch[0],
                       "end of stream after N frames", f"stream restarted after its end of stream at frame {first}",
                       *["an event of epoch 1"] * per_epoch[1], "end of stream after N frames"]
    metrics = [decode_message(data) for data in watcher.payloads(topic("metrics"))]
    assert metrics and all(isinstance(m, Metrics) and m.rig == "rig1" for m in metrics)


async def test_a_client_that_stops_reading_holds_a_bounded_backlog_and_holds_back_no_other(
    session: Callable[..., zenoh.Session], unused_tcp_port: int
) -> None:
    """A client stops reading while frames of 255 markers (a 36 kB scene each) stream: the view keeps at most its
    backlog of messages for it, dropping the oldest, and another client receives every frame and every event.

    What the stalled client finds once it reads again is what the view queued for it (at most ``--backlog``
    messages) and what the kernel's socket buffers held between them (the view's send buffer, at most the
    system's ``tcp_wmem`` maximum, and the stalled client's small receive buffer)."""
    backlog = 128
    endpoint = free_loopback_endpoint()
    source = session([endpoint])
    names = (HAND, *(f"m{k}" for k in range(254)))
    frames = [encode_frame_values("lab", k, k * 2_000_000, 500.0, names, [float(k), 0.0, 0.0] * 255)
              for k in range(1200)]
    events = [_event("lab", k) for k in range(12)]
    async with running_view(endpoint, unused_tcp_port, "--backlog", str(backlog)):
        receiving = socket.socket()
        receiving.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # the kernel holds little on its side
        receiving.connect(("127.0.0.1", unused_tcp_port))
        async with websockets.connect(f"ws://127.0.0.1:{unused_tcp_port}", subprotocols=FOXGLOVE, sock=receiving,
                                      max_queue=1) as socket_of_stalled, watching(unused_tcp_port) as reader:
            stalled = FoxgloveClient(socket_of_stalled)
            reading = asyncio.create_task(stalled.run())
            await asyncio.wait_for(stalled.subscribed.wait(), 20)
            reading.cancel()  # from now on it reads nothing
            publishers = await _publishers(source, "lab")
            for k, frame in enumerate(frames):
                publishers["frames"].put(frame)
                if k % 100 == 50:
                    publishers["segments"].put(encode_message(events[k // 100]))
                if k % 50 == 49:
                    # The reading client has the same backlog: on a loaded machine it must not fall a backlog
                    # behind, or the view rightly drops for it too. The stalled one gets no such wait.
                    await until(lambda k=k: len(reader.payloads(topic("markers"))) > k, 60, "the reader keeping up")
            await until(lambda: len(reader.payloads(topic("markers"))) == len(frames)
                        and len(reader.payloads(topic("segment_events"))) == len(events), 60,
                        "every scene and event at the client that reads")
            reading = asyncio.create_task(stalled.run())
            await until(lambda: any(speed["time_ns"] == (len(frames) - 1) * 2_000_000
                                    for speed in stalled.json(topic("hand_speed"))), 30, "the newest frame, stalled")
            reading.cancel()
    assert [SegmentEvent(**e) for e in reader.json(topic("segment_events"))] == events
    assert len(reader.payloads(topic("hand_speed"))) == len(frames) - 1 and not reader.statuses
    scene_bytes = min(len(scene) for scene in reader.payloads(topic("markers")))
    send_buffer = int(Path("/proc/sys/net/ipv4/tcp_wmem").read_text().split()[2])
    in_the_kernel = (send_buffer + (1 << 20)) // scene_bytes  # and 1 MiB for the stalled client's own buffers
    assert backlog + in_the_kernel < len(frames), "too few frames to fill what holds them"
    kept = len(stalled.payloads(topic("markers")))
    assert kept <= backlog + in_the_kernel, f"{kept} of {len(frames)} scenes kept for the stalled client"


def test_view_with_a_bad_port_or_backlog_says_so() -> None:
    for option, value, says in (("--port", "70000", "--port must be 1..65535"),
                                ("--backlog", "0", "--backlog must be 1..1000000")):
        result = subprocess.run([sys.executable, "-m", "vmci_services.cli", "view", option, value],
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == 2 and says in result.stderr

