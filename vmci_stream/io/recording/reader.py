"""Reading MCAP recordings: every vmci message, front to back, up to the first damage; all at once
(:func:`read_recording`) or as a stream over the parts of a split recording (:func:`iter_recording`)."""

from __future__ import annotations

import struct
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import msgspec
import zstandard
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Channel, Schema

from vmci_stream.errors import FileFormatError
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
    try:
        stream = path.open("rb")
        size = path.stat().st_size
    except OSError as error:
        raise FileFormatError(path, f"cannot read: {error}") from None
    yielded = False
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
                    decoded = _decode(kind, message.data)
                except PayloadError:
                    recording.skipped += 1
                    continue
                yielded = True
                yield Recorded(channel.topic, message.log_time, decoded, REPEATED in channel.metadata)
        except (McapError, struct.error, ValueError, IndexError, KeyError, OverflowError, zstandard.ZstdError) as error:
            if not yielded and _not_mcap(path):
                raise FileFormatError(path, "not an MCAP file") from None
            recording.truncated, recording.problem = True, f"{type(error).__name__}: {error}"
    if recording.truncated and not yielded and not recording.skipped:
        raise FileFormatError(path, f"no message is readable, the file is damaged before its first one "
                                    f"({recording.problem}); `mcap recover` may save what is left")


def _not_mcap(path: Path) -> bool:
    with path.open("rb") as stream:
        return stream.read(8) != b"\x89MCAP0\r\n"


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
