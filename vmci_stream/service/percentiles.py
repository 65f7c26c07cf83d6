"""Percentile summaries (p50, p99, max) of latencies and processing times, as the metrics and reports carry them."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vmci_stream.wire.messages import Percentiles


def percentiles(values: Sequence[float] | np.ndarray, scale: float = 1.0) -> Percentiles:
    """p50, p99 and max of ``values`` times ``scale`` (only the count when there is none)."""
    if len(values) == 0:
        return Percentiles(count=0)
    array = np.asarray(values, dtype=np.float64) * scale
    p50, p99 = np.percentile(array, [50, 99])
    return Percentiles(count=len(array), p50=float(p50), p99=float(p99), max=float(array.max()))
