"""``vmci serve``: the segmenter service. Frames in on ``vmci/<rig>/frames``; segment events and metrics out.

Zenoh delivers samples on its own threads into a :class:`~vmci_services.queues.FrameQueue`
(bounded, drop-oldest, never waiting on the segmenter), which the event loop
polls. Each rig has its own :class:`~vmci_stream.service.rig_stream.RigStream`, which
also counts the frames dropped (holes in its frame numbers).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import logging
import signal
import sys
import time
from pathlib import Path

import zenoh

from vmci_services import encodings
from vmci_services.queues import FrameQueue
from vmci_services.zenoh_config import add_zenoh_arguments, session_config
from vmci_stream.errors import FileFormatError
from vmci_stream.service.config import ServiceConfig, load_config, parse_config
from vmci_stream.service.rig_stream import NOTHING, Outcome, RigStream
from vmci_stream.wire.keys import key_for, rig_of_key
from vmci_stream.wire.messages import encode_message
from vmci_stream.wire.ros2 import CDR_ENCODING, ROS2_KEY, ROS2_TOPIC, ROS2_TYPE, encode_string_message

log = logging.getLogger("vmci.serve")

# Payloads taken from the queue per turn of the event loop: small enough that the metrics timer and the
# held events get their turn under load.
_BATCH = 256
POLL_S = 0.001
"""How long the loop sleeps when it found the queue empty while frames are flowing: they wait at most about
this long (the event loop's timers have millisecond resolution)."""
QUIET_AFTER_S = 0.2
QUIET_POLL_S = 0.02
"""Once no frame has come for ``QUIET_AFTER_S`` the loop polls every ``QUIET_POLL_S``, so that an idle service
hardly wakes up (``vmci bench --stream`` reports its CPU); only the first frame after a pause waits up to 20 ms."""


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
        if not self._pending and self.publisher.matching_status.matching:
            self.publisher.put(payload)
            return
        self._pending.append(payload)
        self.flush(now)

    def flush(self, now: float) -> None:
        if self._pending and (self.publisher.matching_status.matching or now - self._declared > MATCH_GRACE_S):
            for payload in self._pending:
                self.publisher.put(payload)
            self._pending.clear()


class SegmenterService:
    """Segments every rig matching the configuration's key expressions, each with its own state."""

    def __init__(self, session: zenoh.Session, config: ServiceConfig, ros2: bool = False) -> None:
        self.session = session
        self.config = config
        self._ros2 = session.declare_publisher(ROS2_KEY, encoding=zenoh.Encoding(CDR_ENCODING),
                                               congestion_control=zenoh.CongestionControl.BLOCK) if ros2 else None
        """Every event also as a CDR std_msgs/String on the key zenoh-bridge-ros2dds maps to ROS2_TOPIC."""
        self.streams: dict[str, RigStream] = {}
        self._publishers: dict[str, tuple[EventOutput, zenoh.Publisher]] = {}
        self._routes: dict[str, tuple[str, RigStream, EventOutput, zenoh.Publisher]] = {}
        """Frames key -> its rig, stream and publishers: one lookup per frame."""
        self.queue: FrameQueue | None = None
        self.queue_depth = 0
        """Frames found queued at the latest turn of the loop."""
        self.ready = asyncio.Event()
        """Set once the subscribers are declared: frames published from then on are received."""

    def _stream(self, rig: str) -> tuple[RigStream, EventOutput, zenoh.Publisher]:
        stream = self.streams.get(rig)
        if stream is None:
            stream = RigStream(rig, self.config.segmenter, self.config.hand_marker, self.config.source_rate_hz)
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
        self.queue = queue = FrameQueue(self.session, self.config.frames_key_expressions(), self.config.queue_capacity)
        metrics_task = asyncio.create_task(self._publish_metrics())
        # What exists now lives as long as the service: keep it out of the collector's full passes,
        # which otherwise walk it every few thousand frames and stall one frame for milliseconds.
        gc.freeze()
        self.ready.set()
        try:
            loop = asyncio.get_running_loop()
            last_frames = loop.time()
            while True:
                batch = queue.take(_BATCH)
                self.queue_depth = len(batch)
                for key, payload, arrival in batch:
                    self._handle(key, payload, arrival)
                if any(output.holding for output, _ in self._publishers.values()):
                    now = time.monotonic()
                    for output, _ in self._publishers.values():
                        output.flush(now)
                if batch:
                    last_frames = loop.time()
                    await asyncio.sleep(0)
                else:
                    await asyncio.sleep(POLL_S if loop.time() - last_frames < QUIET_AFTER_S else QUIET_POLL_S)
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
            self._routes.clear()

    def _handle(self, key: str, payload: bytes, arrival: int) -> None:
        route = self._routes.get(key)
        if route is None:
            rig = rig_of_key(key, "frames", self.config.key_prefix)
            if rig is None:
                return
            route = self._routes[key] = (rig, *self._stream(rig))
        rig, stream, segments, _ = route
        try:
            outcome = stream.handle(payload, arrival)
        except Exception:  # a segmenter bug must not take the other rigs down with it
            if "segmenter_failed" not in stream.rejected:
                log.exception("rig %s: segmenter failed; restarting its stream (further failures are only counted)",
                              rig)
            stream.abandon()
            return
        if outcome is NOTHING:
            return
        if outcome.rejected is not None and outcome.first_of_kind:
            log.warning("rig %s: rejected payload (%s); further ones of this kind are only counted",
                        rig, outcome.rejected)
        self._publish(rig, stream, segments, outcome, arrival)

    def _publish(self, rig: str, stream: RigStream, segments: EventOutput, outcome: Outcome, arrival: int) -> None:
        now = time.monotonic()
        if outcome.started is not None:
            segments.put(encode_message(outcome.started), now)
            log.info("rig %s: stream started (%s), epoch %d from frame %d", rig, outcome.started.reason,
                     outcome.started.epoch, outcome.started.first_frame_number)
        for event in outcome.events:
            event = event.model_copy(update={"wall_time_ns": time.time_ns()})
            payload = encode_message(event)
            segments.put(payload, now)
            if self._ros2 is not None:
                self._ros2.put(encode_string_message(payload.decode()))
        if outcome.events:
            stream.published(arrival, len(outcome.events))
        if outcome.end is not None:
            segments.put(encode_message(outcome.end), now)
            log.info("rig %s: end of stream %s after %d frames%s", rig, outcome.end.demo or "", outcome.end.frames,
                     " (its frames stopped)" if outcome.end.timed_out else "")

    def end_idle_streams(self) -> None:
        """End the streams of rigs whose frames stopped ``idle_end_s`` ago (see ServiceConfig.idle_end_s)."""
        if not self.config.idle_end_s:
            return
        now = time.perf_counter_ns()
        idle_ns = int(self.config.idle_end_s * 1e9)
        for rig, stream in self.streams.items():
            outcome = stream.expire(now, idle_ns)
            if outcome is not None:
                self._publish(rig, stream, self._publishers[rig][0], outcome, now)

    async def _publish_metrics(self) -> None:
        interval = self.config.metrics_interval_s
        loop = asyncio.get_running_loop()
        last = loop.time()
        while True:
            await asyncio.sleep(interval)
            now = loop.time()
            self.end_idle_streams()
            for rig, stream in list(self.streams.items()):
                metrics = stream.metrics(interval_s=now - last, queue_depth=self.queue_depth,
                                         queue_capacity=self.config.queue_capacity)
                self._publishers[rig][1].put(encode_message(metrics))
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
    parser.add_argument("--ros2", action="store_true",
                        help=f"also publish every event as a CDR {ROS2_TYPE} (its JSON) on the Zenoh key "
                             f"{ROS2_KEY}, which zenoh-bridge-ros2dds maps to the ROS 2 topic {ROS2_TOPIC}")
    add_zenoh_arguments(parser, "overrides_config")


def config_with_overrides(args: argparse.Namespace) -> ServiceConfig:
    config = load_config(args.config) if args.config else ServiceConfig()
    zenoh_settings = config.zenoh.model_copy(update={
        name: value for name, value in (("listen", args.listen), ("connect", args.connect), ("mode", args.mode))
        if value is not None})
    return parse_config({**config.model_dump(), "zenoh": zenoh_settings.model_dump(),
                         **({"rigs": args.rig} if args.rig else {})}, args.config or "command line")


async def _serve_until_signalled(config: ServiceConfig, ros2: bool = False) -> None:
    settings = config.zenoh
    # A client does not listen: it reaches everything through its router.
    listen = settings.listen if settings.mode == "peer" else []
    session = zenoh.open(session_config(listen, settings.connect, settings.mode, timestamping=True,
                                        connect_timeout_ms=10_000 if settings.mode == "client" else None))
    service = SegmenterService(session, config, ros2=ros2)
    task = asyncio.create_task(service.run())
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, task.cancel)
    await service.ready.wait()
    log.info("segmenting %s; listening on %s, connecting to %s", ", ".join(config.frames_key_expressions()),
             listen or "nothing", settings.connect or "nothing")
    try:
        await task
    except asyncio.CancelledError:
        pass
    finally:
        session.close()


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    try:
        config = config_with_overrides(args)
    except FileFormatError as error:
        print(f"vmci serve: {error}", file=sys.stderr)
        return 2
    asyncio.run(_serve_until_signalled(config, ros2=args.ros2))
    return 0
