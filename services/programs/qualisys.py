"""``vmci qualisys --host H``: bridge a Qualisys QTM real-time stream onto Zenoh.

The bridge talks to QTM with Qualisys' ``qtm-rt`` client, reads the capture
frequency and 3D marker labels (``getparameters general 3d``), streams 3D
frames (``allframes`` or ``frequency:N``) and publishes each one, with QTM's
timestamp and frame number and the configured markers, on ``vmci/<rig>/frames``.
When QTM goes away it reconnects with exponential backoff and carries on.

When QTM's measurement ends (capture or RT-from-file stopped, measurement
closed, QTM shutting down) it publishes :class:`~vmci_stream.wire.messages.EndOfStream`
on the frames key, as the replayer does; a dropped connection is not an end
of stream.

It reports on ``vmci/<rig>/status`` (JSON, :class:`~vmci_stream.wire.messages.BridgeStatus`):
``connected`` / ``disconnected`` (the TCP session with QTM), ``stream_started`` /
``end_of_stream`` (with the QTM event that caused it),
``gap`` (frame numbers skipped: frames lost, ``lost`` says how many; this
includes the frames QTM produced while the connection was down),
``frame_numbers_restarted`` (numbers went backwards without an end of stream),
``error`` (QTM unreachable, a refused command, a protocol error: the detail
says which and what), and ``stats`` every
``--status-interval`` seconds. Every message carries the cumulative
:class:`~vmci_stream.wire.messages.BridgeCounters`.

Why not ``qtm_rt.connect``: its receiver spins forever, blocking the event
loop, on a packet header whose size is below 8 bytes, its version handshake
has no timeout, and commands pending when the connection drops never finish.
:func:`open_connection` builds the same ``qtm-rt`` connection on a protocol
that checks the framing first, times the handshake out and fails pending
commands on disconnect.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass

import msgspec
import numpy as np
import zenoh
from qtm_rt import QRTCommandException, QRTConnection, QRTEvent, QRTPacket
from qtm_rt.protocol import QTMProtocol

from vmci_services.transport import encodings
from vmci_services.transport.zenoh_config import (
    add_batch_hold_argument,
    add_zenoh_arguments,
    config_from_args,
    open_session,
    wait_matched,
)
from vmci_stream.errors import InputError
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.qtm.framing import PacketDecoder, QtmProtocolError, encode_packet
from vmci_stream.qtm.packets import Frame3D, QtmEvent, parse_data_3d
from vmci_stream.qtm.parameters import parse_parameters
from vmci_stream.wire.frames import BATCH_HOLD_S, FrameBatcher, MocapFrame, encode_frame, frames_per_message
from vmci_stream.wire.keys import frames_key, status_key
from vmci_stream.wire.messages import BridgeCounters, BridgeEvent, BridgeStatus, EndOfStream, encode_message

LOG = logging.getLogger("vmci.qualisys")

DEFAULT_PORT = 22223
STREAM_START_EVENTS = frozenset({QtmEvent.CAPTURE_STARTED, QtmEvent.RT_FROM_FILE_STARTED})
STREAM_END_EVENTS = frozenset(
    {QtmEvent.CAPTURE_STOPPED, QtmEvent.RT_FROM_FILE_STOPPED, QtmEvent.CONNECTION_CLOSED, QtmEvent.QTM_SHUTTING_DOWN}
)
EventHandler = Callable[[QRTEvent], None]
class UnknownMarkerError(InputError):
    """A configured marker QTM does not label; the message lists the ones it does."""


class QtmUnavailable(ConnectionError):
    """QTM cannot be reached, or refused the session."""


@dataclass(frozen=True)
class BridgeSettings:
    host: str
    port: int = DEFAULT_PORT
    rig: str = "qualisys"
    markers: tuple[str, ...] | None = None
    """Marker labels to publish; None publishes every labelled marker."""
    frequency_hz: int | None = None
    """Ask QTM for about this many frames per second (``frequency:N``); None streams ``allframes``."""
    version: str = "1.25"
    command_timeout_s: float = 5.0
    backoff_initial_s: float = 0.25
    backoff_max_s: float = 8.0
    status_interval_s: float = 1.0
    wait_for_subscriber_s: float = 0.0
    """Before streaming, wait up to this long for a subscriber to the frames key."""
    max_queued_frames: int = 5000
    """Frames waiting for publication beyond which new ones are dropped (10 s at 500 Hz)."""
    batch_hold_s: float = BATCH_HOLD_S
    """Longest a frame waits to be published with later ones (:func:`frames_per_message`); 0 sends each alone."""


class _CheckedProtocol(QTMProtocol):
    """``qtm-rt``'s protocol behind our framing check; fails pending commands when the connection ends."""

    def __init__(self, loop: asyncio.AbstractEventLoop, on_event: EventHandler) -> None:
        super().__init__(loop=loop, on_event=on_event)
        self._framing = PacketDecoder()
        self.error: QtmProtocolError | None = None
        self.closed: asyncio.Future[None] = loop.create_future()

    def data_received(self, data: bytes) -> None:
        if self.error is not None:
            return
        try:
            self._framing.feed(data)
            for packet in self._framing.packets():
                super().data_received(encode_packet(packet.type, packet.payload))
        except QtmProtocolError as error:
            self._fail(error)
        except (struct.error, ValueError) as error:
            # qtm-rt's own parsing of a packet it could not read (short event, unknown component ...).
            self._fail(QtmProtocolError(f"malformed packet from QTM: {error}"))

    def connection_lost(self, exc: Exception | None) -> None:
        if self.error is None:
            try:
                self._framing.close()
            except QtmProtocolError as error:
                self.error = error
        failure = self.error or ConnectionError("QTM closed the connection" + (f": {exc}" if exc else ""))
        for future in self.request_queue:
            if not future.done():
                future.set_exception(failure)
        self.request_queue.clear()
        super().connection_lost(exc)
        if not self.closed.done():
            self.closed.set_result(None)

    def _fail(self, error: QtmProtocolError) -> None:
        self.error = error
        if self.transport is not None:
            self.transport.abort()


