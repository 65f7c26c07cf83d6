"""``vmci view [--rig R] [--port 8765] [--backlog 4096]``: a Foxglove WebSocket server showing the rigs live.

Needs the ``foxglove`` extra. Relays what ``vmci import`` and ``vmci record``
write for Foxglove (the markers in 3D, a frame transform, the hand speed, the
segment events and stream starts and ends in the log;
``vmci_stream.io.foxglove_channels``), every frame at its own time, and the
segment events and metrics as JSON, as they arrive. Open Foxglove or Lichtblick
on ``ws://localhost:8765`` (``docs/foxglove-layout.json`` is a layout for it).

Each kind has one channel for every rig (``vmci/markers``, ... :func:`topic`;
the rig is in every message), and every channel exists before the server takes
its first client, so a client receives them all in its connection's first
advertisement. A channel made while a client is connected is advertised to it
before foxglove-sdk (0.30.3) registers it for that client: a client that
subscribes at once, as Foxglove does, can be answered ``Unknown channel ID``
and never receives that channel. Made per rig at its first sample, a channel
was refused so in 3 of 20 fresh sessions.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterable
from typing import Any

import zenoh

from vmci_services.transport.zenoh_config import add_zenoh_arguments, config_from_args
from vmci_stream.io import foxglove_channels
from vmci_stream.io.foxglove_channels import ChannelSpec
from vmci_stream.wire.frames import MocapFrame, held_ns
from vmci_stream.wire.keys import KEY_PREFIX
from vmci_stream.wire.messages import Metrics, SegmentEvent, encode_message
from vmci_stream.wire.published import RecordedMessage, decode_published
from vmci_stream.wire.rejections import PayloadError
from vmci_stream.wire.schemas import MODELS, schema_bytes

log = logging.getLogger("vmci.view")
RELAYED = ("frames", "segments", "metrics")
BACKLOG = 4096
"""Messages queued per client, at most, for one that reads slower than they come: foxglove-sdk then drops the
oldest (its default is 1024). 4 s of one 500 Hz rig (a scene and a speed per frame); a client that stops reading
holds the server to at most this many messages (a scene of 255 markers is 36 kB, of 3 markers 0.3 kB) and its
socket's send buffer, and delays no other client."""
JSON_CHANNELS: dict[type[RecordedMessage], tuple[str, str]] = {SegmentEvent: ("segment_events", "segment_event"),
                                                               Metrics: ("metrics", "metrics")}
"""The messages the view relays as published, as JSON: message type -> (topic name, message kind)."""


def topic(name: str) -> str:
    """The view's topic of ``name`` (``vmci/markers``, ...): one for every rig, so that every channel is made
    before any client connects; the rig is in each message (the scene entity's id, the log's name, JSON ``rig``)."""
    return f"{KEY_PREFIX}/{name}"


def channel_specs() -> list[ChannelSpec]:
    """Every channel the view has."""
    return [*foxglove_channels.channel_specs(),
            *(ChannelSpec(name, f"vmci.{kind}", "jsonschema", schema_bytes(MODELS[kind]), "json")
              for name, kind in JSON_CHANNELS.values())]


class LiveChannels:
    """A :class:`~vmci_stream.io.foxglove_channels.ViewSink` onto a Foxglove WebSocket server's channels, all made
    at once (before the server starts: see the module's docstring)."""

    def __init__(self, context: Any, specs: Iterable[ChannelSpec]) -> None:
        import foxglove

        self.channels = {
            topic(spec.name): foxglove.Channel(
                topic(spec.name), message_encoding=spec.message_encoding, context=context,
                schema=foxglove.Schema(name=spec.schema_name, encoding=spec.schema_encoding, data=spec.schema_data))
            for spec in specs}

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        self.channels[topic].log(data, log_time=log_time_ns)

    def write_view(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                   message_encoding: str, data: bytes, log_time_ns: int) -> None:
        self.log(topic, data, log_time_ns)


