"""MCAP recordings: frames, labels, end-of-stream markers, segment events, metrics and reports.

Topics are the Zenoh keys the messages flow on (``vmci/<rig>/frames`` ...);
every channel is JSON with a ``jsonschema`` schema generated from the message
model in the form Foxglove's parser reads. A key carrying two kinds
(frames and their end-of-stream marker) gets one channel per kind.

The writer compresses chunk by chunk (zstd) and writes each finished chunk
straight to the operating system, so a crashed writer loses at most the chunk
it was filling. The reader walks the file front to back, so it reads a
truncated file up to the damage and says it did (``Recording.truncated``).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from datetime import datetime, timezone, tzinfo
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

import struct

import msgspec
import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.records import Channel, Schema
from mcap.writer import CompressionType, Writer

from vmci_stream.errors import FileFormatError, InputError
from vmci_stream.io.foxglove_channels import VIEW_SCHEMA_PREFIXES, FoxgloveChannels
from vmci_stream.io.labels import LabelSegment
from vmci_stream.io.qtm_tsv import QtmRecording
from vmci_stream.wire.frames import MocapFrame, decode_frames, encode_frame, frame_from_json, frame_to_json
from vmci_stream.wire.keys import key_for
from vmci_stream.wire.messages import (
    JSON_MESSAGES, EndOfStream, EvaluationReport, LabelSegmentModel, Labels, Metrics, SegmentEvent, StreamStarted,
    decode_message, encode_message,
)
from vmci_stream.wire.rejections import PayloadError
from vmci_stream.wire.schemas import MODELS, schema_bytes

RecordedMessage = MocapFrame | Labels | EndOfStream | StreamStarted | SegmentEvent | Metrics | EvaluationReport


def decode_published(key: str, payload: bytes) -> list[RecordedMessage]:
    """The messages of a payload published on ``key``: every frame of a frames payload, or one JSON message;
    :class:`PayloadError` names what is wrong with a bad one."""
    if key.endswith("/frames") and payload[:1] != b"{":
        return list(decode_frames(payload))
    return [decode_message(payload)]  # type: ignore[list-item]

DEFAULT_RECORDING = Path(__file__).resolve().parent / "recordings" / "default.mcap"
"""The embedded recording ``vmci demo`` replays, installed as package data (its recipe:
:mod:`vmci_stream.sim.default_recording`)."""
SCHEMA_PREFIX = "vmci."
DEFAULT_CHUNK_BYTES = 1 << 20
_KIND_OF_MODEL: dict[type[msgspec.Struct], str] = {**{model: kind for kind, model in JSON_MESSAGES.items()},
                                              MocapFrame: "frame"}
_DEFAULT_CHANNEL = {"frame": "frames", "end_of_stream": "frames", "labels": "labels", "stream_started": "segments",
                    "segment_event": "segments", "metrics": "metrics", "evaluation_report": "report"}


@dataclass(frozen=True, slots=True)
class Recorded:
    topic: str
    log_time_ns: int
    message: RecordedMessage


@dataclass
class Recording:
    """Every message of a file in file order (which is arrival order for a live recording)."""

    path: Path
    messages: list[Recorded]
    truncated: bool = False
    """True when the file ended early (a crashed writer): ``messages`` holds what came before the damage."""
    skipped: int = 0
    """Messages on channels without a vmci schema, or that failed to decode."""
    views: int = 0
    """Messages of channels for people to look at (Foxglove's well-known schemas, hand speed): not read."""
    problem: str | None = None

    def of_type(self, kind: type[RecordedMessage]) -> list[Recorded]:
        return [item for item in self.messages if isinstance(item.message, kind)]

    def frames(self, rig: str | None = None) -> list[MocapFrame]:
        return [item.message for item in self.messages
                if isinstance(item.message, MocapFrame) and (rig is None or item.message.rig == rig)]

    def labels(self) -> list[Labels]:
        return [item.message for item in self.messages if isinstance(item.message, Labels)]

    def rigs(self) -> list[str]:
        seen: dict[str, None] = {}
        for item in self.messages:
            seen.setdefault(item.message.rig, None)
        return list(seen)


class RecordingWriter:
    """Appends vmci messages to a new MCAP file; use as a context manager or call :meth:`close`."""

    def __init__(self, path: str | Path, chunk_bytes: int = DEFAULT_CHUNK_BYTES, profile: str = "vmci") -> None:
        self.path = Path(path)
        self._file = self.path.open("wb")
        # The writer never closes a chunk by itself: this class does, and flushes the file with it,
        # so a finished chunk reaches the OS at once and only the chunk in progress is at risk.
        # The data-section CRC too: damage outside the chunks (their indexes) is then reported, not passed over.
        self._writer = Writer(self._file, chunk_size=1 << 62, compression=CompressionType.ZSTD,
                              enable_data_crcs=True)
        self._chunk_bytes = chunk_bytes
        self._pending_bytes = 0
        self._writer.start(profile=profile, library="vmci-stream")
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._sequence = 0
        self.messages_written = 0
        self._closed = False

    def _channel(self, topic: str, kind: str) -> int:
        channel = self._channels.get((topic, kind))
        if channel is None:
            schema = self._schemas.get(kind)
            if schema is None:
                schema = self._writer.register_schema(SCHEMA_PREFIX + kind, "jsonschema", schema_bytes(MODELS[kind]))
                self._schemas[kind] = schema
            channel = self._writer.register_channel(topic, "json", schema, {"vmci_kind": kind})
            self._channels[(topic, kind)] = channel
        return channel

    def write(self, message: RecordedMessage, log_time_ns: int, topic: str | None = None) -> None:
        """Append ``message`` at ``log_time_ns`` (>= 0) on ``topic`` (default: its usual key)."""
        kind = _KIND_OF_MODEL[type(message)]
        topic = topic or key_for(message.rig, _DEFAULT_CHANNEL[kind])
        data = frame_to_json(message) if isinstance(message, MocapFrame) else encode_message(message)
        self._writer.add_message(self._channel(topic, kind), log_time=log_time_ns, data=data,
                                 publish_time=log_time_ns, sequence=self._sequence)
        self._sequence += 1
        self.messages_written += 1
        self._pending_bytes += len(data) + len(topic)
        if self._pending_bytes >= self._chunk_bytes:
            self.flush()

    def write_view(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                   message_encoding: str, data: bytes, log_time_ns: int) -> None:
        """Append a message of a channel for people to look at (Foxglove's well-known schemas, see
        :mod:`vmci_stream.io.foxglove_channels`); readers of vmci messages pass over these channels."""
        key = (topic, schema_name)
        channel = self._channels.get(key)
        if channel is None:
            schema = self._schemas.get(schema_name)
            if schema is None:
                schema = self._writer.register_schema(schema_name, schema_encoding, schema_data)
                self._schemas[schema_name] = schema
            channel = self._writer.register_channel(topic, message_encoding, schema)
            self._channels[key] = channel
        self._writer.add_message(channel, log_time=log_time_ns, data=data, publish_time=log_time_ns,
                                 sequence=self._sequence)
        self._sequence += 1
        self._pending_bytes += len(data) + len(topic)
        if self._pending_bytes >= self._chunk_bytes:
            self.flush()

    def flush(self) -> None:
        """End the chunk in progress and hand it to the OS: what is written survives a crash from now on."""
        self._writer.flush()
        self._pending_bytes = 0

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._writer.finish()
            self._file.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None) -> None:
        self.close()


