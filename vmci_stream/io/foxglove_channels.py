"""Foxglove's well-known channels beside a recording's JSON ones, so a person opening the file sees the movement.

With the ``foxglove`` extra (``pip install 'vmci-stream[foxglove]'``, the
``foxglove-sdk`` package for the message schemas and their protobuf
encoding), :class:`FoxgloveChannels` adds per rig:

- ``vmci/<rig>/markers``: ``foxglove.SceneUpdate``, a sphere per visible marker
  (in metres, in the frame ``qualisys``), at most ``scene_rate_hz`` times a second;
- ``vmci/<rig>/transforms``: a ``foxglove.FrameTransform`` placing ``qualisys``
  in ``world`` (identity), so the 3D panel has its frame; again every second, for
  a live viewer that connects later;
- ``vmci/<rig>/hand_speed``: the hand marker's speed in mm/s over the last
  ``speed_window_s`` (JSON, for the plot panel);
- ``vmci/<rig>/log``: ``foxglove.Log``, one line per segment event, stream start and end.

Without the extra nothing changes: the recording keeps its JSON channels. The
module imports ``foxglove`` only when one is made, so the library (and the
serving path) never needs it.
"""

from __future__ import annotations

import math
from collections import deque
from typing import TYPE_CHECKING, Annotated, Any, Protocol

import msgspec
from msgspec import Meta

from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.wire.frames import MocapFrame
from vmci_stream.wire.keys import key_for
from vmci_stream.wire.messages import EndOfStream, Message, SegmentEvent, StreamStarted
from vmci_stream.wire.schemas import schema_bytes

if TYPE_CHECKING:
    from vmci_stream.wire.published import RecordedMessage

EXTRA_HINT = "the Foxglove channels need the foxglove extra: pip install 'vmci-stream[foxglove]'"
MOCAP_FRAME = "qualisys"
TRANSFORM_PERIOD_NS = 1_000_000_000
VIEW_SCHEMA_PREFIXES = ("foxglove.", "vmci.view.")
"""Schemas of channels for people to look at: a reader of vmci messages passes over them."""


class ViewSink(Protocol):
    """Where the channels go: an MCAP file (:class:`~vmci_stream.io.recording.writer.RecordingWriter`) or a live
    Foxglove WebSocket server (``vmci view``)."""

    def write_view(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                   message_encoding: str, data: bytes, log_time_ns: int) -> None: ...


class HandSpeed(Message, kw_only=True):
    """The hand marker's speed, for Foxglove's plot panel (not a wire message: recordings only)."""

    rig: str
    time_ns: Annotated[int, Meta(description="source timestamp of the frame")]
    speed_mm_s: Annotated[float, Meta(ge=0, description="distance the hand moved over the window, per second")]


def available() -> bool:
    """Whether the ``foxglove`` extra is installed."""
    try:
        import foxglove.messages  # noqa: F401
    except ImportError:
        return False
    return True


class _Speed:
    """Speed over a sliding window of one rig's hand positions: a plain finite difference, to look at."""

    def __init__(self, window_ns: int) -> None:
        self._window_ns = window_ns
        self._recent: deque[tuple[int, tuple[float, float, float]]] = deque()

    def push(self, time_ns: int, position: tuple[float, float, float]) -> float | None:
        if any(math.isnan(c) for c in position):
            self._recent.clear()  # across an occlusion there is no speed to show
            return None
        self._recent.append((time_ns, position))
        while self._recent[-1][0] - self._recent[0][0] > self._window_ns:
            self._recent.popleft()
        start_ns, start = self._recent[0]
        if time_ns == start_ns:
            return None
        return math.dist(start, position) / ((time_ns - start_ns) / 1e9)


