"""1-nearest-neighbour naming of building blocks against a gallery, and its use on a stream of change points."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vmci_stream.events import ChangePoint
from vmci_stream.labelling.distance import distances
from vmci_stream.labelling.features import trajectory_features
from vmci_stream.labelling.gallery import UNKNOWN, Gallery
from vmci_stream.stream.history import SampleHistory


@dataclass(frozen=True, slots=True)
class SegmentLabel:
    """What a building block was named.

    ``label`` is the nearest class, or ``unknown`` when even that is farther than the
    gallery's threshold; ``label_distance`` is the distance to the nearest class's nearest
    example. ``runner_up`` is the next class and ``runner_up_distance`` its distance, so a
    controller can judge how sure the name is; for ``unknown`` the runner-up is the nearest
    class (``unknown`` ranks first, the best guess second).
    """

    label: str
    label_distance: float
    runner_up: str
    runner_up_distance: float


class NearestNeighbour:
    """Names a segment (its hand positions, segmentation rate, mm) after the nearest gallery class.

    Parameters
    ----------
    gallery
        Labelled examples, distance and threshold (:func:`~vmci_stream.labelling.gallery.read_gallery`).

    Examples
    --------
    >>> from vmci_stream.labelling.gallery import GalleryExample, make_gallery
    >>> def line(x, y):
    ...     return np.array([[0.0, 0, 0], [x, y, 0]])
    >>> gallery = make_gallery([GalleryExample("reach_left", "demo", 0, 9, line(-300, 0)),
    ...                         GalleryExample("reach_right", "demo", 9, 20, line(300, 0))], "euclidean", 2, 20.0)
    >>> hand = np.array([[500.0, 0, 0], [600, 10, 0], [780, 20, 0]])
    >>> label = NearestNeighbour(gallery).classify(hand)
    >>> label.label, label.runner_up
    ('reach_right', 'reach_left')
    """

    def __init__(self, gallery: Gallery) -> None:
        self.gallery = gallery
        self.classes = gallery.classes
        if len(self.classes) < 2:
            raise ValueError(f"1-NN with a runner-up needs examples of at least 2 classes, got {self.classes}")
        shapes = {example.features.shape for example in gallery.examples}
        if shapes != {(gallery.points, 3)}:
            raise ValueError(f"every example's features must be {gallery.points} x 3, got shapes {sorted(shapes)}")
        index = {name: i for i, name in enumerate(self.classes)}
        order = sorted(range(len(gallery.examples)), key=lambda i: index[gallery.examples[i].label])
        self._features = np.array([gallery.examples[i].features for i in order])
        labels = [index[gallery.examples[i].label] for i in order]
        # Where each class's examples begin in the sorted features: np.minimum.reduceat takes the class minima.
        self._class_starts = np.searchsorted(labels, np.arange(len(self.classes)))

    def classify(self, positions_mm: np.ndarray) -> SegmentLabel:
        """The label of one segment (``n x 3`` hand positions, n >= 2)."""
        query = trajectory_features(positions_mm, self.gallery.points)
        per_class = np.minimum.reduceat(distances(self.gallery.distance, query, self._features), self._class_starts)
        first, second = np.argsort(per_class, kind="stable")[:2]
        nearest, nearest_distance = self.classes[first], float(per_class[first])
        if nearest_distance > self.gallery.threshold_mm:
            return SegmentLabel(UNKNOWN, nearest_distance, nearest, nearest_distance)
        return SegmentLabel(nearest, nearest_distance, self.classes[second], float(per_class[second]))


def history_samples(max_segment_samples: int) -> int:
    """Samples a stream keeps for naming: the longest segment (``L_max``, as much as a name looks at) and
    up to ``L_max`` more until its change point is decided (a forced decision comes within ``L_max``)."""
    return 2 * max_segment_samples + 2


class StreamLabeller:
    """Names each building block of one stream as the change point that ends it arrives.

    A final change point closes the segment that began at the previous final one (or at the
    stream's first sample); a tentative one gets the provisional name of the segment it would
    close; a retracted one none. The name looks at the segment's last ``max_segment_samples``
    hand positions at most (a longer one was forced), taken from the stream's
    :class:`~vmci_stream.stream.history.SampleHistory` (:func:`history_samples` long, or the whole stream), so
    ``vmci serve`` and ``vmci evaluate`` name the same segments alike.
    """

    def __init__(self, classifier: NearestNeighbour, history: SampleHistory, max_segment_samples: int) -> None:
        if max_segment_samples < 2:
            raise ValueError(f"a named segment needs at least 2 samples, got max_segment_samples={max_segment_samples}")
        self.classifier = classifier
        self.history = history
        self.max_segment_samples = max_segment_samples
        self._segment_start = 0

    def label(self, point: ChangePoint) -> SegmentLabel | None:
        if point.status == "retracted":
            return None
        end = point.sample_index
        positions = self.history.span(max(self._segment_start, end - self.max_segment_samples + 1), end)
        if point.status == "final":
            self._segment_start = end
        if len(positions) < 2:
            return None
        return self.classifier.classify(positions)
