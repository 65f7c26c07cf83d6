"""``vmci serve``: the segmenter service. Frames in on ``vmci/<rig>/frames``; events, forecasts and metrics out.

Zenoh delivers samples on its own threads into a :class:`~vmci_services.transport.queues.FrameQueue`
(bounded, drop-oldest, never waiting on the segmenter), which the event loop
takes them from, woken by a doorbell at low load and polling at high load,
into each rig's own bounded queue (:class:`~vmci_stream.service.rig_queues.RigQueues`),
served round-robin. Each rig has its own :class:`~vmci_stream.service.rig_stream.RigStream`, which
also counts the frames dropped (holes in its frame numbers) and refuses a stream
that runs ahead of the wall clock (``max_lead_s``, ``unpaced_rigs``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import logging
import sys
import time
from collections import Counter
from pathlib import Path
from typing import cast

import msgspec
import zenoh

from vmci_services.transport import encodings
from vmci_services.transport.queues import FrameQueue
from vmci_services.transport.rmw_zenoh import ServiceRos2Output
from vmci_services.transport.signals import cancel_on_signals, until_signalled
from vmci_services.transport.zenoh_config import (
    add_zenoh_arguments,
    given_options,
    is_matched,
    open_session,
    session_config,
    zenoh_config_path,
)
from vmci_stream.errors import FileFormatError
from vmci_stream.labelling.classifier import NearestNeighbour
from vmci_stream.labelling.gallery import Gallery, check_rate, read_gallery
from vmci_stream.service.config import ServiceConfig, parse_config, read_config_payload
from vmci_stream.service.rig_queues import RigQueues
from vmci_stream.service.rig_stream import NOTHING, Outcome, RigStream
from vmci_stream.wire.keys import is_literal_rig, key_for, rig_of_key
from vmci_stream.wire.messages import Metrics, encode_message
from vmci_stream.wire.ros2 import ROS2_KEY, ROS2_TOPIC

log = logging.getLogger("vmci.serve")

# Payloads moved from Zenoh's ring to the rigs' queues per turn of the event loop: more than arrive during
# any round, so that the ring (shared by every rig) stays nearly empty and only the rigs' own queues fill.
_DRAIN = 8192
TURN_S = 0.005
"""Most time one turn of the loop spends segmenting (a round more at most) before Zenoh's ring is emptied again
and the metrics timer and held events get their turn."""


QUIET_METRICS_EVERY = 10
"""A rig that sent nothing since its last metrics gets them only every this many intervals (a heartbeat):
after a flood of fresh names, metrics for every rig each interval cost the service a core's tenth."""

HELD_EVENTS_CHECK_S = 0.02
"""How often the loop looks whether held events may go out while there are some (see :class:`EventOutput`)."""
MATCH_GRACE_S = 2.0
"""How long a new rig's events wait for a subscriber to match before they are published anyway."""


class EventOutput:
    """A rig's segments publisher that holds events until a subscriber has matched.

    Zenoh drops what is published before the publisher knows of a subscriber
    (through a router that takes a moment after the declaration). The service
    must not wait for it, so early events are held, in order, and sent once
    matched, or after ``MATCH_GRACE_S`` when nobody listens.
    """

    def __init__(self, publisher: zenoh.Publisher, now: float) -> None:
        self.publisher = publisher
        self._pending: list[bytes] = []
        self._declared = now

    @property
    def holding(self) -> bool:
        return bool(self._pending)

    def put(self, payload: bytes, now: float) -> None:
        if not self._pending and is_matched(self.publisher):
            self.publisher.put(payload)
            return
        self._pending.append(payload)
        self.flush(now)

    def flush(self, now: float) -> None:
        if self._pending and (is_matched(self.publisher) or now - self._declared > MATCH_GRACE_S):
            for payload in self._pending:
                self.publisher.put(payload)
            self._pending.clear()


class Admission:
    """Which new rigs the service takes on: at most ``max_rigs`` live, at most ``per_s`` a second (a burst of
    as many). Taking a rig on costs milliseconds (two publishers), so a flood of fresh names is refused at
    this rate instead of starving the rigs already running."""

    def __init__(self, max_rigs: int, per_s: float) -> None:
        self.max_rigs = max_rigs
        self.per_s = per_s
        self._tokens = max(1.0, per_s)
        self._at = time.monotonic()

    def refusal(self, live_rigs: int) -> str | None:
        """None when one more rig may be taken on now (and counts it), else the refusal's kind."""
        if live_rigs >= self.max_rigs:
            return "too_many_rigs"
        now = time.monotonic()
        self._tokens = min(max(1.0, self.per_s), self._tokens + (now - self._at) * self.per_s)
        self._at = now
        if self._tokens < 1.0:
            return "admission_limited"
        self._tokens -= 1.0
        return None


