"""``vmci qualisys --host H``: bridge a Qualisys QTM real-time stream onto Zenoh.

The bridge talks to QTM with Qualisys' ``qtm-rt`` client, reads the capture
frequency and 3D marker labels (``getparameters general 3d``), streams 3D
frames (``allframes`` or ``frequency:N``) and publishes each one, with QTM's
timestamp and frame number and the configured markers, on ``vmci/<rig>/frames``.
When QTM goes away it reconnects with exponential backoff and carries on.

When QTM's measurement ends (capture or RT-from-file stopped, measurement
closed, QTM shutting down) it publishes :class:`~vmci_stream.wire.messages.EndOfStream`
on the frames key, as the replayer does; a dropped connection is not an end
of stream, and neither is a stop with no frame since the start.

It reports on ``vmci/<rig>/status`` (JSON, :class:`~vmci_stream.wire.messages.BridgeStatus`):
``connected`` / ``disconnected`` (the TCP session with QTM), ``stream_started``
(with the stream's first frame) / ``end_of_stream`` (with the QTM event that caused it),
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

What QTM sends is not trusted (docs/reliability.md, "A hostile QTM"): a packet
larger than its type can be (a 3D frame of the labelled markers, a parameters
document of :data:`~vmci_stream.qtm.parameters.MAX_DOCUMENT_BYTES`) is refused on its
header, before it is buffered; a malformed packet, a timestamp or a marker
position a frame cannot carry, more markers to publish than a frame holds, or
a label longer than a frame's names, drop the connection (an ``error`` status,
``protocol_errors`` counted) and the bridge connects again with its backoff.
A QTM silent for ``--data-timeout`` seconds is asked for its version, and
dropped when it does not answer. Log lines of one kind are limited to
:data:`LOG_LINES_PER_KIND` per :data:`LOG_INTERVAL_S`, the rest counted and
the count logged.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import struct
import time
from collections import Counter
from collections.abc import Callable, Sequence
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
from vmci_stream.qtm.framing import HEADER, PacketDecoder, PacketType, QtmProtocolError, encode_packet
from vmci_stream.qtm.packets import Frame3D, QtmEvent, data_3d_packet_size, parse_data_3d
from vmci_stream.qtm.parameters import MAX_DOCUMENT_BYTES, parse_parameters
from vmci_stream.wire.frames import (
    BATCH_HOLD_S,
    MAX_MARKERS,
    MAX_NAME_BYTES,
    FrameBatcher,
    MocapFrame,
    encode_frame,
    frames_per_message,
)
from vmci_stream.wire.keys import frames_key, status_key
from vmci_stream.wire.messages import BridgeCounters, BridgeEvent, BridgeStatus, EndOfStream, encode_message

LOG = logging.getLogger("vmci.qualisys")
QTM_RT_LOG = logging.getLogger("qtm_rt")
"""``qtm-rt`` logs every event QTM sends (info) and every error packet no command waits for (warning)."""

DEFAULT_PORT = 22223
STREAM_START_EVENTS = frozenset({QtmEvent.CAPTURE_STARTED, QtmEvent.RT_FROM_FILE_STARTED})
STREAM_END_EVENTS = frozenset(
    {QtmEvent.CAPTURE_STOPPED, QtmEvent.RT_FROM_FILE_STOPPED, QtmEvent.CONNECTION_CLOSED, QtmEvent.QTM_SHUTTING_DOWN}
)
EventHandler = Callable[[QRTEvent], None]
FrameHandler = Callable[[Frame3D], None]

TIMESTAMP_LIMIT_US = (2**63 - 1) // 1000
"""Largest QTM timestamp, either side of zero, whose nanoseconds fit a frame's i64 ``time_ns``."""
TEXT_PACKET_LIMIT = 64 << 10
"""Largest command answer or error message accepted: QTM's are a line of text."""
LISTED_LABELS = 50
"""Labels an unknown-marker error lists, of however many QTM has."""
LOG_LINES_PER_KIND = 20
LOG_INTERVAL_S = 10.0
"""At most :data:`LOG_LINES_PER_KIND` log lines of one kind per this many seconds (:class:`LogLimit`)."""


