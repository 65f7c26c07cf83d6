"""Labelled building blocks of demonstration files, and galleries built from them (``vmci gallery``).

The classes are the label names without the ``_part`` suffix. A demonstration's
label file can mark a movement both whole and in parts (``approach_forward``
and two ``approach_forward_part``); the whole one is the building block then,
and a part counts only where no whole label of its class overlaps it.
``idle`` marks rest between movements: no building block, so neither in a
gallery nor scored.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vmci_stream.io.labels import LabelSegment, labels_path_for, read_labels
from vmci_stream.io.qtm_tsv import HAND_MARKER, QtmRecording, read_tsv
from vmci_stream.labelling.distance import Distance
from vmci_stream.labelling.features import DEFAULT_POINTS, trajectory_features
from vmci_stream.labelling.gallery import Gallery, GalleryExample, make_gallery
from vmci_stream.params import DEFAULT_PARAMS
from vmci_stream.stream.signal import Downsampler

PART_SUFFIX = "_part"
NOT_A_BUILDING_BLOCK = frozenset({"idle"})


@dataclass(frozen=True, slots=True)
class LabelledSpan:
    """A labelled stretch of a demonstration in segmentation-rate samples, ``start_index..end_index`` inclusive."""

    label: str
    start_index: int
    end_index: int

    @property
    def is_building_block(self) -> bool:
        return self.label not in NOT_A_BUILDING_BLOCK


def class_of(label: str) -> str:
    """``move_obj_table_part`` -> ``move_obj_table``."""
    return label.removesuffix(PART_SUFFIX)


def labelled_spans(segments: Sequence[LabelSegment], first_frame: int, decimation: float) -> list[LabelledSpan]:
    """The demonstration's labelled spans in time order, parts dropped where a whole label covers them.

    Frames map to samples as the paper protocol's ground truth does: ``round(F / k) - round(F_0 / k)``.

    Examples
    --------
    >>> labels = [LabelSegment(690, 734, "approach_forward_part"), LabelSegment(734, 797, "approach_forward_part"),
    ...           LabelSegment(690, 797, "approach_forward"), LabelSegment(820, 912, "idle")]
    >>> [(s.label, s.start_index, s.end_index) for s in labelled_spans(labels, 690, 3)]
    [('approach_forward', 0, 36), ('idle', 43, 74)]
    """
    def sample(frame: int) -> int:
        return int(np.rint(frame / decimation)) - int(np.rint(first_frame / decimation))

    wholes = [s for s in segments if not s.label.endswith(PART_SUFFIX)]
    spans = []
    for s in segments:
        name = class_of(s.label)
        if s.label.endswith(PART_SUFFIX) and any(
                w.label == name and w.start_frame < s.end_frame and s.start_frame < w.end_frame for w in wholes):
            continue
        spans.append(LabelledSpan(name, sample(s.start_frame), sample(s.end_frame)))
    return sorted(spans, key=lambda span: (span.start_index, span.end_index))


def hand_samples(recording: QtmRecording, hand_marker: str = HAND_MARKER,
                 rate_hz: float = DEFAULT_PARAMS.rate_hz) -> np.ndarray:
    """The hand marker at the segmentation rate through the stream's anti-aliasing filter (mm, ``n x 3``):
    the positions :class:`~vmci_stream.stream.pipeline.StreamSegmenter` keeps, for a recording without
    occlusions (occluded frames are interpolated linearly here, as the stream bridges short gaps)."""
    hand = recording.marker(hand_marker).copy()
    occluded = np.isnan(hand).any(axis=1)
    if occluded.all():
        return np.empty((0, 3))
    if occluded.any():
        frames = np.arange(len(hand))
        for axis in range(3):
            hand[occluded, axis] = np.interp(frames[occluded], frames[~occluded], hand[~occluded, axis])
    downsampler = Downsampler(recording.rate_hz, rate_hz)
    samples = [sample for position in hand.tolist() if (sample := downsampler.push(position)) is not None]
    return np.array(samples)


@dataclass(frozen=True)
class LabelledDemo:
    """A demonstration file's hand samples and labelled spans."""

    name: str
    positions_mm: np.ndarray
    spans: list[LabelledSpan]

    def building_blocks(self) -> list[LabelledSpan]:
        """The spans that are building blocks and hold at least two samples."""
        last = len(self.positions_mm) - 1
        return [s for s in self.spans if s.is_building_block and 0 <= s.start_index < min(s.end_index, last)]

    def positions(self, span: LabelledSpan) -> np.ndarray:
        return self.positions_mm[span.start_index:span.end_index + 1]


def read_labelled_demo(tsv_path: str | Path, hand_marker: str = HAND_MARKER,
                       rate_hz: float = DEFAULT_PARAMS.rate_hz) -> LabelledDemo:
    """A QTM TSV and its labels (``<stem>_manually_segmented.json`` beside it)."""
    tsv_path = Path(tsv_path)
    recording = read_tsv(tsv_path)
    labels = read_labels(labels_path_for(tsv_path))
    decimation = Downsampler(recording.rate_hz, rate_hz).frames_per_sample
    spans = labelled_spans(labels, int(recording.frame_numbers[0]), decimation)
    return LabelledDemo(tsv_path.stem, hand_samples(recording, hand_marker, rate_hz), spans)


def gallery_from_demos(
    tsv_paths: Sequence[str | Path],
    *,
    per_class: int = 1,
    distance: Distance = "euclidean",
    points: int = DEFAULT_POINTS,
    hand_marker: str = HAND_MARKER,
    rate_hz: float = DEFAULT_PARAMS.rate_hz,
) -> Gallery:
    """At most ``per_class`` examples of each class: the first ones, demonstrations in the order given."""
    if per_class < 1:
        raise ValueError(f"per_class must be at least 1, got {per_class}")
    examples: list[GalleryExample] = []
    taken: dict[str, int] = {}
    for path in tsv_paths:
        demo = read_labelled_demo(path, hand_marker, rate_hz)
        for span in demo.building_blocks():
            if taken.get(span.label, 0) < per_class:
                taken[span.label] = taken.get(span.label, 0) + 1
                features = trajectory_features(demo.positions(span), points)
                examples.append(GalleryExample(span.label, demo.name, span.start_index, span.end_index, features))
    if len(taken) < 2:
        raise ValueError(f"the demonstrations hold building blocks of {len(taken)} class(es); a gallery needs 2")
    return make_gallery(examples, distance, points, rate_hz)