class SegmenterService:
    """Segments every rig matching the configuration's key expressions, each with its own state.

    A rig is taken on with its first payload, if its key's rig chunk is literal (a put on
    ``vmci/*/frames`` is refused, or its events would reach every rig's subscribers) and
    :class:`Admission` allows; it is forgotten, publishers and all, ``evict_after_s`` after its stream
    ended and it fell silent. Refusals are counted in ``refused`` and logged once per kind.

    Every turn of the loop moves what Zenoh delivered into the rigs' own queues (:class:`RigQueues`) and
    then segments one payload of each rig that has one: however much one rig sends, another waits for at
    most one payload of it.
    """

    def __init__(self, session: zenoh.Session, config: ServiceConfig, gallery: Gallery | None = None) -> None:
        self.session = session
        self.config = config
        self._ros2 = ServiceRos2Output(session, config.ros2) if config.ros2.enabled or config.ros2.bridge else None
        """Events and metrics also for ROS 2 (config.ros2: natively as rmw_zenoh publishes, and/or the bridge key)."""
        self.classifier = NearestNeighbour(gallery) if gallery is not None else None
        """Names the building blocks (one for all rigs: it holds only the gallery)."""
        self.streams: dict[str, RigStream] = {}
        self.refused: Counter[str] = Counter()
        """Payloads refused before reaching a rig, by kind (``SERVICE_REFUSAL_KINDS``)."""
        self.evicted = 0
        """Rigs forgotten after their stream ended and they fell silent."""
        self._admission = Admission(config.max_rigs, config.new_rigs_per_s)
        self._holding: set[EventOutput] = set()
        """The segments outputs holding events for a subscriber: flushed every turn (a scan of every rig's
        output, every millisecond, cost the service a percent of a core per hundred rigs)."""
        self._publishers: dict[str, tuple[EventOutput, zenoh.Publisher]] = {}
        self._forecasts: dict[str, zenoh.Publisher] = {}
        """Each rig's publisher of ``vmci/<rig>/forecasts``, declared with its first forecast."""
        self._routes: dict[str, tuple[str, RigStream, EventOutput, zenoh.Publisher]] = {}
        """Frames key -> its rig, stream and publishers: one lookup per frame."""
        self.queue: FrameQueue | None = None
        self.rig_queues = RigQueues(config.queue_bytes)
        self.ready = asyncio.Event()
        """Set once the subscribers are declared: frames published from then on are received."""

    def _refuse(self, kind: str, key: str) -> None:
        if kind not in self.refused:
            log.warning("refused a payload on %s (%s); further ones of this kind are only counted", key, kind)
        self.refused[kind] += 1

    def _stream(self, rig: str) -> tuple[RigStream, EventOutput, zenoh.Publisher]:
        stream = self.streams.get(rig)
        if stream is None:
            config = self.config
            stream = RigStream(rig, config.segmenter, config.hand_marker, config.source_rate_hz,
                               max_time_jump_s=config.max_time_jump_s, clock_change_frames=config.clock_change_frames,
                               max_lead_s=config.max_lead_s_of(rig), classifier=self.classifier)
            self.streams[rig] = stream
            log.info("rig %s: first payload, segmenting", rig)
        if rig not in self._publishers:
            prefix = self.config.key_prefix
            # Events must not be lost to congestion: the publisher waits instead (events are rare).
            self._publishers[rig] = (
                EventOutput(self.session.declare_publisher(key_for(rig, "segments", prefix),
                                                           congestion_control=zenoh.CongestionControl.BLOCK,
                                                           encoding=encodings.JSON),
                            time.monotonic()),
                self.session.declare_publisher(key_for(rig, "metrics", prefix), encoding=encodings.JSON),
            )
        segments, metrics = self._publishers[rig]
        return stream, segments, metrics

    async def run(self) -> None:
        """Serve until cancelled."""
        self.queue = queue = FrameQueue(self.session, self.config.frames_key_expressions(), self.config.queue_capacity,
                                        on_too_large=lambda key: self._refuse("too_large", key))
        metrics_task = asyncio.create_task(self._publish_metrics())
        # What exists now lives as long as the service: keep it out of the collector's full passes,
        # which otherwise walk it every few thousand frames and stall one frame for milliseconds.
        gc.freeze()
        self.ready.set()
        rig_queues = self.rig_queues
        try:
            while True:
                if rig_queues.waiting:
                    delivered = queue.take(_DRAIN)
                else:  # Held events are flushed between turns: while some wait, the loop looks often.
                    delivered = await queue.next_batch(_DRAIN, HELD_EVENTS_CHECK_S if self._holding else None)
                for key, payload, arrival in delivered:
                    rig_queues.put(key, payload, arrival)
                # Rounds until the queues are empty or the turn has lasted TURN_S: a turn per round cost more
                # in the loop's own work than a round of light payloads takes.
                turn_ends = time.perf_counter() + TURN_S
                handled = False
                while rig_queues.waiting:
                    for key, payload, arrival in rig_queues.next_round():
                        self._handle(key, payload, arrival)
                    handled = True
                    if time.perf_counter() >= turn_ends:
                        break
                if self._holding:
                    now = time.monotonic()
                    for output in list(self._holding):
                        output.flush(now)
                        if not output.holding:
                            self._holding.discard(output)
                if handled:
                    await asyncio.sleep(0)  # the metrics timer and held events get their turn under load
        finally:
            metrics_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await metrics_task
            queue.undeclare()
            now = time.monotonic() + MATCH_GRACE_S
            for segments, metrics in self._publishers.values():
                segments.flush(now)
                segments.publisher.undeclare()
                metrics.undeclare()
            self._publishers.clear()
            for forecasts in self._forecasts.values():
                forecasts.undeclare()
            self._forecasts.clear()
            self._routes.clear()
            if self._ros2 is not None:
                self._ros2.close()

    def _handle(self, key: str, payload: bytes, arrival: int) -> None:
        route = self._routes.get(key)
        if route is None:
            rig = rig_of_key(key, "frames", self.config.key_prefix)
            if rig is None:
                return
            if not is_literal_rig(rig):
                self._refuse("not_literal_rig", key)
                return
            if rig not in self.streams:
                refusal = self._admission.refusal(len(self.streams))
                if refusal is not None:
                    self._refuse(refusal, key)
                    return
            route = self._routes[key] = (rig, *self._stream(rig))
            self.rig_queues.admit(key)
        rig, stream, segments, _ = route
        try:
            # Behind this rig (more of its payloads wait), its forecasts are superseded before they are out: skip them.
            outcome = stream.handle(payload, arrival, forecast=not self.rig_queues.backlog(key))
        except Exception:  # a segmenter bug must not take the other rigs down with it
            if "segmenter_failed" not in stream.rejected:
                log.exception("rig %s: segmenter failed; restarting its stream (further failures are only counted)",
                              rig)
            stream.abandon()
            return
        if outcome is not NOTHING:
            self._publish(rig, stream, segments, outcome)

    def _publish(self, rig: str, stream: RigStream, segments: EventOutput, outcome: Outcome) -> None:
        for part in outcome.in_order():
            self._publish_one(rig, stream, segments, part)

    def _publish_one(self, rig: str, stream: RigStream, segments: EventOutput, outcome: Outcome) -> None:
        if outcome.rejected is not None and outcome.first_of_kind:
            log.warning("rig %s: rejected payload (%s); further ones of this kind are only counted",
                        rig, outcome.rejected)
        now = time.monotonic()
        if outcome.started is not None:
            segments.put(encode_message(outcome.started), now)
            log.info("rig %s: stream started (%s), epoch %d from frame %d", rig, outcome.started.reason,
                     outcome.started.epoch, outcome.started.first_frame_number)
        for event in outcome.events:
            event = msgspec.structs.replace(event, wall_time_ns=time.time_ns())
            payload = encode_message(event)
            segments.put(payload, now)
            if self._ros2 is not None:
                self._ros2.event(event, payload)
        if outcome.events:
            stream.published(outcome.arrival_ns, len(outcome.events))
        if outcome.forecasts:
            self._publish_forecasts(rig, outcome)
        if outcome.end is not None:
            segments.put(encode_message(outcome.end), now)
            log.info("rig %s: end of stream %s after %d frames%s", rig, outcome.end.demo or "", outcome.end.frames,
                     " (its frames stopped)" if outcome.end.timed_out else "")
        if segments.holding:
            self._holding.add(segments)

    def _publish_forecasts(self, rig: str, outcome: Outcome) -> None:
        publisher = self._forecasts.get(rig)
        if publisher is None:
            # Congestion drops a forecast rather than wait: the next one, a step later, supersedes it.
            publisher = self._forecasts[rig] = self.session.declare_publisher(
                key_for(rig, "forecasts", self.config.key_prefix), encoding=encodings.JSON)
        for forecast in outcome.forecasts:
            publisher.put(encode_message(msgspec.structs.replace(forecast, wall_time_ns=time.time_ns())))

    def evict_silent_rigs(self) -> None:
        """Forget the rigs whose stream has ended and that sent nothing for ``evict_after_s``: state,
        publishers, route and metrics (a rig that comes back later starts a new run)."""
        horizon = time.perf_counter_ns() - int(self.config.evict_after_s * 1e9)
        silent = [rig for rig, stream in self.streams.items() if not stream.open and stream.last_payload_ns < horizon]
        for rig in silent:
            stream = self.streams.pop(rig)
            key = key_for(rig, "frames", self.config.key_prefix)
            self._routes.pop(key, None)
            self.rig_queues.forget(key)
            segments, metrics = self._publishers.pop(rig)
            if not stream.quiet:
                # A stream that ended late (the service lagging) is forgotten in the tick that ended it: its last
                # metrics, with the ended stream's totals, go out first.
                self._put_metrics(metrics, self._metrics(stream, self.config.metrics_interval_s))
            segments.flush(time.monotonic() + MATCH_GRACE_S)
            self._holding.discard(segments)
            segments.publisher.undeclare()
            metrics.undeclare()
            if (forecasts := self._forecasts.pop(rig, None)) is not None:
                forecasts.undeclare()
        if silent:
            self.evicted += len(silent)
            log.info("forgot %d silent rig(s) whose streams had ended; %d live", len(silent), len(self.streams))

    def _put_metrics(self, publisher: zenoh.Publisher, metrics: Metrics) -> None:
        payload = encode_message(metrics)
        publisher.put(payload)
        if self._ros2 is not None:
            self._ros2.metrics(metrics, payload)

    def _metrics(self, stream: RigStream, interval_s: float) -> Metrics:
        key = key_for(stream.rig, "frames", self.config.key_prefix)
        queues = self.rig_queues
        refused = dict(self.refused)
        if queues.newcomers_dropped:
            refused["newcomer_queue_full"] = queues.newcomers_dropped
        return stream.metrics(interval_s=interval_s, queue_depth=queues.backlog(key),
                              queue_capacity=self.config.queue_bytes, queue_bytes=queues.queued_bytes,
                              queue_dropped=queues.dropped(key),
                              service_refused=refused, live_rigs=len(self.streams))

    def end_idle_streams(self) -> None:
        """End the streams of rigs whose frames stopped ``idle_end_s`` ago (see ServiceConfig.idle_end_s)."""
        if not self.config.idle_end_s:
            return
        now = time.perf_counter_ns()
        idle_ns = int(self.config.idle_end_s * 1e9)
        for rig, stream in self.streams.items():
            outcome = stream.expire(now, idle_ns)
            if outcome is not None:
                self._publish(rig, stream, self._publishers[rig][0], outcome)

    async def _publish_metrics(self) -> None:
        interval = self.config.metrics_interval_s
        loop = asyncio.get_running_loop()
        last = loop.time()
        tick = 0
        while True:
            await asyncio.sleep(interval)
            now = loop.time()
            tick += 1
            self.end_idle_streams()
            self.evict_silent_rigs()
            for index, (rig, stream) in enumerate(list(self.streams.items())):
                # Evicted meanwhile, or silent: then only its heartbeat, the silent rigs' spread over the intervals.
                if rig not in self.streams or (stream.quiet and (tick + index) % QUIET_METRICS_EVERY):
                    continue
                self._put_metrics(self._publishers[rig][1], self._metrics(stream, now - last))
                # One rig per turn: a rig's metrics take ~0.3 ms, and 50 at once held every frame back 15 ms.
                await asyncio.sleep(0)
            last = now

    @property
    def dropped(self) -> int:
        """Frames dropped (or lost on the way), all rigs together."""
        return sum(stream.dropped for stream in self.streams.values())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="service configuration (.toml or .json); default: defaults")
    parser.add_argument("--rig", action="append", metavar="RIG",
                        help="rig name or key-expression chunk, repeatable (overrides the config's rigs)")
    parser.add_argument("--unpaced-rig", action="append", metavar="RIG",
                        help="rig name or key-expression chunk whose stream may run ahead of the wall clock (a "
                             "recording replayed faster than real time), repeatable (adds to the config's "
                             "unpaced_rigs)")
    parser.add_argument("--hand-marker", metavar="NAME",
                        help="the marker segmented as the hand, by its label in the frames (overrides the config's "
                             "hand_marker, default 'Hand top'); frames without it are refused, the log naming the "
                             "markers they have")
    parser.add_argument("--gallery", metavar="GALLERY.json",
                        help="name each building block against this gallery (`vmci gallery`; overrides the config's)")
    ros2 = parser.add_argument_group("ROS 2 (docs/ros2.md; they override the config's [ros2])")
    ros2.add_argument("--ros2", action="store_true",
                      help="also publish events and rig status on ROS 2 topics the way rmw_zenoh does: a ROS 2 with "
                           "RMW_IMPLEMENTATION=rmw_zenoh_cpp reaching this session finds them, no bridge needed")
    ros2.add_argument("--ros2-domain-id", type=int, metavar="ID", help="the ROS 2 side's ROS_DOMAIN_ID (default: 0)")
    ros2.add_argument("--ros2-node-name", metavar="NAME", help="the publishing node's name (default: vmci_segmenter)")
    ros2.add_argument("--ros2-namespace", metavar="NS", help="the node's namespace, the topics' too (default: /)")
    ros2.add_argument("--ros2-bridge", action="store_true",
                      help=f"also every event's JSON as a CDR std_msgs/msg/String on the plain Zenoh key {ROS2_KEY}, "
                           f"which zenoh-bridge-ros2dds maps to the ROS 2 topic {ROS2_TOPIC}")
    add_zenoh_arguments(parser, "overrides_config")


