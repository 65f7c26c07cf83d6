"""Reading MCAP recordings: every vmci message, front to back, up to the first damage; all at once
(:func:`read_recording`) or as a stream over the parts of a split recording (:func:`iter_recording`)."""

from __future__ import annotations

import io
import struct
import zlib
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import lz4.frame
import msgspec
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Message, Schema
from mcap.stream_reader import CRCValidationError, read_magic

from vmci_stream.errors import FileFormatError
from vmci_stream.io.files import open_regular_file
from vmci_stream.io.foxglove_channels import VIEW_SCHEMA_PREFIXES
from vmci_stream.io.recording import REPEATED, SCHEMA_PREFIX
from vmci_stream.wire.frames import MocapFrame, frame_from_json
from vmci_stream.wire.messages import JSON_MESSAGES, Labels
from vmci_stream.wire.published import RecordedMessage
from vmci_stream.wire.rejections import PayloadError
from vmci_stream.wire.schemas import MODELS

DEFAULT_RECORDING = Path(__file__).resolve().parent.parent / "recordings" / "default.mcap"
"""The embedded recording ``vmci demo`` replays, installed as package data (its recipe:
:mod:`vmci_stream.sim.default_recording`)."""

MAX_CHUNK_BYTES = 64 << 20
"""The largest chunk decompressed: vmci's writer ends a chunk at 1 MiB of messages, as mcap's does by default.
A chunk that says it holds more is damage, refused before anything is decompressed."""
MAX_CHUNK_RATIO = 100
"""How many times its compressed size a chunk may say it holds: a recording's chunks hold about 5 times theirs,
those of a rig whose markers stand still 16 times; an 8 kB zstd bomb held 315 MB (and cost 48 s of CPU)."""


@dataclass(frozen=True, slots=True)
class Recorded:
    topic: str
    log_time_ns: int
    message: RecordedMessage
    repeated: bool = False
    """A message repeated from the part before (a rig's latest labels at the start of a part of a split
    recording): whoever reads the parts in turn counts it once, by passing over the repeated one."""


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


def _decode(kind: str, data: bytes) -> RecordedMessage:
    if kind == "frame":
        return frame_from_json(data)
    model = JSON_MESSAGES[kind]
    try:
        return msgspec.json.decode(data, type=model)  # type: ignore[return-value]
    except msgspec.DecodeError as error:
        raise PayloadError("malformed", str(error)) from None


class ChunkTooLarge(McapError):
    """A chunk that says it holds, or turns out to hold, more than :data:`MAX_CHUNK_BYTES` or
    :data:`MAX_CHUNK_RATIO` times its compressed size."""


def _record(stream: ReadDataStream, left: int) -> tuple[int, bytes]:
    """The opcode and body of the next record, its length checked against the ``left`` bytes it may span
    before anything is read: a length field beyond them is damage, never an allocation."""
    opcode, length = stream.read1(), stream.read8()
    if length > left - 9:
        raise McapError(f"a record (opcode {opcode:#04x}) of {length} bytes, only {max(0, left - 9)} left")
    return opcode, stream.read(length)


def _parsed(opcode: int, body: bytes) -> Schema | Channel | Message | None:
    """A schema, channel or message record, parsed from its own bytes: a length field inside it reads no
    further than the record. None for the other records."""
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.SCHEMA:
        return Schema.read(stream)
    if opcode == Opcode.CHANNEL:
        return Channel.read(stream)
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, len(body))
    return None


def _records(file: BinaryIO, size: int) -> Iterator[Schema | Channel | Message]:
    """The schemas, channels and messages of an MCAP file of ``size`` bytes front to back, chunks opened, every
    CRC checked; McapError (or a parse error) at the first damage, as mcap's ``StreamReader`` reads it but for
    the bounds: every record length against what is left of the file or chunk, every chunk against
    :data:`MAX_CHUNK_BYTES` and :data:`MAX_CHUNK_RATIO`."""
    stream = ReadDataStream(file, calculate_crc=True)
    read_magic(stream)
    summary = False
    while True:
        data_crc = stream.checksum()
        opcode, body = _record(stream, size - stream.count)
        if opcode == Opcode.FOOTER:
            read_magic(stream)
            return
        if summary:  # indexes and copies of the schemas and channels: nothing a front-to-back read needs
            continue
        if opcode == Opcode.DATA_END:
            end = DataEnd.read(ReadDataStream(io.BytesIO(body)))
            if end.data_section_crc and end.data_section_crc != data_crc:
                raise CRCValidationError(expected=end.data_section_crc, actual=data_crc, record=end)
            summary = True
        elif opcode == Opcode.CHUNK:
            yield from _chunk_records(Chunk.read(ReadDataStream(io.BytesIO(body))))
        elif (record := _parsed(opcode, body)) is not None:
            yield record