async def open_connection(
    host: str, port: int, *, version: str, timeout_s: float, on_event: EventHandler
) -> tuple[QRTConnection, _CheckedProtocol]:
    """What ``qtm_rt.connect`` does, on a checked protocol; raises :class:`QtmUnavailable` where it returns None."""
    loop = asyncio.get_running_loop()
    try:
        _, protocol = await asyncio.wait_for(
            loop.create_connection(lambda: _CheckedProtocol(loop, on_event), host, port), timeout_s
        )
    except OSError as error:
        raise QtmUnavailable(f"cannot connect to QTM at {host}:{port}: {str(error) or type(error).__name__}") from error
    try:
        await asyncio.wait_for(protocol.set_version(version), timeout_s)
    except BaseException as error:
        # A protocol error, a cancellation or anything else: the half-open session must not linger.
        if protocol.transport is not None:
            protocol.transport.abort()
        if protocol.error is not None:
            raise protocol.error from error
        if isinstance(error, QRTCommandException):
            raise QtmUnavailable(f"QTM at {host}:{port} refused RT protocol version {version}: {error}") from error
        if isinstance(error, OSError):
            raise QtmUnavailable(
                f"QTM at {host}:{port} did not answer 'version {version}': {str(error) or type(error).__name__}"
            ) from error
        raise
    return QRTConnection(protocol, timeout=timeout_s), protocol


@dataclass(frozen=True, slots=True)
class _Subscription:
    """What one session asked QTM for: which of its labelled markers, and how many frames per second."""

    names: tuple[str, ...]
    indices: np.ndarray
    label_count: int
    rate_hz: float
    """QTM's capture rate, or the ``frequency:N`` asked for when lower."""
    frame_step: float
    """Expected frame-number increment between consecutive frames."""


@dataclass(frozen=True, slots=True)
class _ReceivedFrame:
    frame: Frame3D
    subscription: _Subscription


@dataclass(frozen=True, slots=True)
class _StatusNote:
    event: BridgeEvent
    detail: str = ""


@dataclass(frozen=True, slots=True)
class _QtmEventNote:
    event: QtmEvent