def config_with_overrides(args: argparse.Namespace) -> tuple[ServiceConfig, set[str]]:
    """The configuration with the command line's options applied, and which of the Zenoh ``mode``, ``listen``
    and ``connect`` were given (in the file's ``[zenoh]`` or on the command line: they win over a Zenoh
    configuration file)."""
    source = args.config or "command line"
    payload = read_config_payload(args.config) if args.config else {}
    config = parse_config(payload, source)
    # A valid file is a table of tables (parse_config accepted it): its [zenoh] keys are what it sets.
    explicit = set(cast("dict[str, dict[str, object]]", payload).get("zenoh", {})) | given_options(args)
    settings = msgspec.to_builtins(config)
    settings["zenoh"].update({
        name: value for name, value in (("listen", args.listen), ("connect", args.connect), ("mode", args.mode),
                                        ("config_file", args.zenoh_config and str(args.zenoh_config)))
        if value is not None})
    if getattr(args, "unpaced_rig", None):
        settings["unpaced_rigs"] = [*settings["unpaced_rigs"], *args.unpaced_rig]
    settings["ros2"].update({name: value for name, value in (
        ("enabled", getattr(args, "ros2", False) or None), ("bridge", getattr(args, "ros2_bridge", False) or None),
        ("domain_id", getattr(args, "ros2_domain_id", None)), ("node_name", getattr(args, "ros2_node_name", None)),
        ("namespace", getattr(args, "ros2_namespace", None))) if value is not None})
    return parse_config({**settings, **({"rigs": args.rig} if args.rig else {}),
                         **({"hand_marker": args.hand_marker} if getattr(args, "hand_marker", None) else {}),
                         **({"gallery": args.gallery} if getattr(args, "gallery", None) else {})}, source), explicit


