"""What naming a building block adds to the event that ends it (``vmci bench``'s ``labelling``)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from vmci_stream.io.qtm_tsv import HAND_MARKER, read_tsv
from vmci_stream.labelling.classifier import NearestNeighbour, StreamLabeller
from vmci_stream.labelling.distance import Distance
from vmci_stream.labelling.examples import gallery_from_demos
from vmci_stream.params import SegmenterParams
from vmci_stream.stream.pipeline import segment

GALLERY_DEMOS = ("subject1_run1", "subject1_run2", "subject1_run3")
CONFIGURATIONS: tuple[tuple[Distance, int, int], ...] = (("euclidean", 2, 1), ("euclidean", 2, 3),
                                                         ("euclidean", 16, 3), ("dtw", 16, 3))
"""(distance, points, examples per class): the default first, then the others measured in docs/benchmarks.md."""
REPEATS = 20
"""Each event is named this many times, its time the median: one call takes microseconds, below what a
single clock reading on a shared VM resolves reliably."""


def time_labelling(dataset: Path, params: SegmenterParams | None = None) -> list[dict]:
    """Per configuration: the time :meth:`StreamLabeller.label` takes per event over the shared demos."""
    params = params or SegmenterParams()
    paths = sorted(dataset.glob("*.tsv"))
    gallery_paths = [dataset / f"{name}.tsv" for name in GALLERY_DEMOS]
    if not paths or not all(p.is_file() for p in gallery_paths):
        return []
    streams = []
    for path in paths:
        recording = read_tsv(path)
        result = segment(recording.time_s, recording.marker(HAND_MARKER), params, source_rate_hz=recording.rate_hz,
                         keep_samples=len(recording.time_s))
        streams.append(result)
    runs = []
    clock = time.perf_counter
    for distance, points, per_class in CONFIGURATIONS:
        gallery = gallery_from_demos(gallery_paths, per_class=per_class, distance=distance, points=points,
                                     rate_hz=params.rate_hz)
        classifier = NearestNeighbour(gallery)
        per_event = []
        for result in streams:
            assert result.history is not None  # segment() kept every sample (keep_samples)
            labellers = [StreamLabeller(classifier, result.history, params.max_segment_samples)
                         for _ in range(REPEATS)]
            for point in result.events:
                times = []
                for labeller in labellers:  # each repeat names the stream's segments in order, as the stream does
                    started = clock()
                    labeller.label(point)
                    times.append(clock() - started)
                per_event.append(float(np.median(times)))
        us = np.array(per_event) * 1e6
        runs.append({"distance": distance, "points": points, "per_class": per_class,
                     "examples": len(gallery.examples), "events": int(us.size),
                     "per_event_us": {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)),
                                      "max": float(us.max())}})
    return runs
