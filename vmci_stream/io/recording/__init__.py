"""MCAP recordings: frames, labels, end-of-stream markers, segment events, metrics and reports.

Topics are the Zenoh keys the messages flow on (``vmci/<rig>/frames`` ...);
every channel is JSON with a ``jsonschema`` schema generated from the message
model in the form Foxglove's parser reads. A key carrying two kinds
(frames and their end-of-stream marker) gets one channel per kind.

A long recording may be split into parts (:class:`.writer.SplitRecordingWriter`, ``vmci record --split-*``):
``takes.mcap`` is then written as ``takes.mcap``, ``takes-0002.mcap``, ``takes-0003.mcap`` ... (:func:`part_path`:
a recording that never splits is the file asked for, as one that is not split at all), each a
complete MCAP file, and each message is in exactly one of them. A part after the first begins with the latest
labels of every rig whose stream was still going, on a channel marked :data:`REPEATED`: read alone, the part
holds the labels of the demonstrations it continues; read after the part before, they are told apart.

Three modules, as mcap's own: :mod:`.writer` (chunk by chunk, so a crashed writer loses at most the chunk it
was filling), :mod:`.reader` (front to back, so a truncated file reads up to the damage) and :mod:`.replay`
(what a replayer publishes, pre-encoded).
"""

from __future__ import annotations

import re
from pathlib import Path

SCHEMA_PREFIX = "vmci."
"""The schema name of a vmci channel is this prefix and the message kind: how a reader tells ours apart."""
REPEATED = "vmci_repeated"
"""Channel metadata key of a channel whose messages repeat ones of the part before (a rig's latest labels at the
start of a new part): counted apart (:func:`.reader.message_counts`), read as ``Recorded.repeated``."""


def part_path(output: str | Path, number: int) -> Path:
    """The file of part ``number`` (from 1) of a split recording asked for as ``output``: the first is
    ``output`` itself, the next ``takes.mcap`` -> ``takes-0002.mcap`` (more digits past 9999 parts)."""
    output = Path(output)
    return output if number == 1 else output.with_name(f"{output.stem}-{number:04d}{output.suffix}")


def recording_parts(output: str | Path) -> list[Path]:
    """The parts of a recording asked for as ``output`` that exist, in order (:func:`part_path`): ``output``
    itself, then the numbered ones."""
    return [path for path in (Path(output), *numbered_parts(output)) if path.exists()]


def numbered_parts(output: str | Path) -> list[Path]:
    """The parts after the first of a split recording asked for as ``output`` that exist, in order."""
    output = Path(output)
    pattern = re.compile(re.escape(output.stem) + r"-(\d{4,})" + re.escape(output.suffix))
    if not output.parent.is_dir():
        return []
    numbered = [(int(found.group(1)), path) for path in output.parent.iterdir()
                if (found := pattern.fullmatch(path.name)) and int(found.group(1)) >= 2]
    return [path for _, path in sorted(numbered)]
