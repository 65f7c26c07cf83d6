"""``vmci qtm-emulator RECORDING``: serve a recording over the QTM real-time protocol, as QTM would.

Users run their whole pipeline (bridge, segmenter, evaluator) without a rig,
and the tests drive Qualisys' own ``qtm-rt`` client against it.

What it emulates: one measurement, played as "RT from file". It starts when
the first client sends ``streamframes``, then runs on its own clock at the
recording's rate (or ``--rate``), whether or not anyone is connected, as QTM
keeps capturing when a client drops; it ends after the recording's last frame
with an ``RT from file stopped`` event and a "no more data" packet to every
streaming client. Frame numbers are the recording's ``Frame`` column;
timestamps are the frame's due time in microseconds of this host's monotonic
clock, evenly spaced like QTM's.

Commands: ``version``, ``qtmversion``, ``byteorder``, ``getstate``,
``getparameters general|3d|all``, ``streamframes allframes|frequency:N|frequencydivisor:N
components 3d``, ``streamframes stop``; anything else gets an error packet.
"""

from __future__ import annotations

import argparse
import asyncio
import enum
import logging
import math
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vmci_stream.errors import InputError
from vmci_stream.io.qtm_tsv import QtmRecording, read_tsv
from vmci_stream.qtm.framing import PacketDecoder, PacketType, QtmProtocolError
from vmci_stream.qtm.packets import (
    Frame3D,
    QtmEvent,
    build_command,
    build_data_3d,
    build_error,
    build_event,
    build_no_more_data,
    build_xml,
    parse_text,
)
from vmci_stream.qtm.parameters import build_parameters_xml

LOG = logging.getLogger("vmci.qtm_emulator")

GREETING = "QTM RT Interface connected"
DEFAULT_PORT = 22223
DEFAULT_VERSION = "1.25"
OLDEST_MINOR_VERSION = 8
"""RT protocol 1.8 is the oldest ``qtm-rt`` speaks."""
NEWEST_MINOR_VERSION = 25
QTM_VERSION = "QTM Version is 2.21 (vmci-stream QTM emulator)"
MAX_CLIENT_BACKLOG = 1 << 20
"""Bytes queued for a client beyond which it misses frames: QTM, too, drops frames for a client that cannot keep up."""
PARAMETER_SECTIONS = {"general", "3d", "all"}
FrameSentHook = Callable[[int, int], None]
"""Called with (frame number, monotonic ns) right after a frame was written to the clients."""


class MeasurementState(enum.Enum):
    WAITING = "waiting"
    RUNNING = "running"
    FINISHED = "finished"


_STATE_EVENTS = {
    MeasurementState.WAITING: QtmEvent.CONNECTED,
    MeasurementState.RUNNING: QtmEvent.RT_FROM_FILE_STARTED,
    MeasurementState.FINISHED: QtmEvent.RT_FROM_FILE_STOPPED,
}


@dataclass(frozen=True, slots=True)
class _FrameSelection:
    """Which measurement frames one ``streamframes`` request wants."""

    rate_hz: float | None = None
    divisor: int = 1

    def wants(self, index: int, capture_rate_hz: float) -> bool:
        if self.rate_hz is not None:
            # Frames whose (index * rate / capture rate) crosses an integer: the closest even
            # spacing to the requested rate, the same frames for every client.
            if index == 0 or self.rate_hz >= capture_rate_hz:
                return True
            return math.floor(index * self.rate_hz / capture_rate_hz) != math.floor(
                (index - 1) * self.rate_hz / capture_rate_hz
            )
        return index % self.divisor == 0


