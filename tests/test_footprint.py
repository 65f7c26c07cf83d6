"""The serving path's footprint: closed forms instead of scipy, nothing heavy loaded, waking on data."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh
from scipy import signal, special

from service_helpers import LoopbackSessions, Lines, until, wait_for
from vmci_services.transport.queues import FrameQueue
from vmci_services.transport.zenoh_config import free_loopback_endpoint, wait_listening
from vmci_stream.model.evidence import log_multivariate_gamma
from vmci_stream.stream.pipeline import SegmenterParams
from vmci_stream.stream.signal import butterworth_low_pass, step_steady_state
from vmci_stream.wire.messages import Metrics, decode_message

RATES_HZ = [40.0, 60.0, 100.0, 120.0, 200.0, 250.0, 300.0, 500.0, 1000.0, 2000.0, 10_000.0, 100_000.0]


@pytest.mark.parametrize("rate_hz", RATES_HZ)
def test_closed_form_butterworth_and_its_steady_state_equal_scipy(rate_hz: float) -> None:
    sos = signal.butter(2, 8.0, fs=rate_hz, output="sos")
    b0, b1, b2, a1, a2 = butterworth_low_pass(8.0, rate_hz)
    ours = np.array([b0, b1, b2, a1, a2, *step_steady_state(b0, b1, b2, a1, a2)])
    theirs = np.array([*sos[0, :3], *sos[0, 4:], *signal.sosfilt_zi(sos)[0]])
    # scipy goes through poles and zeros; the two roundings agree to a few ulps up to 1 kHz, and to 1e-9
    # relative at 100 kHz, where the cut-off is 1e-4 of the rate and b0 is 6e-8.
    tolerance = 1e-13 if rate_hz <= 1000.0 else 1e-9
    np.testing.assert_allclose(ours, theirs, rtol=tolerance, atol=0.0)


def test_butterworth_refuses_a_cut_off_at_or_above_nyquist() -> None:
    from vmci_stream.errors import InputError

    with pytest.raises(InputError, match="half the rate"):
        butterworth_low_pass(8.0, 16.0)


@pytest.mark.parametrize("d", [1, 3])
def test_log_multivariate_gamma_from_math_lgamma_equals_scipy(d: int) -> None:
    a = np.linspace(1.5, 5000.0, 20001)
    theirs = d * (d - 1) / 4 * np.log(np.pi) + sum(special.gammaln(a + (1 - i) / 2) for i in range(1, d + 1))
    np.testing.assert_allclose(log_multivariate_gamma(a, d), theirs, rtol=1e-11, atol=1e-13)
    scalar = d * (d - 1) / 4 * np.log(np.pi) + sum(special.gammaln(2.5 + (1 - i) / 2) for i in range(1, d + 1))
    assert float(log_multivariate_gamma(2.5, d)) == pytest.approx(float(scalar), rel=1e-12)  # scalars work too


def test_serve_process_loads_no_scipy_matplotlib_pydantic_ssl_or_numpy_random_while_it_segments(
    sessions: LoopbackSessions,
) -> None:
    """``-X importtime`` reports every import the process makes, lazy ones while frames flow included.
    pydantic is ~15 MB of RSS and ~100 ms of start-up: the messages and the configuration are msgspec's.
    Python's ssl (4.7 MB) is kept out: Zenoh does its own TLS; so is numpy.random."""
    endpoint = free_loopback_endpoint()
    serve = subprocess.Popen([sys.executable, "-X", "importtime", "-m", "vmci_services.cli", "serve",
                              "--listen", endpoint], stderr=subprocess.PIPE, text=True)
    log = Lines(serve.stderr)  # read all along: -X importtime alone writes tens of kilobytes
    rigs = {"r000", "r001"}  # the publisher's two rigs
    ended: set[str] = set()

    def on_metrics(sample: zenoh.Sample) -> None:
        metrics = decode_message(sample.payload.to_bytes())
        if isinstance(metrics, Metrics) and metrics.epoch >= 1:  # published after the rig's stream ended
            ended.add(metrics.rig)

    try:
        wait_listening(endpoint, 30.0, check=lambda: serve.poll() is None or pytest.fail("vmci serve exited"))
        sessions(connect=[endpoint]).declare_subscriber("vmci/*/metrics", on_metrics)
        published = subprocess.run(
            [sys.executable, "-m", "vmci_services.harness.stream_bench", "--publish", endpoint, "--rigs", "2", "--rate", "500",
             "--duration", "3", "--prefix", "vmci"], capture_output=True, text=True, timeout=120)
        assert published.returncode == 0, f"publisher failed: {published.stderr[-500:]}"
        # The metrics timer's turns after the last frame: what they import is in the report too.
        wait_for(lambda: ended >= rigs, 60, what="metrics of both rigs after their streams ended")
    finally:
        serve.terminate()
        serve.wait(timeout=30)
    lines = log.join()
    imported = {line.split("|")[-1].strip() for line in lines if line.startswith("import time:")}
    assert "vmci_stream.stream.pipeline" in imported and "numpy.linalg" in imported, "the segmenter never ran"
    # ssl's refused import is listed too; _ssl is the module that loads OpenSSL. numpy.random is 6.7 MB for the
    # one uniform a step draws (vmci_stream.model.pcg64 draws it).
    heavy = sorted(m for m in imported if m.split(".")[0] in ("scipy", "matplotlib", "pydantic", "pydantic_core",
                                                              "_ssl") or m.startswith("numpy.random"))
    assert heavy == [], f"vmci serve imported {heavy[:5]}"
    assert any("end of stream" in line for line in lines), "the frames did not reach the service"


