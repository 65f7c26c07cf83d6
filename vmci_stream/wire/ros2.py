"""What ``vmci serve --ros2`` publishes to ROS 2: its topics, and each message as the CDR a ROS 2 node reads.

Natively (rmw_zenoh's keys and tokens, :mod:`vmci_stream.wire.ros2_graph`), one
node publishes, each topic resolved in the node's namespace (docs/ros2.md):

==========================  ===============================  =====================================================
topic                       type                             what
==========================  ===============================  =====================================================
``vmci/segment_events``     ``std_msgs/msg/String``          every segment event's JSON (a stock ROS 2 echoes it)
``vmci/segments``           ``vmci_msgs/msg/SegmentEvent``   every segment event, typed (``schemas/ros2/``)
``vmci/rig_status``         ``vmci_msgs/msg/RigStatus``      each rig's health, every metrics interval
``vmci/metrics``            ``std_msgs/msg/String``          each rig's metrics JSON, every metrics interval
==========================  ===============================  =====================================================

Every rig's messages go to the same topics (the rig is in each message: a rig
name need not be a valid ROS name). A new kind of output (forecasts) is one
more row of :data:`SERVICE_TOPICS` and its conversion.

For ``zenoh-bridge-ros2dds`` (``--ros2-bridge``): the events' JSON as a CDR
``std_msgs/msg/String`` on the plain key :data:`ROS2_KEY`, which the bridge
maps to the ROS topic :data:`ROS2_TOPIC`. Each event carries ``wall_time_ns``
(ns since the epoch at publication) beside its stream times, so a controller
can align it with its own clock.

A CDR ``std_msgs/msg/String``, little-endian::

    offset  size  field
    0       4     encapsulation header 00 01 00 00 (CDR, little-endian)
    4       4     u32 length of the string in bytes, its terminating NUL included
    8       n     UTF-8 text, then one NUL byte
"""

from __future__ import annotations

import math
import struct
from typing import Any, NamedTuple

from vmci_stream.wire.messages import Metrics, SegmentEvent
from vmci_stream.wire.ros2_cdr import CDR_ENCODING, LITTLE_ENDIAN_HEADER, encode
from vmci_stream.wire.ros2_types import INTERFACE_PACKAGE

__all__ = ["CDR_ENCODING", "ROS2_KEY", "ROS2_TOPIC", "ROS2_TYPE", "SERVICE_TOPICS", "ServiceTopic",
           "encode_rig_status", "encode_segment_event", "encode_string_message"]

STRING_TYPE = "std_msgs/msg/String"
SEGMENT_EVENT_TYPE = f"{INTERFACE_PACKAGE}/msg/SegmentEvent"
RIG_STATUS_TYPE = f"{INTERFACE_PACKAGE}/msg/RigStatus"


class ServiceTopic(NamedTuple):
    name: str
    """Relative: resolved in the node's namespace."""
    type_name: str
    carries: str
    """Which of the service's messages it carries: ``event`` or ``metrics``."""


SERVICE_TOPICS = (
    ServiceTopic("vmci/segment_events", STRING_TYPE, "event"),
    ServiceTopic("vmci/segments", SEGMENT_EVENT_TYPE, "event"),
    ServiceTopic("vmci/rig_status", RIG_STATUS_TYPE, "metrics"),
    ServiceTopic("vmci/metrics", STRING_TYPE, "metrics"),
)
"""Every topic ``vmci serve --ros2`` publishes."""

ROS2_TOPIC = "/vmci_segment_events"
ROS2_TYPE = STRING_TYPE
ROS2_KEY = ROS2_TOPIC.removeprefix("/")
"""The Zenoh key ``zenoh-bridge-ros2dds`` maps :data:`ROS2_TOPIC` to (its default: the topic without its slash)."""

_STATUS_CODES = {"final": 0, "tentative": 1, "retracted": 2}
_UINT64_MAX = 2**64 - 1


def encode_string_message(text: str) -> bytes:
    """``text`` as a CDR-encoded ``std_msgs/msg/String``.

    Examples
    --------
    >>> encode_string_message("hi")
    b'\\x00\\x01\\x00\\x00\\x03\\x00\\x00\\x00hi\\x00'
    """
    data = text.encode() + b"\0"
    return LITTLE_ENDIAN_HEADER + struct.pack("<I", len(data)) + data


