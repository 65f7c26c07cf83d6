"""``vmci ros2-source --topic T --rate HZ``: a ROS 2 topic of poses as a rig's frames, the rmw_zenoh way.

It joins the ROS 2 graph as a node (``vmci_ros2_source``), finds the topic's
publishers through their liveliness tokens (rmw_zenoh's, :mod:`vmci_stream.wire.ros2_graph`)
and subscribes to each one's key: ``geometry_msgs/msg/PoseStamped``,
``geometry_msgs/msg/TransformStamped`` or ``tf2_msgs/msg/TFMessage`` (the
transforms of ``--child-frame``), as mocap4r2, vrpn_mocap and vendors' ROS 2
drivers publish. With ``--type`` it subscribes at once, publishers announced
or not. Each pose becomes a ``VMF1`` frame of one marker (``--marker``, the
segmenter's hand marker by default) on ``vmci/<rig>/frames``, batched as
``vmci qualisys`` batches (:class:`~vmci_stream.wire.frames.FrameBatcher`):
:mod:`vmci_stream.wire.ros2_poses` says how stamps become frame numbers.

When the topic's last publisher is gone (its token undeclared) and nothing came
for ``--end-after`` seconds, the stream ends: an
:class:`~vmci_stream.wire.messages.EndOfStream` on the frames key, as a replay
ends. It reports on ``vmci/<rig>/status`` as ``vmci qualisys`` does
(:class:`~vmci_stream.wire.messages.BridgeStatus`): ``connected`` /
``disconnected`` (a publisher found / gone), ``stream_started``,
``end_of_stream``, ``gap``, ``error`` (the first pose refused of each kind,
which says why; ``protocol_errors`` counts the bad CDR) and ``stats``. Bad
CDR is counted and dropped, never a traceback.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import msgspec
import zenoh

from vmci_services.transport import encodings
from vmci_services.transport.queues import Inbox
from vmci_services.transport.rmw_zenoh import PublisherWatch, Ros2Node
from vmci_services.transport.signals import cancel_on_signals, until_signalled
from vmci_services.transport.zenoh_config import (
    add_batch_hold_argument,
    add_zenoh_arguments,
    config_from_args,
    open_session,
)
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.wire.frames import BATCH_HOLD_S, FrameBatcher, frames_per_message
from vmci_stream.wire.keys import frames_key, is_literal_rig, status_key
from vmci_stream.wire.messages import BridgeCounters, BridgeEvent, BridgeStatus, EndOfStream, encode_message
from vmci_stream.wire.ros2_graph import (
    Endpoint,
    check_domain_id,
    check_namespace,
    check_node_name,
    resolve_topic,
    topic_key,
)
from vmci_stream.wire.ros2_poses import POSE_TYPES, REFUSAL_KINDS, TF_MESSAGE, PoseFrames
from vmci_stream.wire.ros2_types import ros_type_name, type_hash

LOG = logging.getLogger("vmci.ros2_source")
INBOX_SAMPLES = 8192
"""Samples waiting for the loop at most (16 s of a 500 Hz topic); beyond, the oldest are dropped and counted."""
INBOX_BYTES = 16 << 20
MAX_SUBSCRIPTIONS = 8
"""Keys of the topic subscribed to at most: one per type and hash its publishers announce, which is one in
practice; a token flood of made-up hashes must not make the source subscribe without end."""
_HASH = re.compile(r"^(RIHS01_[0-9a-f]{64}|TypeHashNotSupported)$")
"""A type hash chunk of a token we subscribe by: RIHS01, or what rmw_zenoh for Humble (no hashes) writes."""


@dataclass(frozen=True)
class SourceSettings:
    topic: str
    """Fully qualified, or relative to ``namespace``."""
    rate_hz: float
    type_name: str | None = None
    """One of :data:`~vmci_stream.wire.ros2_poses.POSE_TYPES` to subscribe to at once; None: as publishers
    announce."""
    child_frame: str | None = None
    rig: str = "ros2"
    marker: str = HAND_MARKER
    domain_id: int = 0
    node_name: str = "vmci_ros2_source"
    namespace: str = "/"
    scale: float = 1000.0
    batch_hold_s: float = BATCH_HOLD_S
    status_interval_s: float = 1.0
    end_after_s: float = 0.5
    """After the last publisher's token is gone, how long the topic must stay silent before the stream ends
    (samples sent just before the token went may still be on the way)."""


class Ros2Source:
    """A ROS 2 topic of poses as one rig's frames (the module's description); :meth:`run` until cancelled."""

    def __init__(self, settings: SourceSettings, session: zenoh.Session) -> None:
        self.settings = settings
        self.session = session
        self.topic = resolve_topic(settings.topic, settings.namespace)
        self.poses = PoseFrames(settings.rig, settings.marker, settings.rate_hz, settings.child_frame,
                                settings.scale)
        self.counters = BridgeCounters()
        self.ready = asyncio.Event()
        """Set once the node, its subscriptions and the watch on the topic's publishers are declared."""
        self.subscribed: dict[str, str] = {}
        """Data key -> the ROS type its samples are decoded as."""
        self.publishers: dict[str, Endpoint] = {}
        self._had_publishers = False
        self._streaming = False
        self._stream_frames = 0
        self._last_sample = 0.0
        self._logged: set[str] = set()
        self._reported: dict[str, int] = {}
        """Refusals already reported on the status key, by kind."""
        self.watch: PublisherWatch | None = None
        self._closed = False
        self._inbox: Inbox | None = None
        self._node: Ros2Node | None = None
        self._subscribers: list[zenoh.Subscriber] = []
        self._batcher = FrameBatcher(frames_per_message(settings.rate_hz, settings.batch_hold_s))
        self._frames = session.declare_publisher(frames_key(settings.rig), encoding=encodings.FRAME,
                                                 congestion_control=zenoh.CongestionControl.BLOCK)
        self._status = session.declare_publisher(status_key(settings.rig), encoding=encodings.JSON)

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        settings = self.settings
        self._inbox = inbox = Inbox(loop, INBOX_SAMPLES, INBOX_BYTES)
        self._node = Ros2Node(self.session, settings.domain_id, settings.namespace, settings.node_name)
        if settings.type_name is not None:
            self._subscribe(settings.type_name, type_hash(settings.type_name))
        self.watch = watch = PublisherWatch(self.session, settings.domain_id, self.topic,
                                            lambda known: _call_soon(loop, self._publishers_changed, known))
        self.ready.set()
        LOG.info("node %s in domain %d reading %s at %g Hz as rig %s, marker %r", self._node.topic(settings.node_name),
                 settings.domain_id, self.topic, settings.rate_hz, settings.rig, settings.marker)
        next_status = loop.time() + settings.status_interval_s
        try:
            while True:
                due = self._batcher.due(settings.batch_hold_s)
                now = loop.time()
                wait = min(next_status, due if due is not None else next_status) - now
                if self._streaming and not self.publishers and self._had_publishers:
                    wait = min(wait, self._last_sample + settings.end_after_s - now)
                for key, payload, _ in await inbox.take(256, max(wait, 0.0)):
                    self._take(key, payload, loop.time())
                now = loop.time()
                if (due := self._batcher.due(settings.batch_hold_s)) is not None and now >= due:
                    self._put_frames(self._batcher.flush())
                if (self._streaming and not self.publishers and self._had_publishers
                        and now - self._last_sample >= settings.end_after_s):
                    self._end_stream("its last publisher is gone")
                if now >= next_status:
                    self._report_refusals()
                    self._publish_status("stats")
                    next_status = now + settings.status_interval_s
        finally:
            self._closed = True  # a change of publishers already on its way to the loop finds nothing to report on
            watch.undeclare()
            for subscriber in self._subscribers:
                subscriber.undeclare()
            self._put_frames(self._batcher.flush())
            self._node.close()
            self._frames.undeclare()
            self._status.undeclare()

    def _subscribe(self, type_name: str, hash_: str) -> None:
        key = topic_key(self.settings.domain_id, self.topic, type_name, hash_)
        if key in self.subscribed:
            return
        if len(self.subscribed) >= MAX_SUBSCRIPTIONS:
            self._log_once("too many", "publishers of %s announce more than %d types or hashes: %s is left alone",
                           self.topic, MAX_SUBSCRIPTIONS, key)
            return
        assert self._inbox is not None and self._node is not None
        self._subscribers.append(self.session.declare_subscriber(key, self._inbox.handler()))
        self._node.announce_subscription(self.topic, type_name)
        self.subscribed[key] = type_name
        LOG.info("subscribed to %s (%s)", self.topic, type_name)

    def _publishers_changed(self, known: dict[str, Endpoint]) -> None:
        if self._closed:
            return
        settings = self.settings
        for token, endpoint in known.items():
            if token in self.publishers:
                continue
            type_name = ros_type_name(endpoint.dds_type)
            where = f"{endpoint.namespace.rstrip('/')}/{endpoint.node} publishes {self.topic} as {type_name or endpoint.dds_type}"
            self.counters.connections += 1
            self._publish_status("connected", where)
            if type_name not in POSE_TYPES or (settings.type_name is not None and type_name != settings.type_name):
                self._log_once("unread type", "%s, which this source does not read (it reads %s)",
                               where, settings.type_name or ", ".join(POSE_TYPES))
                continue
            if type_name == TF_MESSAGE and settings.child_frame is None:
                self._log_once("no child frame", "%s: give --child-frame to say whose transforms are the rig's", where)
                continue
            if not _HASH.match(endpoint.type_hash):
                self._log_once("no hash", "%s with a type hash that is none: left alone", where)
                continue
            if endpoint.type_hash != type_hash(type_name):
                self._log_once(f"hash of {type_name}", "%s with type hash %s, not ours (%s): another definition "
                               "or ROS distribution; its samples are read as ours, those that are not are counted",
                               where, endpoint.type_hash, type_hash(type_name))
            self._subscribe(type_name, endpoint.type_hash)
        for token in self.publishers.keys() - known.keys():
            self.counters.disconnections += 1
            gone = self.publishers[token]
            self._publish_status("disconnected", f"{gone.namespace.rstrip('/')}/{gone.node} no longer publishes "
                                                 f"{self.topic}")
        self.publishers = known
        self._had_publishers = self._had_publishers or bool(known)

    def _take(self, key: str, payload: bytes, now: float) -> None:
        type_name = self.subscribed.get(key)
        if type_name is None:
            return
        self._last_sample = now
        lost, gaps = self.poses.lost, self.poses.gaps
        frames = self.poses.frames(payload, type_name)
        self.counters.protocol_errors = self.poses.refused["bad_cdr"]
        if self.poses.gaps != gaps:
            self.counters.gaps += 1
            self.counters.lost += self.poses.lost - lost
            self._publish_status("gap", f"frame numbers skipped on {self.topic}", lost=self.poses.lost - lost)
        for frame in frames:
            if not self._streaming:
                self._streaming = True
                self._stream_frames = 0
                self._publish_status("stream_started", f"poses on {self.topic}")
            self._put_frames(self._batcher.add(frame, now))
            self.counters.frames += 1
            self._stream_frames += 1
        if len(self._reported) < len(self.poses.refused):
            self._report_refusals()

    def _end_stream(self, why: str) -> None:
        self._put_frames(self._batcher.end_stream())
        self._frames.put(encode_message(EndOfStream(rig=self.settings.rig, frames=self._stream_frames)),
                         encoding=encodings.JSON)
        self._streaming = False
        self.poses.restart()
        self._publish_status("end_of_stream", why)
        LOG.info("end of stream after %d frames: %s", self._stream_frames, why)

    def _put_frames(self, payload: bytes | None) -> None:
        if payload is not None:
            self._frames.put(payload)

    def _report_refusals(self) -> None:
        assert self._inbox is not None
        self.counters.dropped = sum(self._inbox.dropped.values())
        for kind, count in self.poses.refused.items():
            if kind not in self._reported:
                LOG.warning("refused a pose on %s (%s: %s); further ones are only counted", self.topic, kind,
                            REFUSAL_KINDS[kind])
                self._publish_status("error", f"{kind}: {REFUSAL_KINDS[kind]}")
            self._reported[kind] = count

    def _log_once(self, what: str, message: str, *args: object) -> None:
        if what not in self._logged:
            self._logged.add(what)
            LOG.warning(message, *args)

    def _publish_status(self, event: BridgeEvent, detail: str = "", *, lost: int = 0) -> None:
        self._status.put(encode_message(BridgeStatus(
            rig=self.settings.rig, event=event, time_ns=time.time_ns(), frame_number=self.poses.frame_number,
            lost=lost, detail=detail,
            counters=msgspec.structs.replace(self.counters))))


