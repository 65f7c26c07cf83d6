"""What the segmenter emits: change points, in the user's words."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

ChangePointStatus = Literal["final", "tentative", "retracted"]


@dataclass(frozen=True, slots=True)
class ChangePoint:
    """A boundary between two building blocks, as decided by the online segmenter.

    Indices count samples of the segmentation-rate stream (e.g. 20 Hz) from
    the first sample the segmenter received; times are stream seconds.
    The change point starts a new segment at ``sample_index``; the segment it
    closes is ``[segment_start_index, sample_index)``.
    """

    status: ChangePointStatus
    sample_index: int
    time_s: float
    segment_start_index: int
    segment_start_s: float
    centre: int
    """Winning speed-model centre of the closed segment (1, 2, 3 = 1/4, 1/2, 3/4 of its span; 0 for MCI)."""
    posterior: float
    """Posterior probability of the winning centre among the alive hypotheses for that segment."""
    emitted_at_s: float
    """Stream time of the sample whose arrival made this decision."""
    forced: bool = False
    """True when nothing settled within the maximum segment length and the MAP chain was forced."""

    @property
    def detection_delay_s(self) -> float:
        return self.emitted_at_s - self.time_s


@dataclass(frozen=True, slots=True)
class EndForecast:
    """When the open building block will end, forecast once its speed peak has passed (docs/design.md §5.1).

    Issued at a segmentation step from the samples up to and including ``sample_index`` (stream time
    ``issued_at_s``) and nothing later. The interval ``[lower_s, upper_s]`` holds the end with probability
    ``probability`` (calibrated on labelled demonstrations, not guaranteed on every subject).
    """

    sample_index: int
    """The newest sample the forecast used: it is issued at that sample."""
    issued_at_s: float
    """Stream time of that sample."""
    segment_start_index: int
    segment_start_s: float
    """Where the open building block began (its slowest sample near the MAP's newest change point)."""
    peak_s: float
    """Stream time of the block's fastest sample so far (the peak that has passed)."""
    end_s: float
    """The forecast end: the posterior mean of where the block's speed bell returns to rest."""
    lower_s: float
    upper_s: float
    probability: float
    """How often the interval ``[lower_s, upper_s]`` should hold the end (0.8)."""