def _decode(kind: str, data: bytes) -> RecordedMessage:
    if kind == "frame":
        return frame_from_json(data)
    model = JSON_MESSAGES[kind]
    try:
        return msgspec.json.decode(data, type=model)  # type: ignore[return-value]
    except msgspec.DecodeError as error:
        raise PayloadError("malformed", str(error)) from None


class _Capped:
    """A file whose reads never ask for more than it has left: a damaged length field in a record must read
    short (and fail to parse), not allocate gigabytes or overflow."""

    def __init__(self, stream: BinaryIO, size: int) -> None:
        self._stream = stream
        self._left = size

    def read(self, size: int = -1) -> bytes:
        data = self._stream.read(self._left if size < 0 or size > self._left else size)
        self._left -= len(data)
        return data


def _kind_of(schema: Schema | None, channel: Channel) -> str | None:
    """The vmci message kind a channel carries, or None for a channel of another program."""
    if schema is None or not schema.name.startswith(SCHEMA_PREFIX) or channel.message_encoding != "json":
        return None
    kind = schema.name.removeprefix(SCHEMA_PREFIX)
    return kind if kind in MODELS else None


def read_recording(path: str | Path, topics: Iterable[str] | None = None) -> Recording:
    """Every vmci message of an MCAP file, recovering a truncated or damaged one up to the damage.

    The file is read front to back by ``mcap``'s ``NonSeekingReader`` with every CRC checked, so a damaged
    byte ends the readable part (a chunk fails as a unit) instead of changing a message. A file that is not
    MCAP, or whose damage comes before its first message, is a :class:`FileFormatError`: a recording that
    yields nothing is not a recording.
    """
    path = Path(path)
    recording = Recording(path, [])
    try:
        stream = path.open("rb")
        size = path.stat().st_size
    except OSError as error:
        raise FileFormatError(path, f"cannot read: {error}") from None
    with stream:
        # The size caps every length field: a damaged one reads short and fails, never allocates gigabytes.
        reader = NonSeekingReader(_Capped(stream, size), validate_crcs=True,  # type: ignore[arg-type]
                                  record_size_limit=size)
        kinds: dict[int, str | None] = {}
        try:
            for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=False):
                if channel.id not in kinds:
                    kinds[channel.id] = _kind_of(schema, channel)
                kind = kinds[channel.id]
                if kind is None and schema is not None and schema.name.startswith(VIEW_SCHEMA_PREFIXES):
                    recording.views += 1
                    continue
                if kind is None:
                    recording.skipped += 1
                    continue
                try:
                    recording.messages.append(Recorded(channel.topic, message.log_time, _decode(kind, message.data)))
                except PayloadError:
                    recording.skipped += 1
        except (McapError, struct.error, ValueError, IndexError, KeyError, OverflowError, zstandard.ZstdError) as error:
            if not recording.messages and _not_mcap(path):
                raise FileFormatError(path, "not an MCAP file") from None
            recording.truncated, recording.problem = True, f"{type(error).__name__}: {error}"
    if recording.truncated and not recording.messages and not recording.skipped:
        raise FileFormatError(path, f"no message is readable, the file is damaged before its first one "
                                    f"({recording.problem}); `mcap recover` may save what is left")
    return recording