class FoxgloveChannels:
    """Writes the well-known channels of every message given to :meth:`add` into ``writer`` (a :class:`ViewSink`).

    Raises ImportError (with :data:`EXTRA_HINT`) when the ``foxglove`` extra is missing.
    """

    def __init__(self, writer: ViewSink, *, hand_marker: str = HAND_MARKER, scene_rate_hz: float = 50.0,
                 speed_window_s: float = 0.05, speed_rate_hz: float | None = None) -> None:
        try:
            import foxglove.messages as messages
        except ImportError:
            raise ImportError(EXTRA_HINT) from None
        self._messages: Any = messages
        self._writer = writer
        self._hand_marker = hand_marker
        self._scene_period_ns = int(1e9 / scene_rate_hz)
        self._window_ns = int(speed_window_s * 1e9)
        self._speed_period_ns = 0 if speed_rate_hz is None else int(1e9 / speed_rate_hz)
        """0: the speed of every frame (a recording); a live viewer takes fewer, to keep up."""
        self._last_speed: dict[str, int] = {}
        self._last_scene: dict[str, int] = {}
        self._last_transform: dict[str, int] = {}
        self._speeds: dict[str, _Speed] = {}
        self.messages_written = 0

    def _put(self, topic: str, message: Any, log_time_ns: int) -> None:
        schema = type(message).get_schema()
        self._writer.write_view(topic, schema.name, schema.encoding, bytes(schema.data), "protobuf",
                                message.encode(), log_time_ns)
        self.messages_written += 1

    def _stamp(self, time_ns: int) -> Any:
        return self._messages.Timestamp(sec=time_ns // 1_000_000_000, nsec=time_ns % 1_000_000_000)

    def add(self, message: RecordedMessage, log_time_ns: int) -> None:
        if isinstance(message, MocapFrame):
            self._frame(message, log_time_ns)
        elif isinstance(message, (SegmentEvent, StreamStarted, EndOfStream)):
            self._log(message, log_time_ns)

    def _frame(self, frame: MocapFrame, log_time_ns: int) -> None:
        m = self._messages
        rig = frame.rig
        if log_time_ns - self._last_transform.get(rig, log_time_ns - TRANSFORM_PERIOD_NS) >= TRANSFORM_PERIOD_NS:
            self._last_transform[rig] = log_time_ns
            self._put(key_for(rig, "transforms"), m.FrameTransform(
                timestamp=self._stamp(log_time_ns), parent_frame_id="world", child_frame_id=MOCAP_FRAME,
                translation=m.Vector3(x=0.0, y=0.0, z=0.0), rotation=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                log_time_ns)
        self._last_scene.setdefault(rig, log_time_ns - self._scene_period_ns)
        if log_time_ns - self._last_scene[rig] >= self._scene_period_ns:
            self._last_scene[rig] = log_time_ns
            spheres = [m.SpherePrimitive(
                pose=m.Pose(position=m.Vector3(x=x / 1e3, y=y / 1e3, z=z / 1e3),
                            orientation=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                size=m.Vector3(x=0.02, y=0.02, z=0.02),
                color=m.Color(r=1.0, g=0.3, b=0.1, a=1.0) if name == self._hand_marker
                else m.Color(r=0.2, g=0.6, b=1.0, a=1.0))
                for name, (x, y, z) in frame.markers.items() if not math.isnan(x)]
            entity = m.SceneEntity(timestamp=self._stamp(log_time_ns), frame_id=MOCAP_FRAME, id=f"{rig}/markers",
                                   spheres=spheres)
            self._put(key_for(rig, "markers"), m.SceneUpdate(entities=[entity]), log_time_ns)
        hand = frame.markers.get(self._hand_marker)
        if hand is not None:
            speed = self._speeds.setdefault(rig, _Speed(self._window_ns)).push(frame.time_ns, hand)
            due = log_time_ns - self._last_speed.get(rig, log_time_ns - self._speed_period_ns) >= self._speed_period_ns
            if speed is not None and due:
                self._last_speed[rig] = log_time_ns
                data = msgspec.json.encode(HandSpeed(rig=rig, time_ns=frame.time_ns, speed_mm_s=speed))
                self._writer.write_view(key_for(rig, "hand_speed"), "vmci.view.hand_speed", "jsonschema",
                                        schema_bytes(HandSpeed), "json", data, log_time_ns)
                self.messages_written += 1

    def _log(self, message: SegmentEvent | StreamStarted | EndOfStream, log_time_ns: int) -> None:
        m = self._messages
        if isinstance(message, SegmentEvent):
            text = (f"{message.status} change point at {message.time_s:.2f} s (segment {message.segment_start_s:.2f}"
                    f"-{message.segment_end_s:.2f} s, centre {message.centre}, posterior {message.posterior:.2f}, "
                    f"decided {message.detection_delay_s:.2f} s later{', forced' if message.forced else ''})")
        elif isinstance(message, StreamStarted):
            text = f"stream started ({message.reason}) at frame {message.first_frame_number}"
        else:
            text = f"end of stream after {message.frames} frames{' (timed out)' if message.timed_out else ''}"
        level = m.LogLevel.Warning if isinstance(message, SegmentEvent) and message.forced else m.LogLevel.Info
        self._put(key_for(message.rig, "log"), m.Log(timestamp=self._stamp(log_time_ns), level=level, message=text,
                                                     name=f"vmci/{message.rig}"), log_time_ns)