def load_service_gallery(config: ServiceConfig) -> Gallery | None:
    """The configuration's gallery, checked against the segmentation rate; FileFormatError names the file."""
    if config.gallery is None:
        return None
    return check_rate(read_gallery(config.gallery), config.segmenter.rate_hz, config.gallery)


async def _serve_until_signalled(config: ServiceConfig, explicit: set[str], gallery: Gallery | None = None) -> None:
    settings = config.zenoh
    # A client does not listen: it reaches everything through its router.
    listen = settings.listen if settings.mode == "peer" else []
    session = open_session(session_config(listen, settings.connect, settings.mode, timestamping=True,
                                          connect_timeout_ms=10_000 if settings.mode == "client" else None,
                                          zenoh_config=zenoh_config_path(settings.config_file), explicit=explicit))
    service = SegmenterService(session, config, gallery)
    task = asyncio.create_task(service.run())
    cancel_on_signals(task)
    await service.ready.wait()
    log.info("segmenting %s; listening on %s, connecting to %s", ", ".join(config.frames_key_expressions()),
             listen or "nothing", settings.connect or "nothing")
    try:
        await until_signalled(task)
    finally:
        session.close()


def main(args: argparse.Namespace) -> int:
    try:
        config, explicit = config_with_overrides(args)
        gallery = load_service_gallery(config)
    except FileFormatError as error:
        print(f"vmci serve: {error}", file=sys.stderr)
        return 2
    asyncio.run(_serve_until_signalled(config, explicit, gallery))
    return 0