def _not_mcap(path: Path) -> bool:
    with path.open("rb") as stream:
        return stream.read(8) != b"\x89MCAP0\r\n"


def _epoch_ns(moment: datetime) -> int:
    """Nanoseconds since the epoch, exactly (a float timestamp would round at the microsecond)."""
    since = moment - datetime(1970, 1, 1, tzinfo=timezone.utc)
    return (since.days * 86_400 + since.seconds) * 1_000_000_000 + since.microseconds * 1000


def demonstration_frames(recording: QtmRecording, rig: str, markers: Iterable[str] | None = None) -> Iterator[MocapFrame]:
    """The frames of a QTM recording as wire messages (times in integer ns, NaN kept for occlusions)."""
    names = list(recording.markers) if markers is None else list(markers)
    trajectories = [recording.marker(name) for name in names]
    time_ns = np.round(recording.time_s * 1e9).astype(np.int64)
    for i in range(len(time_ns)):
        yield MocapFrame(
            rig=rig, frame_number=int(recording.frame_numbers[i]), time_ns=int(time_ns[i]), rate_hz=recording.rate_hz,
            markers={name: tuple(trajectory[i].tolist()) for name, trajectory in zip(names, trajectories)},
        )


def write_demonstration(
    path: str | Path,
    recording: QtmRecording,
    labels: list[LabelSegment] | None,
    *,
    rig: str,
    demo: str,
    markers: Iterable[str] | None = None,
    chunk_bytes: int = DEFAULT_CHUNK_BYTES,
    time_zone: tzinfo = timezone.utc,
    foxglove_channels: bool = False,
) -> int:
    """Write one demonstration as an MCAP recording: its labels, its frames, an end-of-stream marker.

    The messages' log times are wall-clock: the measurement's start (``TIME_STAMP``, read in ``time_zone``,
    the zone of the PC that ran QTM) plus each frame's time, so Foxglove's timeline shows when it was
    recorded; without a ``TIME_STAMP`` they count from the epoch. The frames' own ``time_ns`` stay the
    recording's times. ``foxglove_channels`` adds Foxglove's well-known channels (the ``foxglove`` extra,
    :mod:`vmci_stream.io.foxglove_channels`). Returns the number of frames written.
    """
    start = recording.measurement_start
    start_ns = 0 if start is None else _epoch_ns(start.replace(tzinfo=time_zone))
    first_ns = start_ns + int(round(recording.time_s[0] * 1e9))
    if first_ns < 0:
        raise InputError(f"{demo}: MCAP log times cannot be negative, the first frame is at {first_ns / 1e9} s "
                         f"after the epoch")
    count, last_ns = 0, first_ns
    with RecordingWriter(path, chunk_bytes=chunk_bytes) as writer:
        view = FoxgloveChannels(writer) if foxglove_channels else None
        if labels is not None:
            writer.write(Labels(rig=rig, demo=demo, rate_hz=recording.rate_hz,
                                first_frame=int(recording.frame_numbers[0]),
                                segments=[LabelSegmentModel(start_frame=s.start_frame, end_frame=s.end_frame,
                                                            label=s.label) for s in labels]), first_ns)
        for frame in demonstration_frames(recording, rig, markers):
            writer.write(frame, start_ns + frame.time_ns)
            if view is not None:
                view.add(frame, start_ns + frame.time_ns)
            count, last_ns = count + 1, start_ns + frame.time_ns
        writer.write(EndOfStream(rig=rig, demo=demo, frames=count), last_ns)
    return count


