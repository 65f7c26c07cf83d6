"""Qualisys' qtm-rt client against our QTM emulator, and the bridge from it onto real Zenoh sessions on loopback.

Everything binds 127.0.0.1 with OS-assigned ports; QTM discovery (a network
broadcast) is never used. Every wait has a timeout.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import os
import signal
import socket
import sys
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import numpy as np
import pytest
import qtm_rt
import zenoh
from qtm_rt import QRTCommandException, QRTEvent

from service_helpers import LoopbackSessions, subscribed, until
from vmci_services.programs.qtm_emulator import QTM_VERSION, MeasurementState, QtmEmulator
from vmci_services.programs.qualisys import (
    BridgeSettings,
    QtmUnavailable,
    QualisysBridge,
    UnknownMarkerError,
    open_connection,
)
from vmci_services.harness.qualisys_bench import run_qualisys_bench
from vmci_services.transport.zenoh_config import free_loopback_endpoint
from vmci_stream.io.qtm_tsv import QtmRecording, write_tsv
from vmci_stream.wire.keys import status_key
from vmci_stream.wire.messages import BridgeStatus, decode_message
from vmci_stream.qtm.framing import HEADER
from vmci_stream.qtm.packets import (
    COMPONENT_HEADER,
    DATA_HEADER,
    MARKERS_3D_HEADER,
    Frame3D,
    QtmEvent,
    build_command,
    build_data_3d,
    build_event,
    build_xml,
)
from vmci_stream.qtm.parameters import Parameters, build_parameters_xml, parse_parameters
from vmci_stream.wire.frames import BATCH_HOLD_S, FRAME_ENCODING, MocapFrame, decode_frames
from vmci_stream.wire.keys import frames_key
from vmci_stream.wire.messages import JSON_ENCODING, EndOfStream, decode_message

REPO = Path(__file__).resolve().parents[1]
LABELS = ("Hand top", "Thumb", "Box left")


def make_recording(frames: int, rate_hz: float, first_frame: int = 1) -> QtmRecording:
    """Positions exact in float32; the thumb is occluded every 7th frame."""
    index = np.arange(frames, dtype=np.float64)
    hand = np.stack([index * 0.5, index * -0.25, 100.0 + index * 0.125], axis=1)
    thumb = hand + [10.0, 20.0, 30.0]
    thumb[::7] = np.nan
    box = np.tile([500.0, -800.0, 0.0], (frames, 1))
    return QtmRecording(
        frame_numbers=first_frame + np.arange(frames), time_s=index / rate_hz,
        markers=dict(zip(LABELS, (hand, thumb, box))), rate_hz=rate_hz,
    )


@pytest.fixture
def pair(sessions: LoopbackSessions) -> tuple[zenoh.Session, zenoh.Session]:
    """(the bridge's session, listening; the subscriber's, connected to it)."""
    endpoint = free_loopback_endpoint()
    return sessions([endpoint], timestamping=False), sessions([], [endpoint], timestamping=False)


class Received:
    """What a subscriber sees of one rig: frames and end-of-stream on the frames key, and the bridge's status;
    ``arrivals`` names each in the order it came (a frame by its number, a status by its event)."""

    def __init__(self, session: zenoh.Session, rig: str) -> None:
        self.rig = rig
        self.frames: list[MocapFrame] = []
        self.ends: list[EndOfStream] = []
        self.statuses: list[BridgeStatus] = []
        self.arrivals: list[int | str] = []
        self.messages: list[tuple[int, list[int]]] = []
        """Each frames message: when it came (``time.monotonic_ns``, the emulator's clock) and its frame numbers."""
        # One subscriber for both keys: zenoh-python runs each subscriber's callback on a thread of its own, so
        # only one subscriber sees samples in the order they came (the bridge's one session sends them in order).
        self._subscriber = session.declare_subscriber(f"vmci/{rig}/*", self._on_sample)

    async def reached(self, bridge_side: zenoh.Session) -> None:
        """Until the bridge's session knows the subscription: what the bridge publishes from then on comes."""
        await subscribed(bridge_side, status_key(self.rig))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key == status_key(self.rig):
            self._on_status(sample)
        elif key == frames_key(self.rig):
            self._on_frames(sample)

    def _on_status(self, sample: zenoh.Sample) -> None:
        if str(sample.encoding) == JSON_ENCODING:  # anything else is not counted, and the tests miss it
            status = decode_message(sample.payload.to_bytes())
            self.statuses.append(status)
            self.arrivals.append(status.event)

    def _on_frames(self, sample: zenoh.Sample) -> None:
        # Told apart by their Zenoh encoding, as a receiver may: the bridge names it on every put.
        payload = sample.payload.to_bytes()
        if str(sample.encoding) == FRAME_ENCODING:
            frames = decode_frames(payload)
            self.messages.append((time.monotonic_ns(), [frame.frame_number for frame in frames]))
            self.frames.extend(frames)
            self.arrivals.extend(frame.frame_number for frame in frames)
        else:
            end = decode_message(payload)
            assert isinstance(end, EndOfStream)
            self.ends.append(end)
            self.arrivals.append("end of stream message")

    def ended(self) -> bool:
        return bool(self.ends) and bool(self.events("end_of_stream"))

    def events(self, *kinds: str) -> list[BridgeStatus]:
        return [status for status in self.statuses if status.event in kinds]


@asynccontextmanager
async def running(bridge: QualisysBridge) -> AsyncIterator[asyncio.Task[None]]:
    task = asyncio.create_task(bridge.run())
    try:
        yield task
    finally:
        bridge.stop()
        await asyncio.wait_for(task, 10)


@asynccontextmanager
async def serving(emulator: QtmEmulator) -> AsyncIterator[int]:
    port = await emulator.start()
    try:
        yield port
    finally:
        await emulator.stop()


def settings(port: int, **overrides: object) -> BridgeSettings:
    fields: dict[str, object] = dict(
        host="127.0.0.1", port=port, rig="rig1", backoff_initial_s=0.05, backoff_max_s=0.4,
        status_interval_s=0.2, wait_for_subscriber_s=5.0, command_timeout_s=2.0,
    )
    return BridgeSettings(**(fields | overrides))  # type: ignore[arg-type]


def assert_positions(frame: MocapFrame, recording: QtmRecording, first_frame: int) -> None:
    index = frame.frame_number - first_frame
    for name, xyz in frame.markers.items():
        want = recording.markers[name][index].astype(np.float32)
        assert np.array_equal(np.array(xyz, dtype=np.float32), want, equal_nan=True), (frame.frame_number, name)


async def test_qtm_rt_client_speaks_with_the_emulator() -> None:
    recording = make_recording(100, 250.0)
    emulator = QtmEmulator(recording)
    events: list[QRTEvent] = []
    async with serving(emulator) as port:
        connection = await asyncio.wait_for(qtm_rt.connect("127.0.0.1", port, on_event=events.append), 5)
        assert connection is not None
        other = await asyncio.wait_for(qtm_rt.connect("127.0.0.1", port, version="1.20"), 5)
        assert other is not None
        try:
            assert await connection.qtm_version() == QTM_VERSION.encode()
            assert await connection.byte_order() == b"Byte order is little endian"
            assert await asyncio.wait_for(connection.get_state(), 5) is QRTEvent.EventConnected
            assert parse_parameters(await connection.get_parameters(["3d"])) == Parameters(None, LABELS)
            assert parse_parameters(await connection.get_parameters(["general"])) == Parameters(250.0, None)
            assert b"\n<QTM_Parameters_Ver_1.20><General>" in await other.get_parameters(["all"])
            with pytest.raises(QRTCommandException, match="not available from the QTM emulator: 6d"):
                await connection.get_parameters(["6d"])
            with pytest.raises(QRTCommandException, match="not supported by the QTM emulator: 'takecontrol secret'"):
                await connection.take_control("secret")
            with pytest.raises(QRTCommandException, match=r"components not supported .*: 6d"):
                await connection.stream_frames(components=["6d"], on_packet=print)

            every: list[qtm_rt.QRTPacket] = []
            some: list[qtm_rt.QRTPacket] = []
            assert await connection.stream_frames(components=["3d"], on_packet=every.append) == b"Ok"
            await other.stream_frames(frames="frequency:50", components=["3d"], on_packet=some.append)
            await asyncio.wait_for(emulator.wait_finished(), 5)
            await until(lambda: QRTEvent.EventRTfromFileStopped in events, 10)
            await connection.stream_frames_stop()
        finally:
            connection.disconnect()
            other.disconnect()
    assert [packet.framenumber for packet in every] == list(range(1, 101))
    assert set(np.diff([packet.timestamp for packet in every])) == {4000}
    header, markers = every[7].get_3d_markers()
    assert header.marker_count == 3
    np.testing.assert_array_equal(np.array(markers, dtype=np.float32),
                                  np.stack([recording.markers[name][7] for name in LABELS]).astype(np.float32))
    assert all(math.isnan(c) for c in markers[1])
    # 50 of 250 Hz: every 5th frame of the one measurement, though this client asked later.
    assert set(np.diff([packet.framenumber for packet in some])) == {5}
    assert events == [QRTEvent.EventConnected, QRTEvent.EventRTfromFileStarted, QRTEvent.EventRTfromFileStopped]


async def test_a_measurement_plays_from_its_first_frame_however_late_its_playback_starts() -> None:
    """At 100 kHz a frame falls due every 10 us, less than the event loop takes to start the playback task:
    the frames due by then are sent at once, not skipped (a loaded host used to lose the first frames)."""
    emulator = QtmEmulator(make_recording(2000, 100_000.0))
    async with serving(emulator) as port:
        connection = await asyncio.wait_for(qtm_rt.connect("127.0.0.1", port), 5)
        assert connection is not None
        packets: list[qtm_rt.QRTPacket] = []
        try:
            await connection.stream_frames(components=["3d"], on_packet=packets.append)
            await asyncio.wait_for(emulator.wait_finished(), 10)
            await until(lambda: len(packets) == 2000, 10)
        finally:
            connection.disconnect()
    assert [packet.framenumber for packet in packets] == list(range(1, 2001))
    assert emulator.frames_played == 2000


async def test_bridge_publishes_qtm_frames_on_zenoh(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    bridge_side, subscriber_side = pair
    recording = make_recording(400, 500.0, first_frame=1000)
    emulator = QtmEmulator(recording)
    received = Received(subscriber_side, "rig1")
    await received.reached(bridge_side)
    async with serving(emulator) as port:
        bridge = QualisysBridge(settings(port, markers=("Hand top", "Thumb")), bridge_side)
        async with running(bridge):
            await asyncio.wait_for(emulator.wait_finished(), 10)
            await until(received.ended, 10)
    assert [frame.frame_number for frame in received.frames] == list(range(1000, 1400))
    for frame in received.frames:
        assert set(frame.markers) == {"Hand top", "Thumb"}
        assert frame.rig == "rig1" and frame.rate_hz == 500.0
        assert_positions(frame, recording, first_frame=1000)
    assert set(np.diff([frame.time_ns for frame in received.frames])) == {2_000_000}
    assert received.ends == [EndOfStream(rig="rig1", frames=400)]
    events = [s.event for s in received.statuses if s.event != "stats"]
    # "disconnected" comes when the bridge stops, and may still be on its way.
    assert events in (["connected", "stream_started", "end_of_stream"],
                      ["connected", "stream_started", "end_of_stream", "disconnected"])
    assert bridge.counters.lost == bridge.counters.gaps == bridge.counters.dropped == 0
    assert bridge.counters.frames == 400


async def test_bridge_at_a_requested_frequency_counts_no_gaps(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    bridge_side, subscriber_side = pair
    emulator = QtmEmulator(make_recording(300, 300.0))
    received = Received(subscriber_side, "rig1")
    await received.reached(bridge_side)
    async with serving(emulator) as port:
        bridge = QualisysBridge(settings(port, frequency_hz=40), bridge_side)
        async with running(bridge):
            await asyncio.wait_for(emulator.wait_finished(), 10)
            await until(received.ended, 10)
    numbers = [frame.frame_number for frame in received.frames]
    assert len(numbers) == 40 and set(np.diff(numbers)) <= {7, 8}
    assert {frame.rate_hz for frame in received.frames} == {40.0}
    assert set(received.frames[0].markers) == set(LABELS)
    assert bridge.counters.gaps == bridge.counters.lost == 0


async def test_unknown_marker_names_are_a_clear_error(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    bridge_side, subscriber_side = pair
    emulator = QtmEmulator(make_recording(10, 100.0))
    received = Received(subscriber_side, "rig1")
    await received.reached(bridge_side)
    async with serving(emulator) as port:
        bridge = QualisysBridge(settings(port, markers=("Hand top", "Wrist")), bridge_side)
        with pytest.raises(UnknownMarkerError) as caught:
            await asyncio.wait_for(bridge.run(), 10)
    assert str(caught.value) == (
        f"QTM at 127.0.0.1:{port} has no marker(s) ['Wrist']; its 3D labels are ['Hand top', 'Thumb', 'Box left']"
    )
    assert emulator.state is MeasurementState.WAITING
    await until(lambda: bool(received.events("error")), 10)
    assert received.events("error")[0].detail == str(caught.value)


async def test_bridge_survives_an_emulator_restart_and_counts_the_gap(
    pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    bridge_side, subscriber_side = pair
    recording = make_recording(1500, 500.0)
    emulator = QtmEmulator(recording)
    received = Received(subscriber_side, "rig1")
    await received.reached(bridge_side)
    async with serving(emulator) as port:
        bridge = QualisysBridge(settings(port), bridge_side)
        async with running(bridge):
            await until(lambda: len(received.frames) >= 200, 30)
            went_away = time.monotonic()
            await emulator.stop()
            # QTM stays away until the bridge has tried to reconnect and failed (it says so on its status).
            await until(lambda: any("cannot connect to QTM" in s.detail for s in received.events("error")), 30,
                        what="the bridge's failed reconnection")
            await emulator.start(port=port)
            back = time.monotonic()
            await asyncio.wait_for(emulator.wait_finished(), 30)
            await until(received.ended, 30)
    numbers = [frame.frame_number for frame in received.frames]
    jumps = [(before, after) for before, after in itertools.pairwise(numbers) if after != before + 1]
    assert len(jumps) == 1
    (before, after), lost = jumps[0], jumps[0][1] - jumps[0][0] - 1
    # The measurement's clock ran on while QTM was away: at least every frame that fell due meanwhile is lost
    # (the last one before fell due by the stop, the first one after no sooner than the start).
    assert lost >= (back - went_away) * 500 - 2, (lost, back - went_away)
    assert numbers[-1] == 1500 and len(numbers) + lost == 1500, (numbers[:3], jumps, bridge.counters)
    (gap,) = received.events("gap")
    assert (gap.lost, gap.frame_number, gap.detail) == (lost, after, f"after frame {before}")
    counters = bridge.counters
    # The second disconnection is the bridge's own, when it stopped.
    assert (counters.gaps, counters.lost, counters.connections, counters.disconnections) == (1, lost, 2, 2)
    assert received.events("stats")[-1].counters.lost == lost
    assert [s.event for s in received.statuses if s.event in ("connected", "disconnected")][:3] == [
        "connected", "disconnected", "connected"]
    assert any("cannot connect to QTM" in s.detail for s in received.events("error"))
    assert received.ends == [EndOfStream(rig="rig1", frames=len(numbers))]
    for frame in received.frames[::50]:
        assert_positions(frame, recording, first_frame=1)


@asynccontextmanager
async def bridged_at_500_hz(
    pair: tuple[zenoh.Session, zenoh.Session], frames: int,
) -> AsyncIterator[tuple[QtmEmulator, Sent, Received]]:
    """A 500 Hz emulator of ``frames`` frames, the bridge from it (25 frames per message), what the emulator sent
    (frame numbers) and what the subscriber received. The bridge publishes the hand marker alone: it is never
    occluded, so no reappearing marker sends a message early (every message is a whole 25 frames or held)."""
    bridge_side, subscriber_side = pair
    sent = Sent()
    emulator = QtmEmulator(make_recording(frames, 500.0), on_frame_sent=sent.add)
    received = Received(subscriber_side, "rig1")
    await received.reached(bridge_side)
    async with serving(emulator) as port, running(QualisysBridge(settings(port, status_interval_s=5.0, markers=("Hand top",)), bridge_side)):
        yield emulator, sent, received


class Sent(list[int]):
    """The frame numbers the emulator sent, in order, and when (``at``: ``time.monotonic_ns``)."""

    def __init__(self) -> None:
        super().__init__()
        self.at: dict[int, int] = {}

    def add(self, number: int, sent_ns: int) -> None:
        self.at[number] = sent_ns
        self.append(number)


async def test_frames_held_for_a_message_are_published_when_qtm_goes_away_mid_message(
    pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """25 frames per message at 500 Hz: when QTM goes away, the frames held for the message it did not finish
    go out at once, before the disconnection is reported (QTM never comes back here)."""
    async with bridged_at_500_hz(pair, 1500) as (emulator, sent, received):
        await until(lambda: len(received.frames) >= 200, 30)
        await emulator.stop()
        await until(lambda: "disconnected" in received.arrivals, 30, what="the bridge's disconnected status")
        last = sent[-1]
        await until(lambda: last in received.arrivals, 30, what=f"frame {last}, the last QTM sent before it went away")
    # The bridge publishes in the order things happened, on one session: the frames, then the status.
    assert received.arrivals.index(last) < received.arrivals.index("disconnected")
    assert [frame.frame_number for frame in received.frames] == sent


async def test_frames_held_for_a_message_are_published_after_their_hold_when_qtm_pauses_connected(
    pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """QTM pauses its playback mid-message and stays connected: the held frames go out once their 50 ms hold
    runs out (no sooner), while QTM is still paused; after the pause the stream goes on with every frame, none
    twice."""
    async with bridged_at_500_hz(pair, 600) as (emulator, sent, received):
        await until(lambda: len(sent) >= 110 and len(sent) % 25 not in (0, 1), 30)
        await emulator.pause()
        await until(lambda: bool(received.frames) and received.frames[-1].frame_number == sent[-1], 30,
                    what=f"frame {sent[-1]}, the last QTM sent before it paused")
        assert len(sent) % 25 not in (0, 1)  # the pause did leave frames held mid-message
        arrived_ns, held = received.messages[-1]
        emulator.resume()  # only now: the frames went out while QTM was paused
        await until(lambda: received.ended(), 30, what="the end of the measurement")
    # Held from when the bridge got the first of them (no sooner than QTM sent it) until the hold ran out.
    assert 0 < len(held) < 25
    assert arrived_ns - sent.at[held[0]] >= BATCH_HOLD_S * 1e9, (held, arrived_ns - sent.at[held[0]])
    assert [frame.frame_number for frame in received.frames] == sent == list(range(1, 601))
    assert not received.events("gap")


class FakeQtm:
    """A QTM that follows the protocol until ``streamframes``, then sends ``after_stream`` (and maybe hangs up)."""

    def __init__(self, greeting: bytes, after_stream: bytes = b"", hang_up: bool = False) -> None:
        self.greeting, self.after_stream, self.hang_up = greeting, after_stream, hang_up
        self.connections = 0

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        writer.write(self.greeting)
        try:
            while header := await reader.readexactly(HEADER.size):
                size, _ = HEADER.unpack(header)
                command = (await reader.readexactly(size - HEADER.size)).rstrip(b"\0").decode()
                if command.startswith("version"):
                    writer.write(build_command("Version set to 1.25"))
                elif command.startswith("getparameters"):
                    document = build_parameters_xml("1.25", frequency_hz=100, labels=("Hand top", "Thumb"))
                    writer.write(build_xml(document))
                elif command == "getstate":
                    writer.write(build_event(QtmEvent.CONNECTED))
                elif command.startswith("streamframes"):
                    writer.write(self.after_stream)
                    if self.hang_up:
                        await writer.drain()
                        writer.close()
                        return
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            writer.close()


GREETING = build_command("QTM RT Interface connected")
GOOD_FRAME = build_data_3d(Frame3D(0, 1, np.zeros((2, 3), np.float32)))
SHORT_3D = b"".join((  # a 3D component that declares 5 markers and holds none
    HEADER.pack(HEADER.size + DATA_HEADER.size + COMPONENT_HEADER.size + MARKERS_3D_HEADER.size, 3),
    DATA_HEADER.pack(0, 2, 1),
    COMPONENT_HEADER.pack(COMPONENT_HEADER.size + MARKERS_3D_HEADER.size, 1),
    MARKERS_3D_HEADER.pack(5, 0, 0),
))


@pytest.mark.parametrize(
    ("fake", "message"),
    [
        (FakeQtm(HEADER.pack(0, 1)), "packet at byte 0 declares size 0, below the 8-byte header"),
        (FakeQtm(GREETING + HEADER.pack(1 << 30, 2)), f"declares size {1 << 30}, above the limit"),
        (FakeQtm(GREETING, HEADER.pack(12, 42) + b"abcd"), "has unknown type 42"),
        (FakeQtm(GREETING, GOOD_FRAME[:30], hang_up=True), f"30 of {len(GOOD_FRAME)} bytes received"),
        (FakeQtm(GREETING, GOOD_FRAME + SHORT_3D),
         "frame 2: 3D component declares 5 markers (68 bytes) but holds 8 bytes"),
        (FakeQtm(GREETING, build_data_3d(Frame3D(0, 3, np.zeros((1, 3), np.float32)))),
         "frame 3 has 1 3D markers, the parameters label 2"),
        (FakeQtm(GREETING, HEADER.pack(8, 6)), "malformed packet from QTM: unpack requires a buffer of 1 bytes"),
    ],
    ids=["zero-size", "oversized", "unknown-type", "truncated", "short-3d", "marker-count", "empty-event"],
)
async def test_malformed_packets_are_a_clear_error_not_a_hang(
    pair: tuple[zenoh.Session, zenoh.Session], fake: FakeQtm, message: str,
) -> None:
    bridge_side, subscriber_side = pair
    server = await asyncio.start_server(fake.handle, "127.0.0.1", 0)
    received = Received(subscriber_side, "rig1")
    await received.reached(bridge_side)
    try:
        bridge = QualisysBridge(settings(server.sockets[0].getsockname()[1]), bridge_side)
        async with running(bridge):
            await until(lambda: bridge.counters.protocol_errors >= 2, 10)
    finally:
        server.close()
    assert any(message in s.detail for s in received.events("error"))
    assert bridge.counters.protocol_errors >= 2


async def test_a_silent_qtm_times_out_instead_of_hanging() -> None:
    async def silent(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await reader.read()

    server = await asyncio.start_server(silent, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    try:
        expected = f"QTM at 127.0.0.1:{port} did not answer 'version 1.25': TimeoutError"
        with pytest.raises(QtmUnavailable, match=expected):
            await asyncio.wait_for(
                open_connection("127.0.0.1", port, version="1.25", timeout_s=0.2, on_event=print, on_frame=print), 5
            )
    finally:
        server.close()


async def test_no_qtm_listening_is_qtm_unavailable(unused_tcp_port: int) -> None:
    with pytest.raises(QtmUnavailable, match=f"cannot connect to QTM at 127.0.0.1:{unused_tcp_port}"):
        await open_connection("127.0.0.1", unused_tcp_port, version="1.25", timeout_s=1.0, on_event=print,
                              on_frame=print)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


async def vmci(*arguments: str) -> asyncio.subprocess.Process:
    return await asyncio.create_subprocess_exec(
        sys.executable, "-m", "vmci_services.cli", *arguments, cwd=REPO,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, env=os.environ | {"PYTHONUNBUFFERED": "1"},
    )


async def test_emulator_command_serves_a_tsv_recording(tmp_path: Path) -> None:
    path = tmp_path / "demo.tsv"
    write_tsv(path, make_recording(50, 60.0))
    port = free_port()
    process = await vmci("qtm-emulator", str(path), "--port", str(port), "--rate", "120")
    ready = f"QTM emulator on 127.0.0.1:{port}: 3 markers, 50 frames at 120 Hz"
    said: list[str] = []
    try:
        async with asyncio.timeout(30):  # it says so once it listens
            while ready not in (line := (await process.stderr.readline()).decode()):
                assert line, f"the emulator exited without saying it listens: {''.join(said)}"
                said.append(line)
        connection = await qtm_rt.connect("127.0.0.1", port)
        assert connection is not None
        assert parse_parameters(await connection.get_parameters(["all"])) == Parameters(120.0, LABELS)
        connection.disconnect()
    finally:
        process.send_signal(signal.SIGINT)
        _, stderr = await asyncio.wait_for(process.communicate(), 30)
    assert process.returncode == 0, "".join(said) + stderr.decode()


async def test_bridge_command_reports_an_unknown_marker(unused_tcp_port: int) -> None:
    async with serving(QtmEmulator(make_recording(10, 100.0))) as port:
        process = await vmci("qualisys", "--host", "127.0.0.1", "--port", str(port), "--markers", "Hand top, Wrist",
                             "--listen", f"tcp/127.0.0.1:{unused_tcp_port}")
        _, stderr = await asyncio.wait_for(process.communicate(), 20)
    assert process.returncode == 2
    assert "has no marker(s) ['Wrist']; its 3D labels are ['Hand top', 'Thumb', 'Box left']" in stderr.decode()


async def test_bench_streams_every_frame_and_times_it() -> None:
    result = (await run_qualisys_bench(seconds=1.0, rate_hz=500.0))["qualisys"]
    assert (result["rate_hz"], result["frames_sent"], result["frames"], result["lost"]) == (500.0, 500, 500, 0)
    latency = result["latency_ms"]
    assert 0 < latency["p50"] <= latency["p99"] <= latency["max"]
