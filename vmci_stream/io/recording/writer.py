"""Writing MCAP recordings: vmci messages chunk by chunk, split into parts if asked, and QTM demonstrations as
recordings.

Why split: the MCAP writer keeps the file's summary in memory until the file is closed, since it goes at the
file's end (a chunk index for every chunk, the channels, and the statistics). A recorder attached all day ends a chunk at least every flush interval, so one file's summary
grows without end; :class:`SplitRecordingWriter` closes the part once it holds ``split_bytes`` of messages or
spans ``split_seconds`` of log time, which bounds what it keeps to one part's summary: at most
``split_bytes / chunk_bytes`` chunks ended by size and one per flush in ``split_seconds``.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Iterator
from datetime import datetime, timezone, tzinfo
from pathlib import Path
from types import TracebackType

import numpy as np
from mcap.writer import CompressionType, Writer

from vmci_stream.errors import InputError
from vmci_stream.io.foxglove_channels import FoxgloveChannels
from vmci_stream.io.labels import LabelSegment
from vmci_stream.io.qtm_tsv import HAND_MARKER, QtmRecording
from vmci_stream.io.recording import REPEATED, SCHEMA_PREFIX, part_path
from vmci_stream.wire.frames import MocapFrame, frame_to_json
from vmci_stream.wire.keys import key_for
from vmci_stream.wire.messages import EndOfStream, Labels, LabelSegmentModel, encode_message
from vmci_stream.wire.published import KIND_OF_MODEL, USUAL_CHANNEL, RecordedMessage
from vmci_stream.wire.schemas import MODELS, schema_bytes

DEFAULT_CHUNK_BYTES = 1 << 20
MAX_CARRIED_LABELS = 256
"""Rigs whose latest labels a split recording carries into its next part at most (as many rigs as ``vmci serve``
segments by default): rig names come from the network, the oldest is forgotten."""


@functools.cache
def _schema_data(kind: str) -> bytes:
    """The schema of a kind, generated once a process (a split recording registers it again in every part)."""
    return schema_bytes(MODELS[kind])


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
        self._channels: dict[tuple[str, str, bool], int] = {}
        self._sequence = 0
        self.messages_written = 0
        """vmci messages written, not counting repeated ones or those of the channels for people to look at."""
        self.message_bytes = 0
        """Bytes of every message written (and its topic), before compression: what the chunks are cut by."""
        self._closed = False

    @property
    def paths(self) -> list[Path]:
        """The files written: this one (as :attr:`SplitRecordingWriter.paths` names its parts)."""
        return [self.path]

    def _channel(self, topic: str, kind: str, repeated: bool) -> int:
        channel = self._channels.get((topic, kind, repeated))
        if channel is None:
            schema = self._schemas.get(kind)
            if schema is None:
                schema = self._writer.register_schema(SCHEMA_PREFIX + kind, "jsonschema", _schema_data(kind))
                self._schemas[kind] = schema
            metadata = {"vmci_kind": kind, **({REPEATED: "true"} if repeated else {})}
            channel = self._writer.register_channel(topic, "json", schema, metadata)
            self._channels[(topic, kind, repeated)] = channel
        return channel

    def write(self, message: RecordedMessage, log_time_ns: int, topic: str | None = None, *,
              repeated: bool = False) -> None:
        """Append ``message`` at ``log_time_ns`` (>= 0) on ``topic`` (default: its usual key); ``repeated``
        writes it on a channel of its topic marked :data:`~vmci_stream.io.recording.REPEATED` (a message
        repeated from the part before)."""
        kind = KIND_OF_MODEL[type(message)]
        topic = topic or key_for(message.rig, USUAL_CHANNEL[kind])
        data = frame_to_json(message) if isinstance(message, MocapFrame) else encode_message(message)
        self._writer.add_message(self._channel(topic, kind, repeated), log_time=log_time_ns, data=data,
                                 publish_time=log_time_ns, sequence=self._sequence)
        self._sequence += 1
        if not repeated:
            self.messages_written += 1
        self._added(len(data) + len(topic))

    def _added(self, size: int) -> None:
        self.message_bytes += size
        self._pending_bytes += size
        if self._pending_bytes >= self._chunk_bytes:
            self.flush()

    def write_view(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                   message_encoding: str, data: bytes, log_time_ns: int) -> None:
        """Append a message of a channel for people to look at (Foxglove's well-known schemas, see
        :mod:`vmci_stream.io.foxglove_channels`); readers of vmci messages pass over these channels."""
        key = (topic, schema_name, False)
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
        self._added(len(data) + len(topic))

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


class SplitRecordingWriter:
    """A recording written as parts: :class:`RecordingWriter`'s interface, and each part a complete MCAP file.

    With ``split_bytes`` and ``split_seconds`` both 0 it writes ``output`` itself, as one file. Otherwise the
    parts are ``output`` itself, then its name numbered (:func:`~vmci_stream.io.recording.part_path`: ``takes.mcap``,
    ``takes-0002.mcap`` ...), and a part ends after the message that brings its messages to ``split_bytes``
    (before compression; 0: no limit), or before the first message logged ``split_seconds`` or more after the
    part's first (0: no limit). A message goes to exactly one part. The first part is created at once (so an
    unwritable path fails before anything is recorded); the next is created by the first message after the
    previous part ended, so no part is empty but an unused first. Each part after the first begins with the
    latest :class:`Labels` of every rig whose stream has not ended since (no end of stream of that demo, or
    without a demo, on any key), on a channel marked :data:`~vmci_stream.io.recording.REPEATED`, at the log time
    of the part's first message: replayed alone, a part has the labels of the demonstrations it continues.
    Existing files of those names are overwritten (``vmci record`` refuses to start over an earlier one's parts).
    """

    def __init__(self, output: str | Path, *, split_bytes: int = 0, split_seconds: float = 0.0,
                 chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> None:
        if split_bytes < 0 or split_seconds < 0:
            raise InputError(f"split sizes cannot be negative, got {split_bytes} bytes and {split_seconds:g} s")
        self.output = Path(output)
        self.split_bytes = split_bytes
        self.split_seconds = split_seconds
        self._split_ns = round(split_seconds * 1e9)
        self._chunk_bytes = chunk_bytes
        self.parts = 0
        """Parts created so far (their names are computed, :attr:`paths`: a day of parts keeps no list)."""
        self.messages_written = 0
        """vmci messages written into all parts, not counting the repeated labels."""
        self._part: RecordingWriter | None = None
        self._part_start_ns: int | None = None
        self._open_labels: dict[str, tuple[Labels, str | None]] = {}
        """Each rig's latest labels and their topic, while its stream goes on: what a new part begins with."""
        self._open_part()

    @property
    def splitting(self) -> bool:
        return bool(self.split_bytes or self._split_ns)

    @property
    def path(self) -> Path:
        """The part being written, or the last one."""
        return part_path(self.output, self.parts) if self.splitting else self.output

    @property
    def paths(self) -> list[Path]:
        """Every part created so far, in order (the one being written last)."""
        return [part_path(self.output, number) for number in range(1, self.parts + 1)] if self.splitting else [
            self.output]

    def _open_part(self) -> RecordingWriter:
        self.parts += 1
        self._part = RecordingWriter(self.path, chunk_bytes=self._chunk_bytes)
        self._part_start_ns = None
        return self._part

    def _part_for(self, log_time_ns: int) -> RecordingWriter:
        """The part a message logged at ``log_time_ns`` goes to, ending the current one if it spans enough."""
        part = self._part
        if part is not None and self._split_ns and self._part_start_ns is not None and (
                log_time_ns - self._part_start_ns >= self._split_ns):
            self._end_part()
            part = None
        if part is None:
            part = self._open_part()
            for labels, topic in self._open_labels.values():
                part.write(labels, log_time_ns, topic, repeated=True)
        if self._part_start_ns is None:
            self._part_start_ns = log_time_ns
        return part

    def _end_part_if_full(self, part: RecordingWriter) -> None:
        if self.split_bytes and part.message_bytes >= self.split_bytes:
            self._end_part()

    def _end_part(self) -> None:
        if self._part is not None:
            self._part.close()
            self._part = None

    def write(self, message: RecordedMessage, log_time_ns: int, topic: str | None = None) -> None:
        """Append ``message`` at ``log_time_ns`` (>= 0, in the order written) on ``topic`` (default: its usual
        key), in the current part or a new one."""
        part = self._part_for(log_time_ns)
        part.write(message, log_time_ns, topic)
        self.messages_written += 1
        if isinstance(message, Labels):
            self._open_labels.pop(message.rig, None)  # the newest last: the oldest is the one forgotten
            self._open_labels[message.rig] = (message, topic)
            if len(self._open_labels) > MAX_CARRIED_LABELS:
                del self._open_labels[next(iter(self._open_labels))]
        elif isinstance(message, EndOfStream):
            carried = self._open_labels.get(message.rig)
            if carried is not None and message.demo in (None, carried[0].demo):
                del self._open_labels[message.rig]
        self._end_part_if_full(part)

    def write_view(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                   message_encoding: str, data: bytes, log_time_ns: int) -> None:
        """:meth:`RecordingWriter.write_view`, in the current part or a new one."""
        part = self._part_for(log_time_ns)
        part.write_view(topic, schema_name, schema_encoding, schema_data, message_encoding, data, log_time_ns)
        self._end_part_if_full(part)

    def flush(self) -> None:
        """End the chunk in progress and hand it to the OS (:meth:`RecordingWriter.flush`)."""
        if self._part is not None:
            self._part.flush()

    def close(self) -> None:
        self._end_part()

    def __enter__(self) -> SplitRecordingWriter:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None) -> None:
        self.close()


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
    hand_marker: str = HAND_MARKER,
) -> int:
    """Write one demonstration as an MCAP recording: its labels, its frames, an end-of-stream marker.

    The messages' log times are wall-clock: the measurement's start (``TIME_STAMP``, read in ``time_zone``,
    the zone of the PC that ran QTM) plus each frame's time, so Foxglove's timeline shows when it was
    recorded; without a ``TIME_STAMP`` they count from the epoch. The frames' own ``time_ns`` stay the
    recording's times. ``foxglove_channels`` adds Foxglove's well-known channels (the ``foxglove`` extra,
    :mod:`vmci_stream.io.foxglove_channels`; their hand speed and highlighted marker are ``hand_marker``'s).
    Returns the number of frames written.
    """
    start = recording.measurement_start
    start_ns = 0 if start is None else _epoch_ns(start.replace(tzinfo=time_zone))
    first_ns = start_ns + int(round(recording.time_s[0] * 1e9))
    if first_ns < 0:
        raise InputError(f"{demo}: MCAP log times cannot be negative, the first frame is at {first_ns / 1e9} s "
                         f"after the epoch")
    count, last_ns = 0, first_ns
    with RecordingWriter(path, chunk_bytes=chunk_bytes) as writer:
        view = FoxgloveChannels(writer, hand_marker=hand_marker) if foxglove_channels else None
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
