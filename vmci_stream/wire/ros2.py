"""Segment events for ROS 2: ``std_msgs/msg/String`` holding the event's JSON, CDR-encoded, on a key that
``zenoh-bridge-ros2dds`` maps to a ROS 2 topic.

The bridge maps a ROS topic ``/x`` to the Zenoh key ``x`` with CDR payloads,
so the ROS topic cannot be our JSON key ``vmci/<rig>/segments``. Every rig's
events go to one topic, :data:`ROS2_TOPIC` (the rig is in the JSON): a rig
name need not be a valid ROS name. The event carries ``wall_time_ns`` (ns since
the epoch at publication) beside its stream times, so a controller can align
it with its own clock.

A CDR ``std_msgs/msg/String``, little-endian::

    offset  size  field
    0       4     encapsulation header 00 01 00 00 (CDR, little-endian)
    4       4     u32 length of the string in bytes, its terminating NUL included
    8       n     UTF-8 text, then one NUL byte
"""

from __future__ import annotations

import struct

ROS2_TOPIC = "/vmci_segment_events"
ROS2_TYPE = "std_msgs/msg/String"
ROS2_KEY = ROS2_TOPIC.removeprefix("/")
"""The Zenoh key ``zenoh-bridge-ros2dds`` maps :data:`ROS2_TOPIC` to (its default: the topic without its slash)."""
CDR_ENCODING = "application/cdr"
_CDR_LITTLE_ENDIAN = b"\x00\x01\x00\x00"


def encode_string_message(text: str) -> bytes:
    """``text`` as a CDR-encoded ``std_msgs/msg/String``.

    Examples
    --------
    >>> encode_string_message("hi")
    b'\\x00\\x01\\x00\\x00\\x03\\x00\\x00\\x00hi\\x00'
    """
    data = text.encode() + b"\0"
    return _CDR_LITTLE_ENDIAN + struct.pack("<I", len(data)) + data
