"""Foxglove's well-known channels beside a recording's JSON ones, so a person opening the file sees the movement.

With the ``foxglove`` extra (``pip install 'vmci-stream[foxglove]'``, the
``foxglove-sdk`` package for the message schemas and their protobuf
encoding), :class:`FoxgloveChannels` adds per rig (on ``vmci/<rig>/<name>`` in
a recording; ``vmci view`` names its topics otherwise):

- ``markers``: ``foxglove.SceneUpdate``, a sphere per visible marker (in
  metres, in the frame ``qualisys``), at most ``scene_rate_hz`` times a second;
- ``transforms``: a ``foxglove.FrameTransform`` placing ``qualisys`` in
  ``world`` (identity), so the 3D panel has its frame; again every second, for
  a live viewer that connects later;
- ``hand_speed``: the hand marker's speed in mm/s over the last
  ``speed_window_s`` (JSON, for the plot panel);
- ``log``: ``foxglove.Log``, one line per segment event, per stream start and
  per stream end (the segmenter's end of stream, after the stream's last event;
  the source's only for a rig that no segmenter serves).

A rig's state (its hand's speed window, when it last showed each channel)
starts afresh with each new stream: a ``stream_started``, an event of another
segmenter run or epoch, an end of stream, or a frame no later than the one
before (the source started again). At most ``max_rigs`` rigs are remembered:
rig names come from the network, and a new one beyond them makes the rig
silent longest forgotten (it starts afresh if it comes back).

Without the extra nothing changes: the recording keeps its JSON channels. The
module imports ``foxglove`` only when one is made, so the library (and the
serving path) never needs it.
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Annotated, Any, NamedTuple, Protocol

import msgspec
from msgspec import Meta

from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.wire.frames import MocapFrame
from vmci_stream.wire.keys import key_for
from vmci_stream.wire.messages import EndOfStream, Message, SegmentEvent, StartReason, StreamStarted
from vmci_stream.wire.schemas import schema_bytes

if TYPE_CHECKING:
    from vmci_stream.wire.published import RecordedMessage

EXTRA_HINT = "the Foxglove channels need the foxglove extra: pip install 'vmci-stream[foxglove]'"
MOCAP_FRAME = "qualisys"
TRANSFORM_PERIOD_NS = 1_000_000_000
VIEW_SCHEMA_PREFIXES = ("foxglove.", "vmci.view.")
"""Schemas of channels for people to look at: a reader of vmci messages passes over them."""
MAX_RIGS = 256
"""Rigs whose state is kept at most (as many as ``vmci serve`` takes on by default)."""
MAX_SPEED_WINDOW_FRAMES = 1024
"""Hand positions a speed window holds at most, whatever the frames' times (50 ms at 20 kHz)."""
START_WORDS: dict[StartReason, str] = {
    "service_started": "stream started",
    "end_of_stream": "stream restarted after its end of stream",
    "idle_timeout": "stream restarted after its frames had stopped (idle timeout)",
    "segmenter_failed": "stream restarted: segmenter failed",
    "clock_changed": "stream restarted: the source's clock changed",
}
"""How a log line says why a stream started, for each reason the segmenter gives."""


class ViewSink(Protocol):
    """Where the channels go: an MCAP file (:class:`~vmci_stream.io.recording.writer.RecordingWriter`) or a live
    Foxglove WebSocket server (``vmci view``)."""

    def write_view(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                   message_encoding: str, data: bytes, log_time_ns: int) -> None: ...


class ChannelSpec(NamedTuple):
    """One of the channels :class:`FoxgloveChannels` writes: the last part of its topic, and its schema."""

    name: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str


class HandSpeed(Message, frozen=True, kw_only=True):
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


def _messages() -> Any:
    try:
        import foxglove.messages as messages
    except ImportError:
        raise ImportError(EXTRA_HINT) from None
    return messages


def channel_specs() -> list[ChannelSpec]:
    """Every channel :class:`FoxgloveChannels` writes (ImportError with :data:`EXTRA_HINT` without the extra)."""
    m = _messages()
    protobuf = [ChannelSpec(name, schema.name, schema.encoding, bytes(schema.data), "protobuf")
                for name, kind in (("markers", m.SceneUpdate), ("transforms", m.FrameTransform), ("log", m.Log))
                for schema in [kind.get_schema()]]
    return [*protobuf, ChannelSpec("hand_speed", "vmci.view.hand_speed", "jsonschema", schema_bytes(HandSpeed), "json")]


