from __future__ import annotations

from vmci_services.harness.stream_bench import run_stream_bench
from vmci_stream.bench.stream_load import next_rig_count
from vmci_stream.service.rig_stream import Samples


async def test_short_single_rig_stream_bench_reports_the_contract_fields() -> None:
    """The report's fields and how they hang together; what the figures are on a machine is for ``vmci bench``
    to say (this machine's load is not the test's business)."""
    result = await run_stream_bench(duration_s=3.0, search_rigs=False, idle_s=0.5)
    stream = result["stream"]
    assert isinstance(stream, dict)
    assert stream["rate_hz"] == 500.0 and stream["frames"] == 1500 and stream["dropped"] == 0
    assert set(stream["latency_ms"]) >= {"p50", "p99", "max"}
    latency = stream["frame_latency_ms"]
    assert latency["count"] == 1501 and 0 < latency["p50"] <= latency["p99"] <= latency["max"]
    assert "max_rigs_without_drops" in stream and 0 < stream["idle_cpu_fraction"] < 1


def test_rig_search_doubles_then_bisects_to_within_ten_percent() -> None:
    capacity, tried = 37, {}
    count = next_rig_count(tried, 64)
    while count is not None:
        tried[count] = count <= capacity
        count = next_rig_count(tried, 64)
    best = max(n for n, ok in tried.items() if ok)
    worst = min(n for n, ok in tried.items() if not ok)
    assert best <= capacity < worst and worst - best <= max(1, best // 10)
    assert next_rig_count({1: True, 2: True}, 2) is None


def test_samples_stay_bounded_and_representative() -> None:
    samples = Samples(scale=1e-3, limit=1000)
    for interval in range(10):
        for value in range(1000):
            samples.add(value)
        summary = samples.take()
        assert summary.count == 1000 and summary.max == 0.999
    values = samples.run_values()
    assert len(values) <= 1000 and abs(sorted(values)[len(values) // 2] - 0.5) < 0.01
