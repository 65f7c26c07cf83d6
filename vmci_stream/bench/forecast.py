"""What forecasting each segment's end adds to a segmentation step (``vmci bench``'s ``forecast``).

The shared demonstrations go through two :class:`~vmci_stream.stream.pipeline.StreamSegmenter` at 20 Hz, one
forecasting and one not, frame by frame in turn, so that both see the same load and the same caches: the ratio of
their times is measured side by side, in one run.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from vmci_stream.io.qtm_tsv import HAND_MARKER, read_tsv
from vmci_stream.params import SegmenterParams
from vmci_stream.stream.pipeline import ForecastParams, StreamSegmenter


def time_forecasts(dataset: Path, params: SegmenterParams | None = None) -> dict:
    """Per push of a 20 Hz frame (one engine step), the time without and with forecasts, and their ratio; JSON-ready.

    Examples
    --------
    >>> from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration
    >>> import tempfile
    >>> from vmci_stream.io.qtm_tsv import write_tsv
    >>> folder = Path(tempfile.mkdtemp())
    >>> recording, _ = simulate_demonstration(SimulationParams(rate_hz=60.0, reaches=3), seed=0)
    >>> write_tsv(folder / "demo.tsv", recording)
    >>> result = time_forecasts(folder)
    >>> result["events_equal"], result["forecasts"] > 0
    (True, True)
    """
    params = params or SegmenterParams()
    plain_us: list[float] = []
    forecasting_us: list[float] = []
    forecasts = 0
    events_equal = True
    clock = time.perf_counter_ns
    for path in sorted(dataset.glob("*.tsv")):
        recording = read_tsv(path)
        step = max(1, round(recording.rate_hz / params.rate_hz))
        times, hand = recording.time_s[::step], recording.marker(HAND_MARKER)[::step]
        plain = StreamSegmenter(params, source_rate_hz=recording.rate_hz / step)
        forecasting = StreamSegmenter(params, source_rate_hz=recording.rate_hz / step, forecast=ForecastParams())
        for t, position in zip(times.tolist(), hand):
            started = clock()
            without = plain.push(t, position)
            middle = clock()
            with_forecasts = forecasting.push(t, position)
            done = clock()
            plain_us.append((middle - started) / 1e3)
            forecasting_us.append((done - middle) / 1e3)
            forecasts += len(forecasting.forecasts)
            events_equal &= without == with_forecasts
        events_equal &= plain.finish() == forecasting.finish()
    if not plain_us:
        return {"steps": 0}
    plain_times, forecasting_times = np.array(plain_us), np.array(forecasting_us)
    return {
        "steps": int(plain_times.size), "forecasts": forecasts, "events_equal": bool(events_equal),
        "plain_us": {"mean": float(plain_times.mean()), "p50": float(np.median(plain_times))},
        "forecasting_us": {"mean": float(forecasting_times.mean()), "p50": float(np.median(forecasting_times))},
        "forecasting_over_plain_mean": float(forecasting_times.mean() / plain_times.mean()),
    }