@dataclass(frozen=True)
class ReplayItem:
    offset_s: float
    """When to publish, seconds after the first item at the recorded pace (from the MCAP log times)."""
    rig: str
    payload: bytes
    """What goes on ``vmci/<rig>/frames``: a ``VMF1`` frame or a JSON end-of-stream marker."""
    is_frame: bool


@dataclass(frozen=True)
class ReplayPlan:
    labels: list[Labels]
    items: list[ReplayItem]
    frames: int
    rigs: list[str]
    frame_number_holes: int = 0
    """Frames the recording itself lacks (holes in each stream's frame numbers, e.g. frames QTM lost): a
    segmenter counts them as dropped too."""


def replay_plan(recording: Recording, rig: str | None = None, frame_limit: int | None = None) -> ReplayPlan:
    """What a replayer publishes, pre-encoded so that publishing costs no decoding.

    ``rig`` renames the rig of a single-rig recording; ``frame_limit`` stops
    after that many frames. Every rig's stream ends with an end-of-stream
    marker, recorded or added.
    """
    frame_rigs = list(dict.fromkeys(item.message.rig for item in recording.of_type(MocapFrame)))
    if rig is not None and len(frame_rigs) > 1:
        raise InputError(f"{recording.path}: --rig renames a single rig, the recording has {frame_rigs}")
    rename = {name: rig for name in frame_rigs} if rig is not None else {}
    labels = [msgspec.structs.replace(label, rig=rename.get(label.rig, label.rig)) for label in recording.labels()]
    demo_of = {label.rig: label.demo for label in labels}
    items: list[ReplayItem] = []
    start_ns: int | None = None
    since_end: dict[str, int] = {}
    last_number: dict[str, int] = {}
    frames = holes = 0
    for recorded in recording.messages:
        message = recorded.message
        if not isinstance(message, (MocapFrame, EndOfStream)) or not recorded.topic.endswith("/frames"):
            continue
        if isinstance(message, MocapFrame) and frame_limit is not None and frames >= frame_limit:
            break
        start_ns = recorded.log_time_ns if start_ns is None else start_ns
        name = rename.get(message.rig, message.rig)
        offset = max((recorded.log_time_ns - start_ns) / 1e9, items[-1].offset_s if items else 0.0)
        if isinstance(message, MocapFrame):
            frame = message if name == message.rig else msgspec.structs.replace(message, rig=name)
            items.append(ReplayItem(offset, name, encode_frame(frame), True))
            since_end[name] = since_end.get(name, 0) + 1
            frames += 1
            previous = last_number.get(name)
            if previous is not None and message.frame_number > previous + 1:
                holes += message.frame_number - previous - 1
            last_number[name] = message.frame_number
        else:
            last_number.pop(name, None)
            end = EndOfStream(rig=name, demo=message.demo, frames=since_end.pop(name, 0))
            items.append(ReplayItem(offset, name, encode_message(end), False))
    for name, count in since_end.items():
        end = EndOfStream(rig=name, demo=demo_of.get(name), frames=count)
        items.append(ReplayItem(items[-1].offset_s, name, encode_message(end), False))
    return ReplayPlan(labels, items, frames, list(dict.fromkeys(item.rig for item in items)), holes)
