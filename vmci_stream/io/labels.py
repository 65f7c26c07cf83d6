"""Manual segment labels (``<demo>_manually_segmented.json``) and the paper's ground truth."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from vmci_stream.errors import FileFormatError
from vmci_stream.io.files import read_json_file

MAX_LABELS_BYTES = 16 << 20
"""The largest label file read: a demonstration's file is a few kB, one of 100 000 segments about 6 MB."""


@dataclass(frozen=True, slots=True)
class LabelSegment:
    """One labelled segment in source (QTM) frame numbers, inclusive start and end."""

    start_frame: int
    end_frame: int
    label: str


def labels_path_for(tsv_path: str | Path) -> Path:
    tsv_path = Path(tsv_path)
    return tsv_path.with_name(f"{tsv_path.stem}_manually_segmented.json")


def parse_labels(payload: object, source: object = "<labels>") -> list[LabelSegment]:
    if not isinstance(payload, list):
        raise FileFormatError(source, f"expected a JSON list of segments, got {type(payload).__name__}")
    segments = []
    for i, item in enumerate(payload):
        if not isinstance(item, dict):
            raise FileFormatError(source, f"segment {i} is not an object")
        missing = {"start index", "end index", "label"} - item.keys()
        if missing:
            raise FileFormatError(source, f"segment {i} lacks {sorted(missing)}")
        start, end, label = item["start index"], item["end index"], item["label"]
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (start, end)):
            raise FileFormatError(source, f"segment {i}: start/end index must be integers, got {start!r}, {end!r}")
        if end < start:
            raise FileFormatError(source, f"segment {i}: end index {end} before start index {start}")
        if not isinstance(label, str):
            raise FileFormatError(source, f"segment {i}: label must be a string")
        segments.append(LabelSegment(start, end, label))
    return segments


def read_labels(path: str | Path) -> list[LabelSegment]:
    """Read a label JSON; errors name the file and the segment."""
    return parse_labels(read_json_file(path, "label file", MAX_LABELS_BYTES), path)


def write_labels(path: str | Path, segments: list[LabelSegment]) -> None:
    payload = [{"start index": s.start_frame, "end index": s.end_frame, "label": s.label} for s in segments]
    Path(path).write_text(json.dumps(payload, indent=1), encoding="utf-8")


def change_point_frames(segments: list[LabelSegment]) -> list[int]:
    """All segment start and end frames, deduplicated and sorted (the paper's true change points)."""
    return sorted({frame for s in segments for frame in (s.start_frame, s.end_frame)})
