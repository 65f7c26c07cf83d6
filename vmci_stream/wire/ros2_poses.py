"""Poses from ROS 2 (what mocap4r2, vrpn_mocap and vendors' drivers publish) as one rig's ``VMF1`` frames.

``vmci ros2-source`` reads one topic of ``geometry_msgs/msg/PoseStamped``,
``geometry_msgs/msg/TransformStamped`` or ``tf2_msgs/msg/TFMessage`` (the
transforms of one child frame) and publishes each pose's position as the one
marker of a rig's frames:

* time: the header's stamp (ns since the epoch, or of the publisher's clock);
* frame number: the stream's first stamp counts 0, and every later pose its
  time since then times the rate, rounded: poses that a driver dropped leave a
  hole the segmenter bridges, as it does for lost frames;
* position: metres (REP-103) times ``scale`` (1000: millimetres, as the
  segmenter takes); a pose with a NaN coordinate is an occluded marker.

What cannot be a frame is refused and counted by kind in
:attr:`PoseFrames.refused` (:data:`REFUSAL_KINDS`), never raised: bytes that
are not CDR of the topic's type, an unstamped pose, one whose stamp does not
reach a later frame number than the previous one's, an infinite coordinate.

Examples
--------
>>> from vmci_stream.wire.frames import decode_frames
>>> from vmci_stream.wire.ros2_cdr import encode
>>> def pose(ns, x):
...     return encode(POSE_STAMPED, {"header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": "w"},
...                                  "pose": {"position": {"x": x, "y": 0.0, "z": 0.5},
...                                           "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}})
>>> frames = PoseFrames("rig1", "Hand top", 100.0)
>>> [decode_frames(f)[0].frame_number for p in (pose(10**9, 0.1), pose(10**9 + 20_000_000, 0.2))
...  for f in frames.frames(p, POSE_STAMPED)]
[0, 2]
>>> frames.frames(b"junk", POSE_STAMPED), dict(frames.refused), frames.lost
([], {'bad_cdr': 1}, 1)
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any, NamedTuple

from vmci_stream.wire.frames import encode_frame_values
from vmci_stream.wire.ros2_cdr import CdrError, decode

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
POSE_TYPES = (POSE_STAMPED, TRANSFORM_STAMPED, TF_MESSAGE)
"""The ROS 2 types a rig's frames are made from."""

REFUSAL_KINDS: dict[str, str] = {
    "bad_cdr": "not a CDR message of the topic's type (truncated, a count beyond its bytes, a string that is not UTF-8)",
    "unstamped": "a header stamp of 0: a pose without a time cannot be placed in the stream",
    "not_after_previous": "a stamp that does not reach a later frame number than the previous pose's",
    "non_finite": "an infinite coordinate (NaN is an occluded marker)",
}
"""Why a pose is not made a frame."""

MAX_FRAME_NUMBER = 2**32 - 1
MAX_POSE_MESSAGE_BYTES = 256 << 10
"""The largest message poses are read from: a ``TFMessage`` of some 2000 transforms with short frame names; what
a larger one announces would cost tens of milliseconds to decode, each."""


class Pose(NamedTuple):
    time_ns: int
    child_frame_id: str
    """The transform's child frame; empty for a ``PoseStamped``."""
    position: tuple[float, float, float]
    """Metres."""


def _stamp_ns(header: dict[str, Any]) -> int:
    stamp = header["stamp"]
    return int(stamp["sec"]) * 1_000_000_000 + int(stamp["nanosec"])


def _translation(vector: dict[str, Any]) -> tuple[float, float, float]:
    return (vector["x"], vector["y"], vector["z"])


def poses_of(payload: bytes, type_name: str) -> list[Pose]:
    """The poses of one CDR message of a type of :data:`POSE_TYPES`; :class:`~vmci_stream.wire.ros2_cdr.CdrError`
    when it is not one.

    Examples
    --------
    >>> from vmci_stream.wire.ros2_cdr import encode
    >>> poses_of(encode(TF_MESSAGE, {"transforms": []}), TF_MESSAGE)
    []
    """
    message = decode(payload, type_name, MAX_POSE_MESSAGE_BYTES)
    if type_name == POSE_STAMPED:
        return [Pose(_stamp_ns(message["header"]), "", _translation(message["pose"]["position"]))]
    transforms = [message] if type_name == TRANSFORM_STAMPED else message["transforms"]
    return [Pose(_stamp_ns(t["header"]), t["child_frame_id"], _translation(t["transform"]["translation"]))
            for t in transforms]


class PoseFrames:
    """One rig's stream of poses as ``VMF1`` frames of one marker (see the module's description).

    ``child_frame`` selects the transforms of that child frame (a leading ``/`` ignored); None takes every
    pose, which suits a ``PoseStamped`` or ``TransformStamped`` topic of one body.
    """

    def __init__(self, rig: str, marker: str, rate_hz: float, child_frame: str | None = None,
                 scale: float = 1000.0) -> None:
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 100_000):
            raise ValueError(f"rate_hz must be a positive number up to 100000, got {rate_hz}")
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a positive number, got {scale}")
        encode_frame_values(rig, 0, 0, rate_hz, (marker,), [0.0, 0.0, 0.0])  # a rig or marker a frame cannot carry
        self.rig, self.marker, self.rate_hz, self.scale = rig, marker, rate_hz, scale
        self.child_frame = child_frame.lstrip("/") if child_frame is not None else None
        self.refused: Counter[str] = Counter()
        self.lost = 0
        """Frame numbers skipped between consecutive poses (the driver's drops, or poses lost on the way)."""
        self.gaps = 0
        self._first_ns: int | None = None
        self._last_number = -1

    @property
    def frame_number(self) -> int | None:
        """The last frame's number; None before the stream's first."""
        return self._last_number if self._last_number >= 0 else None

    def restart(self) -> None:
        """The next pose starts a new stream: frame 0 again."""
        self._first_ns = None
        self._last_number = -1

    def frames(self, payload: bytes, type_name: str) -> list[bytes]:
        """The frames of one CDR message of ``type_name`` (none when it holds no pose of the rig's body)."""
        try:
            poses = poses_of(payload, type_name)
        except CdrError:
            self.refused["bad_cdr"] += 1
            return []
        out = []
        for pose in poses:
            if self.child_frame is not None and pose.child_frame_id.lstrip("/") != self.child_frame:
                continue
            frame = self._frame(pose)
            if frame is not None:
                out.append(frame)
        return out

    def _frame(self, pose: Pose) -> bytes | None:
        if pose.time_ns == 0:
            self.refused["unstamped"] += 1
            return None
        if any(math.isinf(value) for value in pose.position):
            self.refused["non_finite"] += 1
            return None
        if self._first_ns is None:
            self._first_ns = pose.time_ns
        number = round((pose.time_ns - self._first_ns) * 1e-9 * self.rate_hz)
        if number > MAX_FRAME_NUMBER:  # 99 days at 500 Hz: the numbering starts again, with a new stream
            self._first_ns, number, self._last_number = pose.time_ns, 0, -1
        if number <= self._last_number:
            self.refused["not_after_previous"] += 1
            return None
        if self._last_number >= 0 and number > self._last_number + 1:
            self.gaps += 1
            self.lost += number - self._last_number - 1
        self._last_number = number
        position = ([math.nan] * 3 if any(math.isnan(value) for value in pose.position)
                    else [value * self.scale for value in pose.position])
        return encode_frame_values(self.rig, number, pose.time_ns, self.rate_hz, (self.marker,), position)
