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
advertisement, and never another: a flood of rig names costs a client no
advertisement (a channel per rig, as before, was 25,813 channels and 109 MB of
advertisements to one client for 20,000 names). A channel made while a client
is connected is advertised to it before foxglove-sdk (0.30.3) registers it for
that client: a client that subscribes at once, as Foxglove does, can be answered
``Unknown channel ID`` and never receives that channel. Made per rig at its first
sample, a channel was refused so in 3 of 20 fresh sessions.

Rig names come from the network, so the view takes rigs on as ``vmci serve`` does (the service's
:class:`~vmci_services.programs.serve.Admission`): at most ``--max-rigs`` at once and ``--new-rigs-per-s`` a second,
a rig's first payload that is a vmci message taking it on; a rig silent ``FORGET_AFTER_S`` is forgotten. Zenoh
delivers into bounded rings (:class:`~vmci_services.transport.queues.FrameQueue`, drop-oldest) that the view's event
loop empties, so a flood costs the view no memory beyond them and SIGTERM ends it at the next turn of its loop:
with a Python callback per sample, a flood of 20,000 fresh names queued without bound between Zenoh's thread and
the callback's (RSS 65 -> 218 MB, rising) and the view did not exit within 15 s of SIGTERM.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
import time
from collections import Counter, OrderedDict
from collections.abc import Iterable
from typing import Any

import zenoh

from vmci_services.programs.serve import Admission
from vmci_services.transport.queues import FrameQueue
from vmci_services.transport.signals import cancel_on_signals, until_signalled
from vmci_services.transport.zenoh_config import add_zenoh_arguments, config_from_args, open_session
from vmci_stream.io import foxglove_channels
from vmci_stream.io.foxglove_channels import ChannelSpec
from vmci_stream.wire.frames import MocapFrame, held_ns
from vmci_stream.wire.keys import KEY_PREFIX, is_literal_rig, rig_of_key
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
MAX_RIGS = 256
"""Rigs shown at once at most, as ``vmci serve`` holds by default (``max_rigs``)."""
NEW_RIGS_PER_S = 50.0
"""New rigs taken on per second at most, as ``vmci serve`` by default (``new_rigs_per_s``)."""
FORGET_AFTER_S = 10.0
"""A rig silent this long is forgotten: its place goes to a new one, and if it comes back its state starts afresh."""
RING_CAPACITY = 4096
"""Payloads each Zenoh ring holds for the view's loop (one per relayed key expression), the oldest dropped when
full: 2 s of 40 rigs' frames at 500 Hz, 25 a payload. 256 bytes a slot once used (1 MiB each)."""
DRAIN = 1024
"""Payloads the loop relays per turn at most, before a cancellation or a forgetting gets its turn."""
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
    """Payloads of the rigs' frames, segments and metrics keys -> the live channels, for the rigs taken on.

    A rig is taken on with its first payload that decodes, if the admission allows (refusals counted in
    :attr:`refused` by kind), and forgotten once silent for ``forget_after_s`` (:meth:`forget_silent_rigs`).
    """

    def __init__(self, sink: LiveChannels, *, max_rigs: int = MAX_RIGS, new_rigs_per_s: float = NEW_RIGS_PER_S,
                 forget_after_s: float = FORGET_AFTER_S) -> None:
        self._sink = sink
        self._view = foxglove_channels.FoxgloveChannels(sink, topic=lambda rig, name: topic(name),
                                                        scene_rate_hz=None, max_rigs=max_rigs)
        self._admission = Admission(max_rigs, new_rigs_per_s)
        self.forget_after_s = forget_after_s
        self._heard: OrderedDict[str, float] = OrderedDict()
        """Rigs taken on -> when each was last heard from (``time.monotonic``), least recently first."""
        self.skipped: Counter[str] = Counter()
        """Payloads not shown, by what was wrong with them (a rejection kind, ``rig_mismatch``, ``too_large``,
        ``failed``: its relay raised, a defect)."""
        self.refused: Counter[str] = Counter()
        """Payloads of rigs not taken on, by kind (``not_literal_rig``, ``too_many_rigs``, ``admission_limited``)."""
        self.relayed = 0
        self.forgotten = 0

    @property
    def rigs(self) -> list[str]:
        """The rigs taken on, least recently heard from first."""
        return list(self._heard)

    def skip(self, kind: str, key: str, why: object) -> None:
        if not self.skipped[kind]:
            log.warning("%s: not shown (%s); further ones of this kind are only counted", key, why)
        self.skipped[kind] += 1

    def _refuse(self, kind: str, key: str) -> None:
        if not self.refused[kind]:
            log.warning("%s: not shown (%s); further ones of this kind are only counted", key, kind)
        self.refused[kind] += 1

    def handle(self, key: str, payload: bytes, arrival_ns: int) -> None:
        """Show what ``payload``, received on ``key`` at ``arrival_ns`` (wall clock), holds."""
        channel = key.rsplit("/", 1)[-1]
        rig = rig_of_key(key, channel)
        if rig is None:
            return
        if not is_literal_rig(rig):
            self._refuse("not_literal_rig", key)
            return
        try:
            messages = decode_published(key, payload)
        except PayloadError as error:
            self.skip(error.kind, key, error)
            return
        if any(message.rig != rig for message in messages):  # its state would be another name's, untaken
            self.skip("rig_mismatch", key, f"a message of another rig than {rig!r}")
            return
        if rig not in self._heard:
            refusal = self._admission.refusal(len(self._heard))
            if refusal is not None:
                self._refuse(refusal, key)
                return
        self._heard[rig] = time.monotonic()
        self._heard.move_to_end(rig)
        self.relayed += 1
        # A frames payload holds up to 64 frames sent together: each shows at its own time, the last at the
        # payload's arrival and each earlier one as much before as the source held it.
        last_ns = messages[-1].time_ns if isinstance(messages[-1], MocapFrame) else 0
        for message in messages:
            log_ns = max(arrival_ns - held_ns(message.time_ns, last_ns), 0) if isinstance(
                message, MocapFrame) else arrival_ns
            self._view.add(message, log_ns)
            if (relayed := JSON_CHANNELS.get(type(message))) is not None:
                self._sink.log(topic(relayed[0]), encode_message(message), log_ns)

    def forget_silent_rigs(self, now: float) -> None:
        """Forget the rigs silent for ``forget_after_s`` (their place goes to new ones)."""
        while self._heard:
            rig, heard = next(iter(self._heard.items()))
            if now - heard <= self.forget_after_s:
                return
            del self._heard[rig]
            self._view.forget(rig)
            self.forgotten += 1