class QtmEmulator:
    """A QTM RT server for one recording; ``start`` it (port 0 picks a free one), ``stop`` it, ``start`` it again.

    Stopping drops the clients and stops listening, but the measurement's
    clock goes on: after a restart, streaming resumes at the frame now due,
    and the frames in between are never sent, as when QTM's network goes away.
    """

    def __init__(
        self, recording: QtmRecording, *, rate_hz: float | None = None, on_frame_sent: FrameSentHook | None = None
    ) -> None:
        self.rate_hz = recording.rate_hz if rate_hz is None else rate_hz
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise InputError(f"replay rate must be positive, got {self.rate_hz}")
        self.labels = tuple(recording.markers)
        self._positions = np.stack([recording.markers[name] for name in self.labels], axis=1).astype("<f4")
        self._frame_numbers = recording.frame_numbers
        self._period_ns = 1e9 / self.rate_hz
        self._on_frame_sent = on_frame_sent
        self._clients: set[_ClientConnection] = set()
        self._server: asyncio.Server | None = None
        self._playback: asyncio.Task[None] | None = None
        self._start_ns: int | None = None
        self._paused = False
        self._next_index = 0
        """The frame after the last one sent."""
        self._finished = asyncio.Event()
        self.state = MeasurementState.WAITING
        self.frames_played = 0
        self.frames_dropped = 0
        """Frames not sent to a client that had fallen :data:`MAX_CLIENT_BACKLOG` bytes behind."""
        self.port: int | None = None

    @property
    def frame_count(self) -> int:
        return len(self._frame_numbers)

    async def start(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """Listen on ``host:port`` and return the bound port."""
        if self._server is not None:
            raise RuntimeError("the emulator is already serving")
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(lambda: _ClientConnection(self), host, port)
        self.port = self._server.sockets[0].getsockname()[1]
        if self.state is MeasurementState.RUNNING:
            # Restarted mid-measurement: its clock ran on while it was down, so the frames of that time are a gap.
            self._playback = asyncio.create_task(self._play(self._due_index(time.monotonic_ns())))
        LOG.info("QTM emulator on %s:%d: %d markers, %d frames at %g Hz", host, self.port, len(self.labels),
                 self.frame_count, self.rate_hz)
        return self.port

    async def stop(self) -> None:
        """Drop every client and stop listening; the measurement clock keeps running."""
        if self._playback is not None:
            self._playback.cancel()
            await asyncio.gather(self._playback, return_exceptions=True)
            self._playback = None
        for client in list(self._clients):
            client.abort()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None

    async def pause(self) -> None:
        """Stop sending frames, clients staying connected, as QTM does when its playback is paused."""
        if self._playback is not None:
            self._playback.cancel()
            await asyncio.gather(self._playback, return_exceptions=True)
            self._playback = None
        self._paused = True

    def resume(self) -> None:
        """Go on from the frame after the last one sent: the pause moves the measurement's clock on with it."""
        if not self._paused or self._start_ns is None:
            raise RuntimeError("resume() without a pause() during a measurement")
        self._start_ns = time.monotonic_ns() - round(self._next_index * self._period_ns)
        self._paused = False
        self._playback = asyncio.create_task(self._play(self._next_index))

    async def wait_finished(self) -> None:
        """Return once the measurement has played its last frame."""
        await self._finished.wait()

    def _start_measurement(self) -> None:
        self._start_ns = time.monotonic_ns()
        self.state = MeasurementState.RUNNING
        self._broadcast(build_event(QtmEvent.RT_FROM_FILE_STARTED))
        # From the first frame, whenever the task first runs: on a loaded host it may start a few periods after
        # the measurement did, and the frames due by then are sent at once, as a QTM that fell behind would.
        self._playback = asyncio.create_task(self._play(0))

    async def _play(self, index: int) -> None:
        """Send the frames as they fall due, from ``index`` to the end."""
        assert self._start_ns is not None
        while index < self.frame_count:
            due = self._due_index(time.monotonic_ns())
            while index <= due and index < self.frame_count:
                self._send_frame(index)
                index += 1
                self._next_index = index
            next_ns = self._start_ns + index * self._period_ns
            await asyncio.sleep(max(0.0, (next_ns - time.monotonic_ns()) / 1e9))
        self._finish_measurement()

    def _due_index(self, now_ns: int) -> int:
        assert self._start_ns is not None
        return int((now_ns - self._start_ns) // self._period_ns)

    def _send_frame(self, index: int) -> None:
        assert self._start_ns is not None
        frame_number = int(self._frame_numbers[index])
        timestamp_us = int((self._start_ns + index * self._period_ns) // 1000)
        packet = build_data_3d(Frame3D(timestamp_us, frame_number, self._positions[index]))
        receivers = [client for client in self._clients if client.wants(index)]
        for client in receivers:
            client.send_frame(packet)
        self.frames_played += 1
        if receivers and self._on_frame_sent is not None:
            self._on_frame_sent(frame_number, time.monotonic_ns())

    def _finish_measurement(self) -> None:
        self.state = MeasurementState.FINISHED
        self._broadcast(build_event(QtmEvent.RT_FROM_FILE_STOPPED))
        for client in self._clients:
            if client.selection is not None:
                client.send(build_no_more_data())
        self._finished.set()
        LOG.info("measurement finished: %d of its %d frames played while serving", self.frames_played,
                 self.frame_count)

    def _broadcast(self, packet: bytes) -> None:
        for client in self._clients:
            client.send(packet)

    def _parameters(self, version: str, sections: set[str]) -> str:
        everything = "all" in sections
        return build_parameters_xml(
            version,
            frequency_hz=self.rate_hz if everything or "general" in sections else None,
            labels=self.labels if everything or "3d" in sections else None,
        )


class _ClientConnection(asyncio.Protocol):
    """One QTM RT client: its commands in, replies, events and frames out."""

    def __init__(self, emulator: QtmEmulator) -> None:
        self._emulator = emulator
        self._decoder = PacketDecoder()
        self._transport: asyncio.Transport | None = None
        self._version = DEFAULT_VERSION
        self.selection: _FrameSelection | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self._transport = transport
        self._emulator._clients.add(self)
        transport.write(build_command(GREETING))

    def connection_lost(self, exc: Exception | None) -> None:
        self._emulator._clients.discard(self)
        self._transport = None

    def data_received(self, data: bytes) -> None:
        try:
            self._decoder.feed(data)
            for packet in self._decoder.packets():
                if packet.type is PacketType.COMMAND:
                    self._command(parse_text(packet.payload))
                elif packet.type is PacketType.XML:
                    self.send(build_error("Setting parameters is not supported by the QTM emulator"))
                else:
                    self.send(build_error(f"Unexpected packet type {packet.type.name} from the client"))
        except QtmProtocolError as error:
            LOG.warning("closing a client that broke the protocol: %s", error)
            self.send(build_error(f"Protocol error: {error}"))
            self.abort()

    def send(self, packet: bytes) -> None:
        if self._transport is not None:
            self._transport.write(packet)

    def send_frame(self, packet: bytes) -> None:
        if self._transport is not None and self._transport.get_write_buffer_size() > MAX_CLIENT_BACKLOG:
            self._emulator.frames_dropped += 1
            return
        self.send(packet)

    def wants(self, index: int) -> bool:
        return self.selection is not None and self.selection.wants(index, self._emulator.rate_hz)

    def abort(self) -> None:
        if self._transport is not None:
            self._transport.abort()

    def _command(self, text: str) -> None:
        words = text.split()
        verb = words[0].lower() if words else ""
        arguments = words[1:]
        if verb == "version":
            self._set_version(arguments)
        elif verb == "qtmversion":
            self.send(build_command(QTM_VERSION))
        elif verb == "byteorder":
            self.send(build_command("Byte order is little endian"))
        elif verb == "getstate":
            self.send(build_event(_STATE_EVENTS[self._emulator.state]))
        elif verb == "getparameters":
            self._get_parameters(arguments)
        elif verb == "streamframes":
            self._stream_frames(arguments)
        else:
            self.send(build_error(f"Command not supported by the QTM emulator: {text!r}"))

    def _set_version(self, arguments: list[str]) -> None:
        if not arguments:
            self.send(build_command(f"Version is {self._version}"))
            return
        major, _, minor = arguments[0].partition(".")
        if major == "1" and minor.isdigit() and OLDEST_MINOR_VERSION <= int(minor) <= NEWEST_MINOR_VERSION:
            self._version = f"1.{int(minor)}"
            self.send(build_command(f"Version set to {self._version}"))
        else:
            self.send(build_error(
                f"Version NOT supported: {arguments[0]!r} (the emulator speaks 1.{OLDEST_MINOR_VERSION} to "
                f"1.{NEWEST_MINOR_VERSION})"
            ))

    def _get_parameters(self, arguments: list[str]) -> None:
        sections = {argument.lower() for argument in arguments}
        unknown = sorted(sections - PARAMETER_SECTIONS)
        if not sections or unknown:
            self.send(build_error(
                f"Parameters not available from the QTM emulator: {' '.join(unknown) or '(none requested)'} "
                f"(it has {', '.join(sorted(PARAMETER_SECTIONS))})"
            ))
            return
        self.send(build_xml(self._emulator._parameters(self._version, sections)))

    def _stream_frames(self, arguments: list[str]) -> None:
        if [argument.lower() for argument in arguments] == ["stop"]:
            self.selection = None
            return
        try:
            selection = _parse_frame_selection(arguments[0] if arguments else "")
        except ValueError as error:
            self.send(build_error(str(error)))
            return
        components = [argument.lower() for argument in arguments[1:]]
        if components != ["3d"]:
            self.send(build_error(
                f"StreamFrames components not supported by the QTM emulator: {' '.join(arguments[1:]) or '(none)'} "
                "(it streams exactly: 3d)"
            ))
            return
        self.selection = selection
        emulator = self._emulator
        if emulator.state is MeasurementState.WAITING:
            emulator._start_measurement()
        elif emulator.state is MeasurementState.FINISHED:
            self.send(build_no_more_data())


def _parse_frame_selection(text: str) -> _FrameSelection:
    kind, _, value = text.lower().partition(":")
    if kind == "allframes" and not value:
        return _FrameSelection()
    if kind in ("frequency", "frequencydivisor"):
        try:
            number = int(value)
        except ValueError:
            number = 0
        if number > 0:
            return _FrameSelection(rate_hz=number) if kind == "frequency" else _FrameSelection(divisor=number)
    raise ValueError(
        f"StreamFrames rate not understood: {text!r} (use allframes, frequency:N or frequencydivisor:N, N > 0)"
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", help="QTM TSV export to replay")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default: %(default)s)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="TCP port (default: %(default)s, QTM's)")
    parser.add_argument("--rate", type=float, default=None, metavar="HZ",
                        help="replay rate in frames per second (default: the recording's frequency)")


def main(args: argparse.Namespace) -> int:
    try:
        emulator = QtmEmulator(read_tsv(args.recording), rate_hz=args.rate)
    except InputError as error:
        LOG.error("%s", error)
        return 2
    return asyncio.run(_serve(emulator, args.host, args.port))


async def _serve(emulator: QtmEmulator, host: str, port: int) -> int:
    interrupted = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, interrupted.set)
    try:
        await emulator.start(host, port)
    except OSError as error:
        LOG.error("cannot listen on %s:%d: %s", host, port, error)
        return 1
    await interrupted.wait()
    await emulator.stop()
    return 0