class QualisysBridge:
    """QTM -> Zenoh: ``await run()`` until ``stop()``; an unknown marker ends it with :class:`UnknownMarkerError`.

    The caller owns the Zenoh session. Frames, QTM events and status notes go
    through one queue, so their publications keep the order they happened in.
    """

    def __init__(self, settings: BridgeSettings, session: zenoh.Session) -> None:
        self.settings = settings
        self.counters = BridgeCounters()
        # Blocking rather than dropping under congestion: QTM then drops frames for the bridge, and the
        # frame-number gaps count them, where a Zenoh drop would go unseen.
        self._frames = session.declare_publisher(
            frames_key(settings.rig), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._status = session.declare_publisher(status_key(settings.rig), encoding=encodings.JSON)
        self._queue: asyncio.Queue[_ReceivedFrame | _StatusNote | _QtmEventNote | None] = asyncio.Queue()
        self._stopping = asyncio.Event()
        self._subscription: _Subscription | None = None
        self._last_frame_number: int | None = None
        self._streaming = False
        self._stream_frames = 0
        """Frames published since the stream started, for its end-of-stream message."""
        self._batcher: FrameBatcher | None = None

    def stop(self) -> None:
        self._stopping.set()

    async def run(self) -> None:
        publishing = asyncio.create_task(self._publish_loop())
        publishing.add_done_callback(self._stop_if_failed)
        reporting = asyncio.create_task(self._report_loop())
        try:
            await wait_matched([self._frames], self.settings.wait_for_subscriber_s)
            await self._connect_loop()
        finally:
            reporting.cancel()
            self._queue.put_nowait(None)
            await asyncio.gather(reporting, return_exceptions=True)
            try:
                await publishing
            finally:
                self._frames.undeclare()
                self._status.undeclare()

    def _stop_if_failed(self, publishing: asyncio.Task[None]) -> None:
        if not publishing.cancelled() and publishing.exception() is not None:
            self.stop()

    async def _connect_loop(self) -> None:
        delay = self.settings.backoff_initial_s
        while not self._stopping.is_set():
            session = asyncio.create_task(self._stream_once())
            stopping = asyncio.create_task(self._stopping.wait())
            await asyncio.wait({session, stopping}, return_when=asyncio.FIRST_COMPLETED)
            stopping.cancel()
            if not session.done():
                session.cancel()
                await asyncio.gather(session, return_exceptions=True)
                return
            try:
                session.result()
                delay = self.settings.backoff_initial_s
            except UnknownMarkerError as error:
                self._queue.put_nowait(_StatusNote("error", str(error)))
                raise
            except (QtmUnavailable, QtmProtocolError, QRTCommandException, OSError) as error:
                if isinstance(error, QtmProtocolError):
                    self.counters.protocol_errors += 1
                LOG.warning("%s; retrying in %.2g s", error, delay)
                self._queue.put_nowait(_StatusNote("error", str(error)))
            try:
                await asyncio.wait_for(self._stopping.wait(), delay)
            except TimeoutError:
                delay = min(delay * 2, self.settings.backoff_max_s)

    async def _stream_once(self) -> None:
        """One session with QTM, from connecting to the connection's end."""
        settings = self.settings
        connection, protocol = await open_connection(
            settings.host, settings.port, version=settings.version, timeout_s=settings.command_timeout_s,
            on_event=self._on_event,
        )
        where = f"QTM at {settings.host}:{settings.port}"
        connected = False
        try:
            parameters = parse_parameters(await connection.get_parameters(["general", "3d"]))
            if parameters.labels is None or parameters.frequency_hz is None:
                raise QtmProtocolError(f"{where} sent parameters without a General or a 3D section")
            self._subscription = self._subscribe(parameters.labels, parameters.frequency_hz, where)
            frames = "allframes" if settings.frequency_hz is None else f"frequency:{settings.frequency_hz}"
            connected = True
            self.counters.connections += 1
            self._queue.put_nowait(_StatusNote(
                "connected", f"{where}, {len(parameters.labels)} markers at {parameters.frequency_hz:g} Hz, {frames}"
            ))
            # Not qtm-rt's get_state: the state comes back as an event, and on_event is where the bridge
            # follows events; get_state's own wait for it races with cancellation.
            protocol.send_command("getstate", callback=False)
            await connection.stream_frames(frames=frames, components=["3d"], on_packet=self._on_packet)
            LOG.info("streaming %s from %s", frames, where)
            await protocol.closed
            if protocol.error is not None:
                raise protocol.error
            LOG.warning("%s closed the connection", where)
        finally:
            if connection.has_transport():
                connection.disconnect()
            if connected:
                self.counters.disconnections += 1
                self._queue.put_nowait(_StatusNote("disconnected", where))

    def _subscribe(self, labels: tuple[str, ...], capture_rate_hz: float, where: str) -> _Subscription:
        names = self.settings.markers or labels
        unknown = [name for name in names if name not in labels]
        if unknown or not names:
            raise UnknownMarkerError(
                f"{where} has no marker(s) {unknown}; its 3D labels are {list(labels)}"
                if unknown else f"{where} labels no 3D markers"
            )
        requested = self.settings.frequency_hz
        frame_step = 1.0 if requested is None else max(1.0, capture_rate_hz / requested)
        return _Subscription(
            tuple(names), np.array([labels.index(name) for name in names]), len(labels),
            capture_rate_hz / frame_step, frame_step,
        )

    def _on_packet(self, packet: QRTPacket) -> None:
        # Runs inside qtm-rt's data_received on the event loop: decode and queue, nothing more.
        frame = parse_data_3d(packet.data)
        subscription = self._subscription
        assert subscription is not None
        if len(frame.positions) != subscription.label_count:
            raise QtmProtocolError(
                f"frame {frame.frame_number} has {len(frame.positions)} 3D markers, "
                f"the parameters label {subscription.label_count}"
            )
        if self._queue.qsize() >= self.settings.max_queued_frames:
            self.counters.dropped += 1
            return
        self._queue.put_nowait(_ReceivedFrame(frame, subscription))

    def _on_event(self, event: QRTEvent) -> None:
        self._queue.put_nowait(_QtmEventNote(QtmEvent(event.value)))

    async def _publish_loop(self) -> None:
        while (item := await self._next_item()) is not None:
            if isinstance(item, _ReceivedFrame):
                self._publish_frame(item)
                continue
            self._flush_frames()  # what follows a frame is published after it
            if isinstance(item, _QtmEventNote):
                self._follow_qtm_event(item.event)
            else:
                self._publish_status(item.event, item.detail)
        self._flush_frames()

    async def _next_item(self) -> _ReceivedFrame | _StatusNote | _QtmEventNote | None:
        """The next queued item; held frames are published when none comes within their hold time."""
        due = self._batcher.due(self.settings.batch_hold_s) if self._batcher is not None else None
        if due is None:
            return await self._queue.get()
        try:
            async with asyncio.timeout(due - asyncio.get_running_loop().time()):
                return await self._queue.get()
        except TimeoutError:
            self._flush_frames()
            return await self._queue.get()

    def _flush_frames(self) -> None:
        self._put_frames(self._batcher.flush() if self._batcher is not None else None)

    def _end_batch(self) -> None:
        """Publish the held frames; the next frame starts the batching of a new stream (it goes out alone)."""
        self._put_frames(self._batcher.end_stream() if self._batcher is not None else None)

    def _put_frames(self, payload: bytes | None) -> None:
        if payload is not None:
            self._frames.put(payload, encoding=encodings.FRAME)

    def _publish_frame(self, item: _ReceivedFrame) -> None:
        frame, subscription = item.frame, item.subscription
        if not self._streaming:
            # Frames without a start event: QTM's preview, or a session joined mid-measurement.
            self._start_stream("frames arrived")
        self._account(frame.frame_number, subscription.frame_step)
        positions = frame.positions[subscription.indices].tolist()
        encoded = encode_frame(MocapFrame(
            rig=self.settings.rig,
            frame_number=frame.frame_number,
            time_ns=frame.timestamp_us * 1000,
            markers={name: tuple(xyz) for name, xyz in zip(subscription.names, positions, strict=True)},
            rate_hz=subscription.rate_hz,
        ))
        frames = frames_per_message(subscription.rate_hz, self.settings.batch_hold_s)
        if self._batcher is None or self._batcher.frames != frames:
            self._end_batch()
            self._batcher = FrameBatcher(frames)
        self._put_frames(self._batcher.add(encoded, asyncio.get_running_loop().time()))
        self.counters.frames += 1
        self._stream_frames += 1

    def _account(self, frame_number: int, frame_step: float) -> None:
        last, self._last_frame_number = self._last_frame_number, frame_number
        if last is None:
            return
        delta = frame_number - last
        if delta <= 0:
            LOG.warning("frame numbers went back from %d to %d", last, frame_number)
            self._publish_status("frame_numbers_restarted", f"from {last} to {frame_number}")
            return
        lost = round(delta / frame_step) - 1
        if lost > 0:
            self.counters.gaps += 1
            self.counters.lost += lost
            LOG.warning("gap: %d frames lost between frames %d and %d", lost, last, frame_number)
            self._publish_status("gap", f"after frame {last}", lost=lost)

    def _follow_qtm_event(self, event: QtmEvent) -> None:
        LOG.info("QTM event: %s", event.name)
        if event in STREAM_START_EVENTS and not self._streaming:
            self._start_stream(event.name)
        elif event in STREAM_END_EVENTS and self._streaming:
            self._end_batch()
            self._streaming = False
            self._frames.put(encode_message(EndOfStream(rig=self.settings.rig, frames=self._stream_frames)),
                             encoding=encodings.JSON)
            self._publish_status("end_of_stream", event.name)
            self._last_frame_number = None

    def _start_stream(self, reason: str) -> None:
        self._end_batch()
        self._streaming = True
        self._last_frame_number = None
        self._stream_frames = 0
        self._publish_status("stream_started", reason)

    def _publish_status(self, event: BridgeEvent, detail: str = "", *, lost: int = 0) -> None:
        self._status.put(encode_message(BridgeStatus(
            rig=self.settings.rig, event=event, time_ns=time.time_ns(), frame_number=self._last_frame_number,
            lost=lost, detail=detail, counters=msgspec.structs.replace(self.counters),
        )))

    async def _report_loop(self) -> None:
        while True:
            await asyncio.sleep(self.settings.status_interval_s)
            self._publish_status("stats")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", required=True, help="address of the computer running QTM")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help="QTM's little-endian RT port (default: %(default)s)")
    parser.add_argument("--rig", default="qualisys",
                        help="rig name in the Zenoh keys vmci/<rig>/... (default: %(default)s)")
    parser.add_argument("--markers", default=None,
                        help=f'comma-separated marker labels to publish, e.g. "{HAND_MARKER},Thumb" (default: all)')
    parser.add_argument("--frequency", type=int, default=None, metavar="N",
                        help="ask QTM for about N frames per second (default: every frame)")
    parser.add_argument("--status-interval", type=float, default=1.0, metavar="S",
                        help="seconds between stats messages on vmci/<rig>/status (default: %(default)s)")
    add_batch_hold_argument(parser)
    parser.add_argument("--wait-for-subscriber", type=float, default=0.0, metavar="S",
                        help="wait up to S seconds for a frames subscriber before streaming (default: %(default)s)")
    add_zenoh_arguments(parser, "connects")


def main(args: argparse.Namespace) -> int:
    if args.frequency is not None and args.frequency <= 0:
        LOG.error("--frequency must be positive, got %d", args.frequency)
        return 2
    markers = tuple(name.strip() for name in args.markers.split(",") if name.strip()) if args.markers else None
    settings = BridgeSettings(
        host=args.host, port=args.port, rig=args.rig, markers=markers, frequency_hz=args.frequency,
        status_interval_s=args.status_interval, wait_for_subscriber_s=args.wait_for_subscriber,
        batch_hold_s=args.batch_hold,
    )
    return asyncio.run(_bridge(settings, config_from_args(args)))


async def _bridge(settings: BridgeSettings, config: zenoh.Config) -> int:
    session = open_session(config)
    try:
        bridge = QualisysBridge(settings, session)
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(signum, bridge.stop)
        await bridge.run()
    except UnknownMarkerError as error:
        LOG.error("%s", error)
        return 2
    finally:
        session.close()
    return 0