class View:
    """What ``vmci view`` runs: a Foxglove WebSocket server on ``host:port`` (0: a free port) with every channel,
    fed from Zenoh while :meth:`run` runs. Raises RuntimeError when it cannot serve there."""

    def __init__(self, session: zenoh.Session, rigs: list[str], *, host: str = "127.0.0.1", port: int = 8765,
                 backlog: int = BACKLOG, max_rigs: int = MAX_RIGS, new_rigs_per_s: float = NEW_RIGS_PER_S,
                 ring_capacity: int = RING_CAPACITY) -> None:
        import foxglove

        self._session = session
        self._keys = [f"{KEY_PREFIX}/{rig}/{channel}" for rig in rigs for channel in RELAYED]
        self._ring_capacity = ring_capacity
        self._context = foxglove.Context()  # the server holds it weakly: dropped, no client gets a channel
        self._channels = LiveChannels(self._context, channel_specs())
        self._server = foxglove.start_server(name="vmci", host=host, port=port, context=self._context,
                                             message_backlog_size=backlog)
        self.relay = Relay(self._channels, max_rigs=max_rigs, new_rigs_per_s=new_rigs_per_s)
        self.ready = asyncio.Event()
        """Set once the subscriptions are declared."""

    @property
    def port(self) -> int:
        return self._server.port

    async def run(self) -> None:
        """Relay until cancelled: each turn takes what the rings hold (at most ``DRAIN``) and shows it."""
        relay = self.relay
        queue = FrameQueue(self._session, self._keys, self._ring_capacity,
                           on_too_large=lambda key: relay.skip("too_large", key, "over MAX_PAYLOAD_BYTES"))
        self.ready.set()
        forget_at = time.monotonic() + 1.0
        try:
            while True:
                delivered = await queue.next_batch(DRAIN)
                # FrameQueue stamps arrivals on the perf_counter clock; the channels' log times are the wall clock's.
                to_wall_ns = time.time_ns() - time.perf_counter_ns()
                for key, payload, arrival in delivered:
                    try:
                        relay.handle(key, payload, arrival + to_wall_ns)
                    except Exception:  # a defect, or input no check foresaw: it must not end the view of every rig
                        if not relay.skipped["failed"]:
                            log.exception("%s: not shown (its relay failed); further failures are only counted", key)
                        relay.skipped["failed"] += 1
                now = time.monotonic()
                if now >= forget_at:
                    relay.forget_silent_rigs(now)
                    forget_at = now + 1.0
                if delivered:
                    await asyncio.sleep(0)  # a cancellation (SIGTERM) gets its turn under a flood
        finally:
            queue.undeclare()

    def close(self) -> None:
        self._server.stop()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rig", action="append", metavar="RIG",
                        help="rig name or key-expression chunk, repeatable (default: every rig, '*')")
    parser.add_argument("--host", default="127.0.0.1", help="address the WebSocket server binds (default loopback)")
    parser.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765)")
    parser.add_argument("--backlog", type=int, default=BACKLOG, metavar="MESSAGES",
                        help=f"messages queued per client that reads slower than they come, beyond which its oldest "
                             f"are dropped (default {BACKLOG})")
    parser.add_argument("--max-rigs", type=int, default=MAX_RIGS, metavar="N",
                        help=f"rigs shown at once at most; a new one beyond is refused until one falls silent for "
                             f"{FORGET_AFTER_S:g} s (default {MAX_RIGS}, as vmci serve)")
    parser.add_argument("--new-rigs-per-s", type=float, default=NEW_RIGS_PER_S, metavar="N",
                        help=f"new rigs taken on per second at most (default {NEW_RIGS_PER_S:g}, as vmci serve)")
    add_zenoh_arguments(parser, "connects")