class _Speed:
    """Speed over a sliding window of one rig's hand positions: a plain finite difference, to look at."""

    def __init__(self, window_ns: int) -> None:
        self._window_ns = window_ns
        self._recent: deque[tuple[int, tuple[float, float, float]]] = deque(maxlen=MAX_SPEED_WINDOW_FRAMES)

    def push(self, time_ns: int, position: tuple[float, float, float]) -> float | None:
        """The speed up to ``position`` at ``time_ns``, which must be later than every time pushed before (a
        speed from an earlier position is negative: the caller starts a new window at a new stream)."""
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


class _Stream:
    """What a rig shows of its current stream: made afresh at every new stream."""

    def __init__(self, window_ns: int) -> None:
        self.speed = _Speed(window_ns)
        self.last_time_ns: int | None = None
        """Source time of the stream's latest frame."""
        self.shown_ns: dict[str, int] = {}
        """Channel name -> log time of what it showed last (the scene, the speed, the transform)."""

    def due(self, name: str, log_time_ns: int, period_ns: int) -> bool:
        """Whether ``name`` shows again at ``log_time_ns`` (at most once per ``period_ns``); if so, it is counted."""
        last = self.shown_ns.get(name)
        if last is not None and log_time_ns - last < period_ns:
            return False
        self.shown_ns[name] = log_time_ns
        return True


class _Rig:
    """One rig's state: its current stream, and whether a segmenter serves it."""

    def __init__(self, window_ns: int) -> None:
        self.stream = _Stream(window_ns)
        self.segmenter_stream: tuple[int, int] | None = None
        """(run_id, epoch) of the segmenter's latest stream, from its messages; None while none came."""
        self.source_ended = False
        """The source ended its stream and sent no frame since."""
        self.last_log_ns = -1
        """Log time of the rig's latest frame (a new stream's first frames can arrive before its stream_started)."""