def _call_soon(loop: asyncio.AbstractEventLoop, callback: Callable[[dict[str, Endpoint]], None],
               known: dict[str, Endpoint]) -> None:
    try:
        loop.call_soon_threadsafe(callback, known)
    except RuntimeError:  # the loop closed while Zenoh was still delivering
        pass


_TYPES = {name.rsplit("/", 1)[1]: name for name in POSE_TYPES}


def _type(text: str) -> str:
    name = _TYPES.get(text, text)
    if name not in POSE_TYPES:
        raise argparse.ArgumentTypeError(f"{text!r} is not one of {', '.join(POSE_TYPES)}")
    return name


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0 < value <= 100_000:
        raise argparse.ArgumentTypeError(f"must be a positive number up to 100000, got {text}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--topic", required=True,
                        help="the ROS 2 topic of poses, e.g. /mocap/rigid_bodies/hand/pose (relative: in --namespace)")
    parser.add_argument("--rate", type=_positive, required=True, metavar="HZ",
                        help="the rate the poses are published at: stamps become frame numbers at it")
    parser.add_argument("--type", type=_type, metavar="TYPE",
                        help=f"subscribe at once as this type ({', '.join(_TYPES)}); default: the type the "
                             "topic's publishers announce")
    parser.add_argument("--child-frame", metavar="FRAME",
                        help="the transforms of this child frame are the rig's (needed for TFMessage)")
    parser.add_argument("--rig", default="ros2", help="rig name in the Zenoh keys vmci/<rig>/... (default: %(default)s)")
    parser.add_argument("--marker", default=HAND_MARKER,
                        help="the marker the poses become, the segmenter's hand marker (default: %(default)s)")
    parser.add_argument("--scale", type=_positive, default=1000.0,
                        help="millimetres per unit of the poses (default: %(default)s, for metres)")
    parser.add_argument("--domain-id", type=int, default=0, metavar="ID", help="ROS_DOMAIN_ID (default: %(default)s)")
    parser.add_argument("--node-name", default="vmci_ros2_source", help="this node's name (default: %(default)s)")
    parser.add_argument("--namespace", default="/", help="this node's namespace (default: %(default)s)")
    parser.add_argument("--end-after", type=_positive, default=0.5, metavar="S",
                        help="once the topic's last publisher is gone, seconds of silence that end the stream "
                             "(default: %(default)s)")
    parser.add_argument("--status-interval", type=_positive, default=1.0, metavar="S",
                        help="seconds between stats messages on vmci/<rig>/status (default: %(default)s)")
    add_batch_hold_argument(parser)
    add_zenoh_arguments(parser, "connects")