async def test_frame_queue_wakes_on_the_doorbell_at_rest_and_polls_under_load(sessions: LoopbackSessions) -> None:
    """At rest a frame wakes the sleeping loop through the doorbell (the idle timer is an hour: nothing else
    could); under load the queue polls and loses nothing; quiet again, the doorbell comes back."""
    session = sessions([free_loopback_endpoint()], [])
    queue = FrameQueue(session, ["t/*/frames"], 1000, busy_frames_per_s=400.0, idle_wake_s=3600.0)
    publisher = session.declare_publisher("t/a/frames")
    try:
        assert not queue.polling
        # At rest: one frame wakes the sleeping loop at once, not after idle_wake_s.
        waiting = asyncio.create_task(queue.next_batch(10))
        # FrameQueue says nowhere else that the loop sleeps: this is the flag its doorbell reads.
        await until(lambda: queue._sleeping, what="the loop asleep on the doorbell")
        publisher.put(b"one")
        batch = await asyncio.wait_for(waiting, 30.0)
        assert [payload for _, payload, _ in batch] == [b"one"]
        # Under load (here above 400 frames/s): the doorbell goes, the loop polls; nothing is lost.
        taken = 0
        for i in range(1500):
            publisher.put(b"x")
            if i % 10 == 0:
                taken += len(await queue.next_batch(1000, 1.0))
                await asyncio.sleep(0.005)  # the load's pace (about 1000 frames/s), not a wait for anything
        assert queue.polling
        # Quiet again: the doorbell comes back once a rate window has seen less than half the threshold.
        loop = asyncio.get_running_loop()
        deadline = loop.time() + 30.0
        while queue.polling:
            assert loop.time() < deadline, "the doorbell did not come back within 30 s of quiet"
            taken += len(await queue.next_batch(1000, 0.01))
        assert taken == 1500
    finally:
        publisher.undeclare()
        queue.undeclare()


def test_paced_costs_pace_in_real_time_and_change_no_event() -> None:
    """The paced run sleeps between payloads as a live rig's service does; the pause changes only the time."""
    from vmci_stream.bench.paced import paced_costs

    started = time.perf_counter()
    result = paced_costs(seconds=1.5)
    # The paced runs wait for each call's due time, one period after the last one's: they take at least their
    # calls' periods in real time (a lower bound that load only makes longer, not a timing of this machine).
    paced_s = result["payloads"] * result["period_s"] + result["engine_steps"] / SegmenterParams().rate_hz
    assert time.perf_counter() - started >= paced_s
    assert result["frames_accepted"] == {"back_to_back": 750, "paced": 750}
    assert result["frames_per_message"] == 25 and 30 <= result["payloads"] <= 32  # the first alone, the rest by 25
    assert result["engine_steps"] == 30
    assert result["events_equal"] is True
    for part in ("payload", "engine_step"):
        for run in result[part].values():
            assert 0 < run["p50_us"] <= run["p90_us"] and run["mean_us"] > 0