class FoxgloveChannels:
    """Writes the well-known channels of every message given to :meth:`add` into ``writer`` (a :class:`ViewSink`),
    on the topics ``topic(rig, name)`` (default ``vmci/<rig>/<name>``, the recordings' topics).

    ``scene_rate_hz`` and ``speed_rate_hz`` None: the scene and the speed of every frame.
    Raises ImportError (with :data:`EXTRA_HINT`) when the ``foxglove`` extra is missing.
    """

    def __init__(self, writer: ViewSink, *, topic: Callable[[str, str], str] = key_for, hand_marker: str = HAND_MARKER,
                 scene_rate_hz: float | None = 50.0, speed_window_s: float = 0.05, speed_rate_hz: float | None = None,
                 max_rigs: int = MAX_RIGS) -> None:
        self._messages: Any = _messages()
        self._specs = {spec.name: spec for spec in channel_specs()}
        self._writer = writer
        self._topic = topic
        self._hand_marker = hand_marker
        self._scene_period_ns = 0 if scene_rate_hz is None else int(1e9 / scene_rate_hz)
        self._window_ns = int(speed_window_s * 1e9)
        self._speed_period_ns = 0 if speed_rate_hz is None else int(1e9 / speed_rate_hz)
        self._max_rigs = max_rigs
        self._rigs: OrderedDict[str, _Rig] = OrderedDict()
        """Least recently heard from first."""

    def _rig(self, name: str) -> _Rig:
        rig = self._rigs.get(name)
        if rig is None:
            if len(self._rigs) >= self._max_rigs:
                self._rigs.popitem(last=False)
            rig = self._rigs[name] = _Rig(self._window_ns)
        else:
            self._rigs.move_to_end(name)
        return rig

    @property
    def rigs(self) -> list[str]:
        """The rigs whose state is kept, least recently heard from first."""
        return list(self._rigs)

    def forget(self, rig: str) -> None:
        """Drop ``rig``'s state (a viewer's rig fell silent): if it comes back, it starts afresh."""
        self._rigs.pop(rig, None)

    def _write(self, rig: str, name: str, data: bytes, log_time_ns: int) -> None:
        spec = self._specs[name]
        self._writer.write_view(self._topic(rig, name), spec.schema_name, spec.schema_encoding, spec.schema_data,
                                spec.message_encoding, data, log_time_ns)

    def _stamp(self, time_ns: int) -> Any:
        return self._messages.Timestamp(sec=time_ns // 1_000_000_000, nsec=time_ns % 1_000_000_000)

    def add(self, message: RecordedMessage, log_time_ns: int) -> None:
        if isinstance(message, MocapFrame):
            self._frame(self._rig(message.rig), message, log_time_ns)
        elif isinstance(message, SegmentEvent):
            self._event(self._rig(message.rig), message, log_time_ns)
        elif isinstance(message, StreamStarted):
            rig = self._rig(message.rig)
            rig.segmenter_stream, rig.stream = (message.run_id, message.epoch), _Stream(self._window_ns)
            self._log(message.rig, f"{START_WORDS[message.reason]} at frame {message.first_frame_number}",
                      self._messages.LogLevel.Info, log_time_ns)
        elif isinstance(message, EndOfStream):
            self._end(self._rig(message.rig), message, log_time_ns)

    def _frame(self, rig: _Rig, frame: MocapFrame, log_time_ns: int) -> None:
        m = self._messages
        if rig.source_ended or (rig.stream.last_time_ns is not None and frame.time_ns <= rig.stream.last_time_ns):
            rig.source_ended, rig.stream = False, _Stream(self._window_ns)
        stream = rig.stream
        # Payloads of a live source arrive with jitter: a frame never shows before the one it follows.
        log_time_ns = max(log_time_ns, rig.last_log_ns + 1)
        stream.last_time_ns, rig.last_log_ns = frame.time_ns, log_time_ns
        if stream.due("transforms", log_time_ns, TRANSFORM_PERIOD_NS):
            self._write(frame.rig, "transforms", m.FrameTransform(
                timestamp=self._stamp(log_time_ns), parent_frame_id="world", child_frame_id=MOCAP_FRAME,
                translation=m.Vector3(x=0.0, y=0.0, z=0.0),
                rotation=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)).encode(), log_time_ns)
        if stream.due("markers", log_time_ns, self._scene_period_ns):
            spheres = [m.SpherePrimitive(
                pose=m.Pose(position=m.Vector3(x=x / 1e3, y=y / 1e3, z=z / 1e3),
                            orientation=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                size=m.Vector3(x=0.02, y=0.02, z=0.02),
                color=m.Color(r=1.0, g=0.3, b=0.1, a=1.0) if name == self._hand_marker
                else m.Color(r=0.2, g=0.6, b=1.0, a=1.0))
                for name, (x, y, z) in frame.markers.items() if not math.isnan(x)]
            entity = m.SceneEntity(timestamp=self._stamp(log_time_ns), frame_id=MOCAP_FRAME,
                                   id=f"{frame.rig}/markers", spheres=spheres)
            self._write(frame.rig, "markers", m.SceneUpdate(entities=[entity]).encode(), log_time_ns)
        hand = frame.markers.get(self._hand_marker)
        if hand is not None:
            speed = stream.speed.push(frame.time_ns, hand)
            if speed is not None and stream.due("hand_speed", log_time_ns, self._speed_period_ns):
                self._write(frame.rig, "hand_speed", msgspec.json.encode(
                    HandSpeed(rig=frame.rig, time_ns=frame.time_ns, speed_mm_s=speed)), log_time_ns)

    def _event(self, rig: _Rig, event: SegmentEvent, log_time_ns: int) -> None:
        if rig.segmenter_stream != (event.run_id, event.epoch):
            if rig.segmenter_stream is not None:  # a new stream whose stream_started did not come
                rig.stream = _Stream(self._window_ns)
            rig.segmenter_stream = (event.run_id, event.epoch)
        text = (f"{event.status} change point at {event.time_s:.2f} s (segment {event.segment_start_s:.2f}"
                f"-{event.segment_end_s:.2f} s, centre {event.centre}, posterior {event.posterior:.2f}, "
                f"decided {event.detection_delay_s:.2f} s later{', forced' if event.forced else ''})")
        level = self._messages.LogLevel.Warning if event.forced else self._messages.LogLevel.Info
        self._log(event.rig, text, level, log_time_ns)

    def _end(self, rig: _Rig, end: EndOfStream, log_time_ns: int) -> None:
        rig.stream = _Stream(self._window_ns)
        if end.run_id == 0:  # the source's, on its frames key: its next frame starts a stream
            rig.source_ended = True
            if rig.segmenter_stream is not None:
                # The segmenter ends the stream too, after its last event (which can come well after the source's
                # end): that is the stream's end line.
                return
        else:
            rig.segmenter_stream = (end.run_id, end.epoch)
        self._log(end.rig, f"end of stream after {end.frames} frames{' (timed out)' if end.timed_out else ''}",
                  self._messages.LogLevel.Info, log_time_ns)

    def _log(self, rig: str, text: str, level: Any, log_time_ns: int) -> None:
        self._write(rig, "log", self._messages.Log(timestamp=self._stamp(log_time_ns), level=level, message=text,
                                                   name=f"vmci/{rig}").encode(), log_time_ns)
