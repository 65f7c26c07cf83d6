"""Writing MCAP recordings: vmci messages chunk by chunk, and QTM demonstrations as recordings."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from datetime import datetime, timezone, tzinfo
from pathlib import Path
from types import TracebackType

import numpy as np
from mcap.writer import CompressionType, Writer

from vmci_stream.errors import InputError
from vmci_stream.io.foxglove_channels import FoxgloveChannels
from vmci_stream.io.labels import LabelSegment
from vmci_stream.io.qtm_tsv import QtmRecording
from vmci_stream.io.recording import SCHEMA_PREFIX
from vmci_stream.wire.frames import MocapFrame, frame_to_json
from vmci_stream.wire.keys import key_for
from vmci_stream.wire.messages import EndOfStream, Labels, LabelSegmentModel, encode_message
from vmci_stream.wire.published import KIND_OF_MODEL, USUAL_CHANNEL, RecordedMessage
from vmci_stream.wire.schemas import MODELS, schema_bytes

DEFAULT_CHUNK_BYTES = 1 << 20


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
        kind = KIND_OF_MODEL[type(message)]
        topic = topic or key_for(message.rig, USUAL_CHANNEL[kind])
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
