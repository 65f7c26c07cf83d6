"""A gallery of labelled examples (``vmci gallery``): their features, the distance, the unknown threshold.

A gallery file is input from anywhere, so :func:`read_gallery` checks it all
before anything uses it: size, structure, class names, feature shapes, finite
values. Errors name the file and the problem (:class:`~vmci_stream.errors.FileFormatError`).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeGuard

import numpy as np

from vmci_stream.errors import FileFormatError
from vmci_stream.io.files import read_json_file
from vmci_stream.labelling.distance import DISTANCES, Distance, distances

GALLERY_KIND = "vmci_gallery"
UNKNOWN = "unknown"
"""The label of a segment farther from every example than the gallery's threshold."""
MAX_GALLERY_BYTES = 16 << 20
"""A gallery holds a few examples per class; 16 MiB is thousands of them, more is not a gallery."""
MAX_EXAMPLES = 1000
MAX_POINTS = 64
"""With these bounds naming one segment stays within milliseconds whatever a gallery file holds (the cost
grows with examples x points, and with points squared for DTW): a hostile gallery cannot stall the stream."""
MAX_COORDINATE_MM = 1e6
"""A kilometre from the segment's start: no hand movement, so corrupt."""
CLASS_NAME = re.compile(r"^[a-z][a-z0-9_]{0,63}$")
"""Class names as the label files write them (``move_obj_table``): lower case, digits, underscores."""


@dataclass(frozen=True, eq=False)
class GalleryExample:
    """One labelled building block: its class, where it came from, its features (``points x 3`` mm)."""

    label: str
    demo: str
    start_index: int
    end_index: int
    features: np.ndarray


@dataclass(frozen=True, eq=False)
class Gallery:
    """Labelled examples, the distance that compares segments with them and the ``unknown`` threshold.

    ``threshold_mm``: a segment farther than this from every example is ``unknown``
    (see :func:`leave_one_out_threshold`).
    """

    examples: tuple[GalleryExample, ...]
    distance: Distance
    points: int
    rate_hz: float
    threshold_mm: float

    @property
    def classes(self) -> list[str]:
        """The classes, sorted."""
        return sorted({example.label for example in self.examples})

    def as_dict(self) -> dict[str, object]:
        return {
            "kind": GALLERY_KIND, "distance": self.distance, "points": self.points, "rate_hz": self.rate_hz,
            "threshold_mm": self.threshold_mm,
            "examples": [{"label": e.label, "demo": e.demo, "start_index": e.start_index, "end_index": e.end_index,
                          "features": e.features.tolist()} for e in self.examples],
        }


def leave_one_out_threshold(features: np.ndarray, labels: Sequence[str], distance: Distance) -> float:
    """The largest distance from an example to the nearest example of another class.

    Each example, left out, is classified by the rest of the gallery: how far its nearest
    other-class neighbour is measures how far apart the classes are. A segment farther from
    every example than the largest of these is less like any class than the classes are like
    each other, so it is called ``unknown``. It works with one example per class (no
    within-class distance exists then), and it comes from the gallery alone.

    Examples
    --------
    >>> features = np.array([[[0.0, 0, 0], [0, 0, 0]], [[0.0, 0, 0], [300, 0, 0]], [[0.0, 0, 0], [0, 400, 0]]])
    >>> round(leave_one_out_threshold(features, ["rest", "reach", "lift"], "euclidean"), 1)
    282.8
    """
    labels = list(labels)
    if len(set(labels)) < 2:
        raise ValueError("a gallery needs examples of at least 2 classes")
    nearest_other = []
    for i, label in enumerate(labels):
        others = np.array([j for j, other in enumerate(labels) if other != label])
        nearest_other.append(float(np.min(distances(distance, features[i], features[others]))))
    return max(nearest_other)


def make_gallery(examples: Sequence[GalleryExample], distance: Distance, points: int, rate_hz: float) -> Gallery:
    """A gallery of ``examples`` with its threshold from :func:`leave_one_out_threshold`; within the bounds
    :func:`read_gallery` holds files to, so that what is written can be read."""
    if not 2 <= points <= MAX_POINTS or len(examples) > MAX_EXAMPLES:
        raise ValueError(f"a gallery holds at most {MAX_EXAMPLES} examples of 2 to {MAX_POINTS} points, "
                         f"got {len(examples)} of {points}")
    features = np.array([e.features for e in examples])
    threshold = leave_one_out_threshold(features, [e.label for e in examples], distance)
    return Gallery(tuple(examples), distance, points, rate_hz, threshold)