def _header(wall_time_ns: int) -> dict[str, Any]:
    sec, nanosec = divmod(wall_time_ns, 1_000_000_000)
    # builtin_interfaces/Time holds an i32 of seconds: the clock past 2038 saturates rather than fail to publish.
    return {"stamp": {"sec": min(sec, 2**31 - 1), "nanosec": nanosec}, "frame_id": ""}


def _count(value: int) -> int:
    return min(value, _UINT64_MAX)


def _or_nan(value: float | None) -> float:
    return math.nan if value is None else value


def encode_segment_event(event: SegmentEvent) -> bytes:
    """``event`` as a CDR ``vmci_msgs/msg/SegmentEvent`` (its header stamped with ``wall_time_ns``).

    Examples
    --------
    >>> from vmci_stream.wire.ros2_cdr import decode
    >>> event = SegmentEvent(rig="rig1", sequence=0, epoch=0, status="final", sample_index=40, time_s=2.0,
    ...                      segment_start_index=0, segment_start_s=0.0, segment_end_index=40, segment_end_s=2.0,
    ...                      centre=2, posterior=0.9, forced=False, emitted_at_s=2.5, detection_delay_s=0.5,
    ...                      sample_rate_hz=20.0, trigger_frame_number=1250, processing_latency_ms=0.3,
    ...                      wall_time_ns=1_700_000_000_123_456_789)
    >>> message = decode(encode_segment_event(event), SEGMENT_EVENT_TYPE)
    >>> message["rig"], message["sample_index"], message["header"]["stamp"], message["label"]
    ('rig1', 40, {'sec': 1700000000, 'nanosec': 123456789}, '')
    """
    return encode(SEGMENT_EVENT_TYPE, {
        "header": _header(event.wall_time_ns or 0), "rig": event.rig, "run_id": _count(event.run_id),
        "epoch": _count(event.epoch), "sequence": _count(event.sequence), "status": _STATUS_CODES[event.status],
        "sample_index": _count(event.sample_index), "time_s": event.time_s,
        "segment_start_index": _count(event.segment_start_index), "segment_start_s": event.segment_start_s,
        "segment_end_index": _count(event.segment_end_index), "segment_end_s": event.segment_end_s,
        "centre": event.centre, "posterior": event.posterior, "forced": event.forced,
        "emitted_at_s": event.emitted_at_s, "detection_delay_s": event.detection_delay_s,
        "sample_rate_hz": event.sample_rate_hz, "trigger_frame_number": min(event.trigger_frame_number, 2**32 - 1),
        "processing_latency_ms": event.processing_latency_ms, "label": event.label or "",
        "label_distance": _or_nan(event.label_distance), "runner_up": event.runner_up or "",
        "runner_up_distance": _or_nan(event.runner_up_distance),
    })


def encode_rig_status(metrics: Metrics) -> bytes:
    """``metrics`` summed up as a CDR ``vmci_msgs/msg/RigStatus``."""
    latency = metrics.latency_ms
    return encode(RIG_STATUS_TYPE, {
        "header": _header(max(metrics.wall_time_ns, 0)), "rig": metrics.rig, "run_id": _count(metrics.run_id),
        "epoch": _count(metrics.epoch), "sequence": _count(metrics.sequence), "interval_s": metrics.interval_s,
        "frames_in": _count(metrics.frames_in), "frames_accepted": _count(metrics.frames_accepted),
        "dropped": _count(metrics.dropped), "occluded_frames": _count(metrics.occluded_frames),
        "gaps": _count(metrics.gaps), "rejected": _count(sum(metrics.rejected.counts().values())),
        "queue_depth": _count(metrics.queue_depth), "queue_dropped": _count(metrics.queue_dropped),
        "events_published": _count(metrics.events_published), "latency_p50_ms": _or_nan(latency.p50),
        "latency_p99_ms": _or_nan(latency.p99), "latency_max_ms": _or_nan(latency.max),
        "alive_particles": _count(metrics.alive_particles), "state_bytes": _count(metrics.state_bytes),
        "live_rigs": _count(metrics.live_rigs),
    })