class Relay:
    """Zenoh samples of the rigs' frames, segments and metrics keys -> the live channels."""

    def __init__(self, session: zenoh.Session, sink: LiveChannels, rigs: list[str]) -> None:
        self._sink = sink
        self._view = foxglove_channels.FoxgloveChannels(sink, topic=lambda rig, name: topic(name),
                                                        scene_rate_hz=None)
        self._lock = threading.Lock()  # Zenoh calls back from several threads; a rig's state takes one at a time
        self.skipped: Counter[str] = Counter()
        self._subscribers = [session.declare_subscriber(f"{KEY_PREFIX}/{rig}/{channel}", self._on_sample)
                             for rig in rigs for channel in RELAYED]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        stamp = sample.timestamp
        arrival_ns = stamp.get_time_as_ntp64().as_nanos() if stamp is not None else time.time_ns()
        try:
            messages = decode_published(key, payload)
        except PayloadError as error:
            if not self.skipped[error.kind]:
                log.warning("%s: not shown (%s); further ones of this kind are only counted", key, error)
            self.skipped[error.kind] += 1
            return
        # A frames payload holds up to 64 frames sent together: each shows at its own time, the last at the
        # payload's arrival and each earlier one as much before as the source held it.
        last_ns = messages[-1].time_ns if isinstance(messages[-1], MocapFrame) else 0
        with self._lock:
            for message in messages:
                log_ns = max(arrival_ns - held_ns(message.time_ns, last_ns), 0) if isinstance(
                    message, MocapFrame) else arrival_ns
                self._view.add(message, log_ns)
                if (relayed := JSON_CHANNELS.get(type(message))) is not None:
                    self._sink.log(topic(relayed[0]), encode_message(message), log_ns)

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


class View:
    """What ``vmci view`` runs: a Foxglove WebSocket server on ``host:port`` (0: a free port) with every channel,
    fed from Zenoh. Raises RuntimeError when it cannot serve there."""

    def __init__(self, session: zenoh.Session, rigs: list[str], *, host: str = "127.0.0.1", port: int = 8765,
                 backlog: int = BACKLOG) -> None:
        import foxglove

        self._context = foxglove.Context()  # the server holds it weakly: dropped, no client gets a channel
        self._channels = LiveChannels(self._context, channel_specs())
        self._server = foxglove.start_server(name="vmci", host=host, port=port, context=self._context,
                                             message_backlog_size=backlog)
        self._relay = Relay(session, self._channels, rigs)

    @property
    def port(self) -> int:
        return self._server.port

    def close(self) -> None:
        self._relay.close()
        self._server.stop()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rig", action="append", metavar="RIG",
                        help="rig name or key-expression chunk, repeatable (default: every rig, '*')")
    parser.add_argument("--host", default="127.0.0.1", help="address the WebSocket server binds (default loopback)")
    parser.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765)")
    parser.add_argument("--backlog", type=int, default=BACKLOG, metavar="MESSAGES",
                        help=f"messages queued per client that reads slower than they come, beyond which its oldest "
                             f"are dropped (default {BACKLOG})")
    add_zenoh_arguments(parser, "connects")


def main(args: argparse.Namespace) -> int:
    if not foxglove_channels.available():
        print(f"vmci view: {foxglove_channels.EXTRA_HINT}", file=sys.stderr)
        return 2
    if not 0 < args.port < 65536:
        print(f"vmci view: --port must be 1..65535, got {args.port}", file=sys.stderr)
        return 2
    if not 1 <= args.backlog <= 1_000_000:
        print(f"vmci view: --backlog must be 1..1000000 messages, got {args.backlog}", file=sys.stderr)
        return 2
    session = zenoh.open(config_from_args(args))
    try:
        view = View(session, args.rig or ["*"], host=args.host, port=args.port, backlog=args.backlog)
    except RuntimeError as error:
        session.close()
        print(f"vmci view: cannot serve on {args.host}:{args.port}: {error}", file=sys.stderr)
        return 1
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    print(f"showing {', '.join(args.rig or ['every rig'])} on ws://{args.host}:{view.port}", flush=True)
    try:
        stop.wait()
    finally:
        view.close()
        session.close()
    return 0