async def _view_until_signalled(view: View, rigs: str, host: str) -> None:
    task = asyncio.create_task(view.run())
    cancel_on_signals(task)
    await view.ready.wait()
    print(f"showing {rigs} on ws://{host}:{view.port}", flush=True)
    await until_signalled(task)
    relay = view.relay
    log.info("relayed %d payloads; refused %s; not shown %s; %d rigs forgotten", relay.relayed, dict(relay.refused),
             dict(relay.skipped), relay.forgotten)


def main(args: argparse.Namespace) -> int:
    if not foxglove_channels.available():
        print(f"vmci view: {foxglove_channels.EXTRA_HINT}", file=sys.stderr)
        return 2
    for option, value, low, high in (("--port", args.port, 1, 65535), ("--backlog", args.backlog, 1, 1_000_000),
                                     ("--max-rigs", args.max_rigs, 1, 10_000),
                                     ("--new-rigs-per-s", args.new_rigs_per_s, 0.001, 10_000)):
        if not low <= value <= high:
            print(f"vmci view: {option} must be {low}..{high}, got {value}", file=sys.stderr)
            return 2
    session = open_session(config_from_args(args))
    try:
        try:
            view = View(session, args.rig or ["*"], host=args.host, port=args.port, backlog=args.backlog,
                        max_rigs=args.max_rigs, new_rigs_per_s=args.new_rigs_per_s)
        except RuntimeError as error:
            print(f"vmci view: cannot serve on {args.host}:{args.port}: {error}", file=sys.stderr)
            return 1
        try:
            asyncio.run(_view_until_signalled(view, ", ".join(args.rig or ["every rig"]), args.host))
        finally:
            view.close()
    finally:
        session.close()
    return 0
