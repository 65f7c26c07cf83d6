"""The two shapes of the project's segmenters, so that evaluation and the generic checks drive any of them alike.

An :class:`OnlineSegmenter` (vMCI and MCI, :class:`~vmci_stream.model.engine.VmciSegmenter`; locMin,
:class:`~vmci_stream.model.baselines.LocalMinimumDetector`; the whole signal path,
:class:`~vmci_stream.stream.pipeline.StreamSegmenter`) takes one sample at a time with :meth:`feed` and
returns what became final with it; :meth:`finish` ends the stream and returns the rest. What a sample is
(a source frame, a segmentation-rate sample, a hand speed) and what comes out (change points, sample
indices) is each segmenter's own; their named methods (``update``, ``push``) stay, ``feed`` takes the
same arguments as one value.

A :class:`BatchSegmenter` (the paper's offline baselines in ``batch_baselines/``) takes whole series at
once with :meth:`~BatchSegmenter.fit` and returns their change points together.

This module imports nothing of the project: every segmenter has this shape without importing it.

Examples
--------
>>> from vmci_stream.model.baselines import LocalMinimumDetector
>>> detector = LocalMinimumDetector(half_window=1)
>>> isinstance(detector, OnlineSegmenter)
True
>>> run_online(detector, [3.0, 2.0, 1.0, 2.0, 3.0, 2.0, 1.0, 2.0])
[2, 6]
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Protocol, TypeVar, runtime_checkable

SampleT = TypeVar("SampleT")
PointT = TypeVar("PointT")
Sample_contra = TypeVar("Sample_contra", contravariant=True)
Point_co = TypeVar("Point_co", covariant=True)
Series_contra = TypeVar("Series_contra", contravariant=True)
Result_co = TypeVar("Result_co", bound="BatchSegmentation", covariant=True)


@runtime_checkable
class OnlineSegmenter(Protocol[Sample_contra, Point_co]):
    """One stream, a sample at a time; every change point it returns is final (or says otherwise itself)."""

    def feed(self, sample: Sample_contra) -> Sequence[Point_co]:
        """Absorb one sample; return what became known with it."""
        ...

    def finish(self) -> Sequence[Point_co]:
        """End of stream: return everything still held back; a second call returns nothing."""
        ...

    @property
    def state_bytes(self) -> int:
        """Bytes of per-stream state (at least what its arrays and containers hold: vmci_stream.checks)."""
        ...


def run_online(segmenter: OnlineSegmenter[SampleT, PointT], samples: Iterable[SampleT]) -> list[PointT]:
    """Every sample through ``segmenter``, then :meth:`~OnlineSegmenter.finish`: all it returned, in order."""
    out: list[PointT] = []
    for sample in samples:
        out += segmenter.feed(sample)
    return out + list(segmenter.finish())


@runtime_checkable
class BatchSegmentation(Protocol):
    """What a batch segmenter found: per series, its change points ``[0, ..., T - 1]``."""

    @property
    def change_points(self) -> list[list[int]]:
        ...


@runtime_checkable
class BatchSegmenter(Protocol[Series_contra, Result_co]):
    """Several whole series at once (one model may share what it learns across them)."""

    def fit(self, series: Sequence[Series_contra]) -> Result_co:
        """Segment every series; the result lists their change points in the same order (and what else the
        method learnt)."""
        ...