def check_rate(gallery: Gallery, rate_hz: float, source: object = "<gallery>") -> Gallery:
    """The gallery, if its examples were taken at ``rate_hz`` (the segmentation rate): features of
    trajectories sampled otherwise would be compared with a different filter and timing."""
    if not math.isclose(gallery.rate_hz, rate_hz, rel_tol=1e-9):
        raise FileFormatError(source, f"the gallery's examples are at {gallery.rate_hz:g} Hz, the segmenter runs at "
                                      f"{rate_hz:g} Hz: build it with `vmci gallery --rate {rate_hz:g}`")
    return gallery


def write_gallery(path: str | Path, gallery: Gallery) -> None:
    Path(path).write_text(json.dumps(gallery.as_dict(), indent=1) + "\n", encoding="utf-8")


def read_gallery(path: str | Path) -> Gallery:
    """Read and check a gallery file; :class:`FileFormatError` names the file and what is wrong."""
    return parse_gallery(read_json_file(path, "gallery", MAX_GALLERY_BYTES, parse_constant=_no_constant), path)


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number a gallery may hold")


def parse_gallery(payload: object, source: object = "<gallery>") -> Gallery:
    """A gallery from its JSON form, every field checked."""

    def fail(problem: str) -> FileFormatError:
        return FileFormatError(source, problem)

    if not isinstance(payload, dict):
        raise fail(f"expected a JSON object, got {type(payload).__name__}")
    if payload.get("kind") != GALLERY_KIND:
        raise fail(f"not a gallery: 'kind' must be {GALLERY_KIND!r}, got {payload.get('kind')!r}")
    unknown_fields = set(payload) - {"kind", "distance", "points", "rate_hz", "threshold_mm", "examples"}
    if unknown_fields:
        raise fail(f"unknown fields {sorted(unknown_fields)}")
    distance = payload.get("distance")
    if distance not in DISTANCES:
        raise fail(f"distance must be one of {list(DISTANCES)}, got {distance!r}")
    points = payload.get("points")
    if not _is_int(points) or not 2 <= points <= MAX_POINTS:
        raise fail(f"points must be an integer from 2 to {MAX_POINTS}, got {points!r}")
    rate_hz = payload.get("rate_hz")
    if not _is_number(rate_hz) or not 0 < rate_hz <= 1000:
        raise fail(f"rate_hz must be a number of Hz in (0, 1000], got {rate_hz!r}")
    threshold = payload.get("threshold_mm")
    if not _is_number(threshold) or not 0 < threshold <= MAX_COORDINATE_MM:
        raise fail(f"threshold_mm must be a positive number of mm up to {MAX_COORDINATE_MM:g}, got {threshold!r}")
    items = payload.get("examples")
    if not isinstance(items, list) or not 2 <= len(items) <= MAX_EXAMPLES:
        raise fail(f"examples must be a list of 2 to {MAX_EXAMPLES} examples")
    examples = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or set(item) != {"label", "demo", "start_index", "end_index", "features"}:
            raise fail(f"example {i} must be an object with label, demo, start_index, end_index, features")
        label, demo = item["label"], item["demo"]
        if not isinstance(label, str) or not CLASS_NAME.match(label) or label == UNKNOWN or label.endswith("_part"):
            raise fail(f"example {i}: class {label!r} is not a class name (lower case letters, digits and '_', "
                       f"not {UNKNOWN!r}, no '_part' suffix)")
        if not isinstance(demo, str) or len(demo) > 256:
            raise fail(f"example {i}: demo must be a name of at most 256 characters")
        start, end = item["start_index"], item["end_index"]
        if not (_is_int(start) and _is_int(end) and 0 <= start < end):
            raise fail(f"example {i}: start_index and end_index must be integers, 0 <= start < end")
        features = _features(item["features"], points)
        if features is None:
            raise fail(f"example {i}: features must be {points} x 3 finite numbers of mm within "
                       f"{MAX_COORDINATE_MM:g}, the first point the origin")
        examples.append(GalleryExample(label, demo, start, end, features))
    if len({e.label for e in examples}) < 2:
        raise fail("a gallery needs examples of at least 2 classes (1-NN names one of them against the others)")
    return Gallery(tuple(examples), distance, points, float(rate_hz), float(threshold))


def _is_int(value: object) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> TypeGuard[float]:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)) and math.isfinite(value)


def _features(value: object, points: int) -> np.ndarray | None:
    if not (isinstance(value, list) and len(value) == points
            and all(isinstance(row, list) and len(row) == 3 and all(_is_number(c) for c in row) for row in value)):
        return None
    features = np.array(value, dtype=np.float64)
    if np.any(np.abs(features) > MAX_COORDINATE_MM) or np.any(features[0] != 0.0):
        return None
    return features
