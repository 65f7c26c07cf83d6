"""What one rig's work costs when it comes as it does in service: a message every 50 ms, the process asleep between.

``vmci bench`` times the engine step back to back, with the caches warm. A live 500 Hz rig instead sends
a message of 25 frames every 50 ms (``frames_per_message``), and between two messages the service sleeps.
On a machine that other work shares (a VM, a controller PC) the caches are someone else's by the time the
next message comes, and the same work then takes several times longer. This measures both, in one
process and with no network: one :class:`~vmci_stream.service.rig_stream.RigStream` fed the embedded
recording's payloads back to back, another fed the same payloads paced in real time, and the same for
the engine step alone (a :class:`~vmci_stream.stream.pipeline.StreamSegmenter` at the segmentation rate).
CPU is this thread's (``time.thread_time_ns``), so the pause itself is not counted.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence

import numpy as np

from vmci_stream.bench.stream_load import LoadSource
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.params import SegmenterParams
from vmci_stream.service.rig_stream import Outcome, RigStream
from vmci_stream.stream.pipeline import StreamSegmenter
from vmci_stream.wire.frames import BATCH_HOLD_S, FrameBatcher, frames_per_message

_RIG = "paced"


def _cpu_us(work: Sequence[Callable[[], object]], period_s: float) -> list[float]:
    """This thread's CPU for each call of ``work``, the calls ``period_s`` apart in real time (0: back to back)."""
    costs = []
    due = time.perf_counter()
    for call in work:
        if period_s:
            due += period_s
            ahead = due - time.perf_counter()
            if ahead > 0:
                time.sleep(ahead)
        started = time.thread_time_ns()
        call()
        costs.append((time.thread_time_ns() - started) / 1e3)
    return costs


def _summary(costs: list[float], per_s: float) -> dict[str, float]:
    return {"p50_us": round(statistics.median(costs), 1), "p90_us": round(float(np.percentile(costs, 90)), 1),
            "mean_us": round(statistics.fmean(costs), 1),
            "cpu_fraction_at_rate": round(statistics.fmean(costs) * per_s / 1e6, 4)}


def paced_costs(*, seconds: float = 12.0, rate_hz: float = 500.0, hold_s: float = BATCH_HOLD_S,
                params: SegmenterParams | None = None) -> dict[str, object]:
    """One rig's payloads and engine steps, back to back and paced as in service; JSON-ready.

    ``seconds`` of stream are measured each way (the paced runs take that long in real time). The two
    payload runs must produce the same segment events (``events_equal``): the pause changes nothing but time.
    ``cpu_fraction_at_rate`` is the mean cost times the calls per second of a live rig: the share of a core
    the segmenter's own thread would take at that cost, before Zenoh's threads and the event loop.

    Examples
    --------
    >>> result = paced_costs(seconds=0.2)
    >>> sorted(result["payload"]), result["events_equal"]
    (['back_to_back', 'paced'], True)
    """
    if not (0 < seconds <= 3600):
        raise ValueError(f"seconds must be in (0, 3600], got {seconds}")
    params = params or SegmenterParams()
    source = LoadSource(rate_hz)
    frames = frames_per_message(rate_hz, hold_s)
    batcher = FrameBatcher(frames)
    payloads = [p for i in range(round(seconds * rate_hz)) if (p := batcher.add(source.payload(_RIG, 0, i)))]
    payloads += [p for p in (batcher.flush(),) if p]
    period_s = frames / rate_hz
    events: dict[str, list[tuple[int, float]]] = {}
    payload_costs: dict[str, list[float]] = {}
    accepted: dict[str, int] = {}
    for name, pause in (("back_to_back", 0.0), ("paced", period_s)):
        stream = RigStream(_RIG, params, HAND_MARKER, rate_hz, run_id=0)
        outcomes: list[Outcome] = []
        payload_costs[name] = _cpu_us(
            [lambda p=p, s=stream, o=outcomes: o.append(s.handle(p, time.perf_counter_ns())) for p in payloads], pause)
        events[name] = [(e.sample_index, e.time_s) for o in outcomes for part in o.in_order() for e in part.events]
        accepted[name] = stream.frames_accepted
    # The engine alone: one sample of the segmentation rate per call, as the message's last frame brings it.
    step = round(rate_hz / params.rate_hz)
    samples = [(i / rate_hz, np.array(source.position_mm(HAND_MARKER, i))) for i in range(0, round(seconds * rate_hz), step)]
    step_costs = {}
    for name, pause in (("back_to_back", 0.0), ("paced", 1.0 / params.rate_hz)):
        segmenter = StreamSegmenter(params, source_rate_hz=params.rate_hz)
        step_costs[name] = _cpu_us([lambda s=s, segmenter=segmenter: segmenter.push(*s) for s in samples], pause)
    payload = {name: _summary(costs, 1.0 / period_s) for name, costs in payload_costs.items()}
    engine = {name: _summary(costs, params.rate_hz) for name, costs in step_costs.items()}
    return {
        "rate_hz": rate_hz, "frames_per_message": frames, "period_s": period_s, "payloads": len(payloads),
        "frames_accepted": accepted,
        "engine_steps": len(samples), "payload": payload, "engine_step": engine,
        "paced_over_back_to_back": {
            "payload_mean": round(payload["paced"]["mean_us"] / payload["back_to_back"]["mean_us"], 2),
            "engine_step_p50": round(engine["paced"]["p50_us"] / engine["back_to_back"]["p50_us"], 2)},
        "events": len(events["paced"]), "events_equal": events["paced"] == events["back_to_back"],
    }
