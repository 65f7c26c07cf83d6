"""What a replayer publishes: a recording's frames and end-of-stream markers, pre-encoded, at their offsets."""

from __future__ import annotations

from dataclasses import dataclass

import msgspec

from vmci_stream.errors import InputError
from vmci_stream.io.recording.reader import Recording
from vmci_stream.wire.frames import MocapFrame, encode_frame
from vmci_stream.wire.keys import NOT_LITERAL, is_literal_rig
from vmci_stream.wire.messages import EndOfStream, Labels, encode_message

_RIG_NAME = f"one key chunk, not empty, without any of {' '.join(sorted(NOT_LITERAL))}"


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
    marker, recorded or added. A rig that is not one literal key chunk (``a//b``, ``*``: a file can hold
    any string) is an InputError: it would be published on another rig's keys, or on none.
    """
    if rig is not None and not is_literal_rig(rig):
        raise InputError(f"--rig {rig!r} is not a rig name ({_RIG_NAME})")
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
    rigs = list(dict.fromkeys(item.rig for item in items))
    for name in [*rigs, *(label.rig for label in labels)]:
        if not is_literal_rig(name):
            raise InputError(f"{recording.path}: the recording's rig {name!r} is not a rig name ({_RIG_NAME})")
    return ReplayPlan(labels, items, frames, rigs, holes)