def settings_from_args(args: argparse.Namespace) -> SourceSettings:
    """The settings, checked; ValueError says what is wrong in one line."""
    check_domain_id(args.domain_id)
    check_node_name(args.node_name)
    check_namespace(args.namespace)
    resolve_topic(args.topic, args.namespace)
    if not is_literal_rig(args.rig):
        raise ValueError(f"--rig {args.rig!r} is not a rig name (no '/', wildcards or '@', '#', '?')")
    if args.type == TF_MESSAGE and not args.child_frame:
        raise ValueError(f"--type {TF_MESSAGE} needs --child-frame: whose transforms are the rig's")
    settings = SourceSettings(
        topic=args.topic, rate_hz=args.rate, type_name=args.type, child_frame=args.child_frame, rig=args.rig,
        marker=args.marker, domain_id=args.domain_id, node_name=args.node_name, namespace=args.namespace,
        scale=args.scale, batch_hold_s=args.batch_hold, status_interval_s=args.status_interval,
        end_after_s=args.end_after)
    PoseFrames(settings.rig, settings.marker, settings.rate_hz, settings.child_frame, settings.scale)
    return settings


def main(args: argparse.Namespace) -> int:
    try:
        settings = settings_from_args(args)
    except ValueError as error:  # PayloadError too: a rig or marker name a frame cannot carry
        print(f"vmci ros2-source: {str(error).removeprefix('malformed: ')}", file=sys.stderr)
        return 2
    return asyncio.run(_source(settings, config_from_args(args)))


async def _source(settings: SourceSettings, config: zenoh.Config) -> int:
    session = open_session(config)
    try:
        source = Ros2Source(settings, session)
        task = asyncio.create_task(source.run())
        cancel_on_signals(task)
        await until_signalled(task)
    finally:
        session.close()
    return 0