class UnknownMarkerError(InputError):
    """A configured marker QTM does not label; the message lists the ones it does."""


class QtmUnavailable(ConnectionError):
    """QTM cannot be reached, refused the session, or went silent and answers nothing."""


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
    data_timeout_s: float = 2.0
    """Seconds QTM may send nothing (no frame, event or answer) before it is asked for its version; no answer
    within ``command_timeout_s`` drops the connection, which is made again. A paused QTM answers and stays."""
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
    """``qtm-rt``'s protocol behind our framing check; fails pending commands when the connection ends.

    Data packets are parsed here, once, and their frames handed to ``on_frame`` before ``qtm-rt`` sees the
    packet (it needs it to know streaming started): its own parse of a packet walks every component a packet
    declares, without bound when one declares size 0.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, on_event: EventHandler, on_frame: FrameHandler) -> None:
        super().__init__(loop=loop, on_event=on_event)
        self._on_frame = on_frame
        self._framing = PacketDecoder()
        # Each packet type no larger than it can be, so that a huge declared size is refused on the header.
        for packet_type, max_size, what in (
            (PacketType.COMMAND, TEXT_PACKET_LIMIT, "a command answer"),
            (PacketType.ERROR, TEXT_PACKET_LIMIT, "an error message"),
            (PacketType.XML, HEADER.size + MAX_DOCUMENT_BYTES + 1, "a parameters document"),
            (PacketType.EVENT, HEADER.size + 1, "an event"),
            (PacketType.NO_MORE_DATA, HEADER.size, "no more data"),
            (PacketType.DATA, HEADER.size, "data before the bridge asked for frames"),
            (PacketType.C3D_FILE, HEADER.size, "a C3D file, which the bridge never asks for"),
            (PacketType.QTM_FILE, HEADER.size, "a QTM file, which the bridge never asks for"),
            (PacketType.DISCOVER, HEADER.size, "a discovery packet, which QTM sends over UDP"),
        ):
            self._framing.limit(packet_type, max_size, what)
        self.error: QtmProtocolError | None = None
        self.closed: asyncio.Future[None] = loop.create_future()
        self.last_received = loop.time()
        """When QTM last sent anything (the loop's clock)."""

    def expect_frames(self, marker_count: int) -> None:
        """Take data packets of one 3D component of ``marker_count`` markers, and no larger."""
        self._framing.limit(PacketType.DATA, data_3d_packet_size(marker_count),
                            f"a 3D frame of the {marker_count} labelled markers")

    def data_received(self, data: bytes) -> None:
        if self.error is not None:
            return
        self.last_received = self.loop.time()
        try:
            self._framing.feed(data)
            for packet in self._framing.packets():
                if packet.type is PacketType.DATA:
                    self._on_frame(parse_data_3d(packet.payload))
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
    host: str, port: int, *, version: str, timeout_s: float, on_event: EventHandler, on_frame: FrameHandler
) -> tuple[QRTConnection, _CheckedProtocol]:
    """What ``qtm_rt.connect`` does, on a checked protocol; raises :class:`QtmUnavailable` where it returns None."""
    loop = asyncio.get_running_loop()
    try:
        _, protocol = await asyncio.wait_for(
            loop.create_connection(lambda: _CheckedProtocol(loop, on_event, on_frame), host, port), timeout_s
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


def _frames_come_through_on_frame(packet: QRTPacket) -> None:
    """``qtm-rt``'s streaming callback: it needs one to take data packets for frames rather than for answers to
    commands, but the bridge takes its frames, parsed once, from the checked protocol's ``on_frame``."""


def select_markers(labels: Sequence[str], markers: Sequence[str] | None, where: str) -> tuple[tuple[str, ...], np.ndarray]:
    """The markers to publish (``markers``, or every label when None) and their indices in QTM's ``labels``.

    One pass over each (a dict of the labels), not one over the labels per marker: 40 000 labels, all to
    publish, blocked the event loop for 17 s. Raises :class:`UnknownMarkerError` for a marker QTM does not
    label, and :class:`QtmProtocolError` for markers a frame cannot carry: more than it holds, or a name
    longer than its names.
    """
    names = tuple(markers or labels)
    index = {label: position for position, label in enumerate(labels)}
    unknown = [name for name in names if name not in index]
    if unknown or not names:
        listed = f"{list(labels[:LISTED_LABELS])}" + (
            f" and {len(labels) - LISTED_LABELS} more" if len(labels) > LISTED_LABELS else "")
        raise UnknownMarkerError(
            f"{where} has no marker(s) {unknown}; its 3D labels are {listed}" if unknown
            else f"{where} labels no 3D markers"
        )
    if len(names) > MAX_MARKERS:
        raise QtmProtocolError(
            f"{where} labels {len(names)} markers to publish, more than the {MAX_MARKERS} a frame carries: "
            f"name at most {MAX_MARKERS} with --markers"
        )
    for name in names:
        size = len(name.encode())
        if size > MAX_NAME_BYTES:
            raise QtmProtocolError(
                f"{where} labels a marker to publish with a name of {size} bytes ({name[:40]!r}...), longer than "
                f"the {MAX_NAME_BYTES} of a frame's marker names: leave it out with --markers"
            )
    return names, np.array([index[name] for name in names], dtype=np.intp)


class LogLimit(logging.Filter):
    """At most ``lines`` log records of one kind (logger and message template) per ``interval_s``; the rest are
    counted, and :meth:`summarise` logs how many. A QTM flooding events wrote 84 MB of log in 20 s, a line or
    two for each."""

    SUMMARY = "held back %d log lines like %r from %s (at most %d of a kind per %g s)"

    def __init__(self, lines: int, interval_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        self._lines, self._interval_s, self._clock = lines, interval_s, clock
        self._windows: dict[tuple[str, str], tuple[float, int]] = {}
        """Per kind: when its current interval began, and the lines let through in it."""
        self._held_back: Counter[tuple[str, str]] = Counter()

    def filter(self, record: logging.LogRecord) -> bool:
        if record.msg is self.SUMMARY:  # one per kind held back, per summarise()
            return True
        kind = (record.name, record.msg if isinstance(record.msg, str) else type(record.msg).__name__)
        now = self._clock()
        began, passed = self._windows.get(kind, (now, 0))
        if now - began >= self._interval_s:
            began, passed = now, 0
        if passed >= self._lines:
            self._held_back[kind] += 1
            return False
        self._windows[kind] = (began, passed + 1)
        return True

    def summarise(self) -> None:
        """Log, for each kind, how many lines were held back since the last summary; forget finished intervals."""
        for (name, template), count in self._held_back.items():
            LOG.warning(self.SUMMARY, count, template, name, self._lines, self._interval_s)
        self._held_back.clear()
        now = self._clock()
        self._windows = {kind: window for kind, window in self._windows.items()
                         if now - window[0] < self._interval_s}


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
    frame_number: int
    timestamp_us: int
    positions: np.ndarray
    """The published markers' positions: a copy, so that a queued frame does not hold QTM's whole packet."""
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
        self._queued_frames = 0
        """The frames in the queue: events and notes beside them (a flood of events) do not crowd frames out."""
        self._stopping = asyncio.Event()
        self._subscription: _Subscription | None = None
        self._last_frame_number: int | None = None
        self._streaming = False
        self._stream_frames = 0
        """Frames published since the stream started, for its end-of-stream message."""
        self._batcher: FrameBatcher | None = None
        self._start_reason: str | None = None
        """The QTM event that announced a stream not yet started: it starts with its first frame."""
        self._log_limit = LogLimit(LOG_LINES_PER_KIND, LOG_INTERVAL_S)

    def stop(self) -> None:
        self._stopping.set()

    async def run(self) -> None:
        for logger in (LOG, QTM_RT_LOG):
            logger.addFilter(self._log_limit)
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
                self._log_limit.summarise()
                for logger in (LOG, QTM_RT_LOG):
                    logger.removeFilter(self._log_limit)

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
            on_event=self._on_event, on_frame=self._on_frame,
        )
        where = f"QTM at {settings.host}:{settings.port}"
        connected = False
        try:
            parameters = parse_parameters(await connection.get_parameters(["general", "3d"]))
            if parameters.labels is None or parameters.frequency_hz is None:
                raise QtmProtocolError(f"{where} sent parameters without a General or a 3D section")
            self._subscription = self._subscribe(parameters.labels, parameters.frequency_hz, where)
            protocol.expect_frames(len(parameters.labels))
            frames = "allframes" if settings.frequency_hz is None else f"frequency:{settings.frequency_hz}"
            connected = True
            self.counters.connections += 1
            self._queue.put_nowait(_StatusNote(
                "connected", f"{where}, {len(parameters.labels)} markers at {parameters.frequency_hz:g} Hz, {frames}"
            ))
            # Not qtm-rt's get_state: the state comes back as an event, and on_event is where the bridge
            # follows events; get_state's own wait for it races with cancellation.
            protocol.send_command("getstate", callback=False)
            await connection.stream_frames(frames=frames, components=["3d"], on_packet=_frames_come_through_on_frame)
            LOG.info("streaming %s from %s", frames, where)
            await self._until_closed(connection, protocol, where)
            if protocol.error is not None:
                raise protocol.error
            LOG.warning("%s closed the connection", where)
        finally:
            if connection.has_transport():
                connection.disconnect()
            if connected:
                self.counters.disconnections += 1
                self._queue.put_nowait(_StatusNote("disconnected", where))

    async def _until_closed(self, connection: QRTConnection, protocol: _CheckedProtocol, where: str) -> None:
        """Until the connection ends; raises :class:`QtmUnavailable` when QTM, silent for ``data_timeout_s``,
        does not answer ``qtmversion`` within ``command_timeout_s`` (hung, or its network gone, the socket
        open). A QTM that is only paused answers, and the bridge waits on."""
        settings = self.settings
        loop = asyncio.get_running_loop()
        while not protocol.closed.done():
            quiet_s = loop.time() - protocol.last_received
            if quiet_s < settings.data_timeout_s:
                await asyncio.wait([protocol.closed], timeout=settings.data_timeout_s - quiet_s)
                continue
            try:
                await connection.qtm_version()
            except TimeoutError:
                raise QtmUnavailable(
                    f"{where} sent nothing for {quiet_s:.3g} s and did not answer 'qtmversion' within "
                    f"{settings.command_timeout_s:g} s"
                ) from None
            except QRTCommandException:
                pass  # QTM answered, if with an error: it is there
            except (QtmProtocolError, ConnectionError):
                if not protocol.closed.done():
                    raise
                # The connection ended meanwhile: the caller says how.

    def _subscribe(self, labels: tuple[str, ...], capture_rate_hz: float, where: str) -> _Subscription:
        names, indices = select_markers(labels, self.settings.markers, where)
        requested = self.settings.frequency_hz
        frame_step = 1.0 if requested is None else max(1.0, capture_rate_hz / requested)
        return _Subscription(names, indices, len(labels), capture_rate_hz / frame_step, frame_step)

    def _on_frame(self, frame: Frame3D) -> None:
        # Runs inside the protocol's data_received on the event loop: check, select and queue, nothing more.
        # What is refused here drops the connection; the publishing loop then meets only what it can encode.
        subscription = self._subscription
        assert subscription is not None  # the protocol takes no frame before expect_frames, after _subscribe
        number = frame.frame_number
        if len(frame.positions) != subscription.label_count:
            raise QtmProtocolError(
                f"frame {number} has {len(frame.positions)} 3D markers, the parameters label {subscription.label_count}"
            )
        if not -TIMESTAMP_LIMIT_US <= frame.timestamp_us <= TIMESTAMP_LIMIT_US:
            raise QtmProtocolError(
                f"frame {number} has timestamp {frame.timestamp_us} us, beyond the {TIMESTAMP_LIMIT_US} us either "
                "side of zero that a frame's time in nanoseconds can hold"
            )
        positions = frame.positions[subscription.indices]
        # A marker is seen (three finite coordinates) or occluded (three NaN); receivers refuse a frame with
        # anything else, and with it every frame of its message.
        valid = np.isfinite(positions) | np.isnan(positions).all(axis=1, keepdims=True)
        if not valid.all():
            bad = int(np.flatnonzero(~valid.all(axis=1))[0])
            raise QtmProtocolError(
                f"frame {number}: marker {subscription.names[bad]!r} is at {positions[bad].tolist()}, "
                "neither a position nor occluded (all NaN)"
            )
        if self._queued_frames >= self.settings.max_queued_frames:
            self.counters.dropped += 1
            return
        self._queued_frames += 1
        self._queue.put_nowait(_ReceivedFrame(number, frame.timestamp_us, positions, subscription))

    def _on_event(self, event: QRTEvent) -> None:
        self._queue.put_nowait(_QtmEventNote(QtmEvent(event.value)))

    async def _publish_loop(self) -> None:
        while (item := await self._next_item()) is not None:
            if isinstance(item, _ReceivedFrame):
                self._queued_frames -= 1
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
        subscription = item.subscription
        if not self._streaming:
            # Announced by a start event, or not: QTM's preview, or a session joined mid-measurement.
            self._start_stream(self._start_reason or "frames arrived")
        self._account(item.frame_number, subscription.frame_step)
        positions = item.positions.tolist()
        encoded = encode_frame(MocapFrame(
            rig=self.settings.rig,
            frame_number=item.frame_number,
            time_ns=item.timestamp_us * 1000,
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
        if event in STREAM_START_EVENTS:
            # The stream starts with its first frame: a start and a stop with no frame between are no stream,
            # and publish nothing (a flood of them published an end of stream for each).
            if not self._streaming:
                self._start_reason = event.name
        elif event in STREAM_END_EVENTS:
            self._start_reason = None
            if not self._streaming:
                return
            self._end_batch()
            self._streaming = False
            self._frames.put(encode_message(EndOfStream(rig=self.settings.rig, frames=self._stream_frames)),
                             encoding=encodings.JSON)
            self._publish_status("end_of_stream", event.name)
            self._last_frame_number = None

    def _start_stream(self, reason: str) -> None:
        self._end_batch()
        self._streaming = True
        self._start_reason = None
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
            self._log_limit.summarise()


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
    parser.add_argument("--data-timeout", type=float, default=BridgeSettings.data_timeout_s, metavar="S",
                        help="seconds QTM may send nothing before it is asked whether it is there; no answer "
                             "drops the connection, which is made again (default: %(default)s)")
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
    if not args.data_timeout > 0:
        LOG.error("--data-timeout must be positive, got %g", args.data_timeout)
        return 2
    markers = tuple(name.strip() for name in args.markers.split(",") if name.strip()) if args.markers else None
    settings = BridgeSettings(
        host=args.host, port=args.port, rig=args.rig, markers=markers, frequency_hz=args.frequency,
        data_timeout_s=args.data_timeout, status_interval_s=args.status_interval,
        wait_for_subscriber_s=args.wait_for_subscriber,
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
