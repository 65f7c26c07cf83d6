"""``vmci view [--rig R] [--port 8765]``: a Foxglove WebSocket server showing the rigs live, from Zenoh.

Needs the ``foxglove`` extra. Relays, per rig, what ``vmci import`` and
``vmci record`` write for Foxglove (the markers in 3D, a frame transform, the
hand speed, the segment events in the log; ``vmci_stream.io.foxglove_channels``)
and the metrics as JSON, as they arrive. (The events as a JSON channel too were
left out: in about a third of the test runs a client subscribed to it received
none of them while the log channel had every one, a cause not found yet.) Open Foxglove or
Lichtblick on ``ws://localhost:8765`` (``docs/foxglove-layout.json`` is a layout
for it).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from collections import Counter
from typing import Any

import zenoh

from vmci_services.transport.zenoh_config import add_zenoh_arguments, config_from_args
from vmci_stream.io import foxglove_channels
from vmci_stream.wire.published import RecordedMessage, decode_published
from vmci_stream.wire.keys import KEY_PREFIX, key_for
from vmci_stream.wire.messages import Metrics, encode_message
from vmci_stream.wire.rejections import PayloadError
from vmci_stream.wire.schemas import MODELS, schema_bytes

log = logging.getLogger("vmci.view")
RELAYED = ("frames", "segments", "metrics")
BACKLOG = 16384
"""Messages buffered per client before the oldest are dropped (the SDK's default is 1024: 1 s of a loaded rig)."""


class LiveChannels:
    """A :class:`~vmci_stream.io.foxglove_channels.ViewSink` onto a Foxglove WebSocket server's channels."""

    def __init__(self, context: Any) -> None:
        import foxglove

        self._foxglove = foxglove
        self._context = context
        self._channels: dict[tuple[str, str], Any] = {}
        self._lock = threading.Lock()  # Zenoh calls back from several threads

    def declare(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                message_encoding: str) -> Any:
        """The channel, advertised to the clients now: a message logged before a client subscribes is lost to it."""
        with self._lock:
            channel = self._channels.get((topic, schema_name))
            if channel is None:
                schema = self._foxglove.Schema(name=schema_name, encoding=schema_encoding, data=schema_data)
                channel = self._foxglove.Channel(topic, schema=schema, message_encoding=message_encoding,
                                                 context=self._context)
                self._channels[(topic, schema_name)] = channel
            return channel

    def write_view(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                   message_encoding: str, data: bytes, log_time_ns: int) -> None:
        self.declare(topic, schema_name, schema_encoding, schema_data, message_encoding).log(data, log_time=log_time_ns)


class Relay:
    """Zenoh samples of the rigs' frames, segments and metrics keys -> the live channels."""

    def __init__(self, session: zenoh.Session, context: Any, rigs: list[str]) -> None:
        self._sink = LiveChannels(context)
        # A slow client loses the oldest messages of its backlog: at most 100 speeds a second per rig keep the
        # rare segment events from being pushed out by a 500 Hz rig's stream.
        self._view = foxglove_channels.FoxgloveChannels(self._sink, speed_rate_hz=100.0)
        self._lock = threading.Lock()
        self._rigs: set[str] = set()
        self.skipped: Counter[str] = Counter()
        self._subscribers = [session.declare_subscriber(f"{KEY_PREFIX}/{rig}/{channel}", self._on_sample)
                             for rig in rigs for channel in RELAYED]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        stamp = sample.timestamp
        now_ns = stamp.get_time_as_ntp64().as_nanos() if stamp is not None else time.time_ns()
        try:
            messages = decode_published(key, payload)
        except PayloadError as error:
            if not self.skipped[error.kind]:
                log.warning("%s: not shown (%s); further ones of this kind are only counted", key, error)
            self.skipped[error.kind] += 1
            return
        for message in messages:
            self._show(key, message, now_ns)

    def _show(self, key: str, message: RecordedMessage, now_ns: int) -> None:
        if message.rig not in self._rigs:
            self._rigs.add(message.rig)
            self._advertise(message.rig)
        with self._lock:  # the speed and scene state of a rig is updated by one sample at a time
            self._view.add(message, now_ns)
        if isinstance(message, Metrics):
            self._sink.write_view(key, "vmci.metrics", "jsonschema", schema_bytes(MODELS["metrics"]), "json",
                                  encode_message(message), now_ns)

    def _advertise(self, rig: str) -> None:
        """A rig's log and metrics channels from its first sample on, so that a client watching has subscribed
        before the first event."""
        import foxglove.messages

        self._sink.declare(key_for(rig, "metrics"), "vmci.metrics", "jsonschema", schema_bytes(MODELS["metrics"]), "json")
        log_schema = foxglove.messages.Log.get_schema()
        self._sink.declare(key_for(rig, "log"), log_schema.name, log_schema.encoding, bytes(log_schema.data),
                           "protobuf")

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rig", action="append", metavar="RIG",
                        help="rig name or key-expression chunk, repeatable (default: every rig, '*')")
    parser.add_argument("--host", default="127.0.0.1", help="address the WebSocket server binds (default loopback)")
    parser.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765)")
    add_zenoh_arguments(parser, "connects")


def main(args: argparse.Namespace) -> int:
    if not foxglove_channels.available():
        print(f"vmci view: {foxglove_channels.EXTRA_HINT}", file=sys.stderr)
        return 2
    if not 0 < args.port < 65536:
        print(f"vmci view: --port must be 1..65535, got {args.port}", file=sys.stderr)
        return 2
    import foxglove

    context = foxglove.Context()
    try:
        server = foxglove.start_server(name="vmci", host=args.host, port=args.port, context=context,
                                       message_backlog_size=BACKLOG)
    except RuntimeError as error:
        print(f"vmci view: cannot serve on {args.host}:{args.port}: {error}", file=sys.stderr)
        return 1
    session = zenoh.open(config_from_args(args))
    relay = Relay(session, context, args.rig or ["*"])
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    print(f"showing {', '.join(args.rig or ['every rig'])} on ws://{args.host}:{server.port}", flush=True)
    try:
        stop.wait()
    finally:
        relay.close()
        server.stop()
        session.close()
    return 0