def _chunk_records(chunk: Chunk) -> Iterator[Schema | Channel | Message]:
    data = _decompressed(chunk)
    if chunk.uncompressed_crc and (crc := zlib.crc32(data)) != chunk.uncompressed_crc:
        raise CRCValidationError(expected=chunk.uncompressed_crc, actual=crc, record=chunk)
    stream = ReadDataStream(io.BytesIO(data))
    while stream.count < len(data):
        if (record := _parsed(*_record(stream, len(data) - stream.count))) is not None:
            yield record


def _decompressed(chunk: Chunk) -> bytes:
    """A chunk's records, checked against the budget by the size it says they have before anything is
    decompressed, and decompressed to at most that size: a chunk holding more is refused, not unpacked."""
    declared, compressed = chunk.uncompressed_size, len(chunk.data)
    what = f"a {chunk.compression} chunk" if chunk.compression else "an uncompressed chunk"
    if declared > MAX_CHUNK_BYTES or (chunk.compression and declared > MAX_CHUNK_RATIO * compressed):
        raise ChunkTooLarge(f"{what} of {compressed} bytes says it holds {declared}: chunks are read up to "
                            f"{MAX_CHUNK_BYTES >> 20} MiB and {MAX_CHUNK_RATIO} times their compressed size")
    try:
        if chunk.compression == "zstd":
            reader = zstandard.ZstdDecompressor().stream_reader(chunk.data, read_across_frames=True)
            data = reader.read(declared + 1)
        elif chunk.compression == "lz4":
            data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=declared + 1)
        elif not chunk.compression:
            data = chunk.data
        else:
            raise McapError(f"a chunk compressed with {chunk.compression!r}, which no reader here decompresses")
    except (zstandard.ZstdError, RuntimeError) as error:  # lz4 reports damage as a RuntimeError
        raise McapError(f"{what} that does not decompress: {error}") from None
    if len(data) > declared:
        raise ChunkTooLarge(f"{what} holds more than the {declared} bytes it says")
    if len(data) < declared:
        raise McapError(f"{what} holds {len(data)} bytes, it says {declared}")
    return data


def _kind_of(schema: Schema | None, channel: Channel) -> str | None:
    """The vmci message kind a channel carries, or None for a channel of another program."""
    if schema is None or not schema.name.startswith(SCHEMA_PREFIX) or channel.message_encoding != "json":
        return None
    kind = schema.name.removeprefix(SCHEMA_PREFIX)
    return kind if kind in MODELS else None


def read_recording(path: str | Path, topics: Iterable[str] | None = None) -> Recording:
    """Every vmci message of an MCAP file, recovering a truncated or damaged one up to the damage.

    The file is read front to back with every CRC checked, so a damaged byte ends the readable part (a chunk
    fails as a unit) instead of changing a message; every length field is checked against what is left of
    the file before anything is read, and every chunk against a budget before it is decompressed
    (:data:`MAX_CHUNK_BYTES`, :data:`MAX_CHUNK_RATIO`): a file costs the memory of its messages and of one
    chunk at a time, whatever its length fields say. A
    file that is not MCAP, not a regular file, or whose damage comes before its first message, is a
    :class:`FileFormatError`: a recording that yields nothing is not a recording.
    """
    recording = Recording(Path(path), [])
    recording.messages.extend(_messages(recording, topics))
    return recording


def iter_recording(paths: Iterable[str | Path], topics: Iterable[str] | None = None) -> Iterator[Recorded]:
    """The messages :func:`read_recording` gives for each file of ``paths`` in turn (the parts of a split
    recording, :func:`~vmci_stream.io.recording.recording_parts`), one at a time: at most a chunk of a file is in
    memory. Each file's in its order (a live recording's arrival order); a truncated file yields what comes before
    the damage, as :func:`read_recording` does (which tells that it is truncated); a part's repeated labels
    are marked ``repeated``."""
    wanted = None if topics is None else list(topics)
    for path in paths:
        yield from _messages(Recording(Path(path), []), wanted)


def _messages(recording: Recording, topics: Iterable[str] | None) -> Iterator[Recorded]:
    """The vmci messages of ``recording.path``, front to back; counts what it passes over, and the damage, into
    ``recording``. The file stays open until the last message is taken or the iterator is closed."""
    path = recording.path
    wanted = None if topics is None else set(topics)
    file, size = open_regular_file(path, "recording")
    yielded = False
    with file:
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        kinds: dict[int, str | None] = {}
        try:
            for record in _records(file, size):
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    if record.schema_id and record.schema_id not in schemas:
                        raise McapError(f"channel {record.id} names schema {record.schema_id}, "
                                        f"which no record before it declares")
                    channels[record.id] = record
                    kinds.pop(record.id, None)
                elif (channel := channels.get(record.channel_id)) is None:
                    raise McapError(f"a message of channel {record.channel_id}, which no channel record declared")
                elif wanted is None or channel.topic in wanted:
                    recorded = _decoded(recording, kinds, schemas.get(channel.schema_id), channel, record)
                    if recorded is not None:
                        yielded = True
                        yield recorded
        except (McapError, struct.error, ValueError, IndexError, KeyError, OverflowError) as error:
            if not yielded and _not_mcap(file):
                raise FileFormatError(path, "not an MCAP file") from None
            recording.truncated, recording.problem = True, f"{type(error).__name__}: {error}"
    if recording.truncated and not yielded and not recording.skipped:
        raise FileFormatError(path, f"no message is readable, the file is damaged before its first one "
                                    f"({recording.problem}); `mcap recover` may save what is left")


def _decoded(recording: Recording, kinds: dict[int, str | None], schema: Schema | None, channel: Channel,
             message: Message) -> Recorded | None:
    """The vmci message ``message`` holds; None (counted in ``recording``) for a view's or another message."""
    if channel.id not in kinds:
        kinds[channel.id] = _kind_of(schema, channel)
    kind = kinds[channel.id]
    if kind is None and schema is not None and schema.name.startswith(VIEW_SCHEMA_PREFIXES):
        recording.views += 1
    elif kind is None:
        recording.skipped += 1
    else:
        try:
            return Recorded(channel.topic, message.log_time, _decode(kind, message.data), REPEATED in channel.metadata)
        except PayloadError:
            recording.skipped += 1
    return None


def _not_mcap(file: BinaryIO) -> bool:
    file.seek(0)
    return file.read(8) != b"\x89MCAP0\r\n"


VIEW = "view"
"""What :func:`message_counts` calls the messages of the channels for people to look at."""
REPEATED_PREFIX = "repeated_"
"""What :func:`message_counts` puts before the kind of messages repeated from the part before
(``repeated_labels``): a count of a part's own labels leaves them out."""


def message_counts(path: str | Path) -> Counter[str]:
    """How many messages a finished MCAP file holds, by vmci kind (``frame``, ``labels``, ...; :data:`VIEW` for
    the channels for people to look at, ``other`` for any other, ``repeated_labels`` for the labels a part of a
    split recording repeats from the part before), as an MCAP reader counts them: from the
    statistics in the file's summary, without reading the messages. FileFormatError for a file without them (one
    cut short: :func:`read_recording` reads what it holds)."""
    path = Path(path)
    try:
        with path.open("rb") as stream:
            summary = make_reader(stream).get_summary()
    except (OSError, McapError, struct.error, ValueError) as error:
        raise FileFormatError(path, f"cannot read its summary: {error}") from None
    if summary is None or summary.statistics is None:
        raise FileFormatError(path, "no summary statistics (not a finished recording)")
    counts: Counter[str] = Counter()
    for channel_id, count in summary.statistics.channel_message_counts.items():
        channel = summary.channels[channel_id]
        schema = summary.schemas.get(channel.schema_id)
        kind = _kind_of(schema, channel)
        if kind is None:
            kind = VIEW if schema is not None and schema.name.startswith(VIEW_SCHEMA_PREFIXES) else "other"
        elif REPEATED in channel.metadata:
            kind = REPEATED_PREFIX + kind
        counts[kind] += count
    return counts
