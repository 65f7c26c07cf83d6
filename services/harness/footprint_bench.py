"""Footprint benchmark (``vmci bench --footprint``): what ``vmci serve`` costs a small computer.

Each figure is measured on a real ``vmci serve`` process (``python -m vmci_services.cli serve``) fed over
loopback Zenoh by a separate publisher process sending 500 Hz frames in real time as each code's sources
do (this code's ``frames_per_message`` frames per message; the baseline's one):
start-up to the first log line, idle RSS and CPU, RSS and CPU with 1 and with 8 rigs after
``seconds``, and the engine step (``vmci bench``'s shared-demos run at 20 Hz). With ``--baseline PYTHON``
every figure is also measured for the interpreter of another checkout (the code before a change), in
the same run and interleaved with this one, so that the ratios hold on a machine whose speed drifts.
A bare Zenoh subscriber fed the same single rig gives the floor that no segmenter code can go below, and
``paced_in_process`` (this code only) what one rig's payloads and engine steps cost when they come 50 ms apart,
as in service, against back to back (:mod:`vmci_stream.bench.paced`): where the service's CPU per rig goes.
"""

from __future__ import annotations

import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

from vmci_services.harness.stream_bench import PUBLISHER_SLACK_S
from vmci_services.transport.zenoh_config import free_loopback_endpoint, session_config
from vmci_stream.bench.paced import paced_costs
from vmci_stream.bench.soak import rss_bytes
from vmci_stream.wire.frames import BATCH_HOLD_S

_PREFIX = "vmci"
READY_LINE = "segmenting"
"""``vmci serve`` logs this once its subscribers are declared: the moment it is ready for frames."""
_CLOCK_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
ENGINE_ROUNDS = 5
"""Rounds of the engine-step run per interpreter, interleaved. Other work on the machine only ever slows a
round down, so the fastest round (``p50_us_best``) is the steadiest figure; the median is reported beside it."""
PACED_S = 12.0
"""Stream seconds of the in-process paced run (:func:`~vmci_stream.bench.paced.paced_costs`), each way."""
_SETTLE_S = 2.0
"""CPU is counted from this long after the publisher starts (past its start-up and the service's first rig)."""


# ---------------------------------------------------------------- one process, seen from /proc
def _cpu_ticks(stat: str) -> int:
    fields = stat.rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (all its threads) so far."""
    return _cpu_ticks(Path(f"/proc/{pid}/stat").read_text()) * _CLOCK_TICK_S


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds so far of a process's threads, summed by thread name (Python's main thread has the interpreter's name,
    Zenoh's runtimes ``rx-0``, ``tx-0``, ``acc-0``, ..., Python callbacks ``Thread-N (pyo3-closure)``)."""
    by_name: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            stat = (task / "stat").read_text()
        except FileNotFoundError:  # the thread ended meanwhile
            continue
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        by_name[name] = by_name.get(name, 0.0) + _cpu_ticks(stat) * _CLOCK_TICK_S
    return by_name


class ServiceProcess:
    """``vmci serve`` of a given interpreter on a fresh loopback endpoint, with its start-up time."""

    def __init__(self, python: str, wrap: list[str], timeout_s: float = 30.0) -> None:
        self.endpoint = free_loopback_endpoint()
        started = time.perf_counter()
        self.process = subprocess.Popen(
            [*wrap, python, "-m", "vmci_services.cli", "serve", "--listen", self.endpoint],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=tempfile.gettempdir())
        self._ready = threading.Event()
        self.log: list[str] = []
        threading.Thread(target=self._read_log, daemon=True).start()
        if not self._ready.wait(timeout_s):
            self.stop()
            raise RuntimeError(f"{python} -m vmci_services.cli serve logged no {READY_LINE!r} line within "
                               f"{timeout_s:g} s; its log: {self.log[-5:]}")
        self.start_to_ready_s = time.perf_counter() - started

    def _read_log(self) -> None:
        assert self.process.stderr is not None
        for line in self.process.stderr:
            self.log.append(line.rstrip())
            if READY_LINE in line:
                self._ready.set()

    @property
    def pid(self) -> int:
        return self.process.pid

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


def _publish(endpoint: str, rigs: int, seconds: float, hold_s: float) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "vmci_services.harness.stream_bench", "--publish", endpoint, "--rigs", str(rigs),
         "--rate", "500", "--duration", str(seconds), "--prefix", _PREFIX, "--hold", str(hold_s)],
        stdout=subprocess.PIPE, text=True)


def _under_load(pid: int, endpoint: str, rigs: int, seconds: float, hold_s: float = BATCH_HOLD_S) -> dict[str, float]:
    """CPU fraction of one core and RSS of process ``pid`` while ``rigs`` 500 Hz rigs stream for ``seconds``,
    their frames held up to ``hold_s`` to go several per message (0: each alone)."""
    publisher = _publish(endpoint, rigs, seconds, hold_s)
    time.sleep(_SETTLE_S)
    cpu_before, threads_before, wall_before = cpu_s(pid), thread_cpu_s(pid), time.perf_counter()
    out, _ = publisher.communicate(timeout=seconds + 60)
    cpu, wall = cpu_s(pid) - cpu_before, time.perf_counter() - wall_before
    threads = {name: (total - threads_before.get(name, 0.0)) / wall for name, total in thread_cpu_s(pid).items()}
    if publisher.returncode != 0:
        raise RuntimeError(f"publisher of {rigs} rigs failed with exit code {publisher.returncode}")
    sent = json.loads(out.strip().splitlines()[-1])
    fraction = cpu / wall
    return {"rigs": rigs, "cpu_fraction": round(fraction, 4), "cpu_fraction_per_rig": round(fraction / rigs, 4),
            "rss_mb": round(rss_bytes(pid) / 1e6, 1), "published": sent["published"],
            "frames_per_message": sent["frames_per_message"],
            "cpu_fraction_by_thread": {name: round(share, 4) for name, share in
                                       sorted(threads.items(), key=lambda item: -item[1]) if share >= 5e-4},
            "publisher_kept_pace": sent["wall_s"] <= seconds + PUBLISHER_SLACK_S}


# ---------------------------------------------------------------- one interpreter's figures
def _start_to_ready_s(python: str, wrap: list[str]) -> float:
    service = ServiceProcess(python, wrap)
    service.stop()
    return service.start_to_ready_s


def _idle_and_one_rig(python: str, wrap: list[str], seconds: float, idle_s: float,
                      hold_s: float) -> dict[str, object]:
    service = ServiceProcess(python, wrap)
    try:
        time.sleep(1.0)
        idle_rss = rss_bytes(service.pid) / 1e6
        cpu_before = cpu_s(service.pid)
        time.sleep(idle_s)
        idle_cpu = (cpu_s(service.pid) - cpu_before) / idle_s
        return {"idle_rss_mb": round(idle_rss, 1), "idle_cpu_fraction": round(idle_cpu, 4),
                "one_rig": _under_load(service.pid, service.endpoint, 1, seconds, hold_s)}
    finally:
        service.stop()


def _eight_rigs(python: str, wrap: list[str], seconds: float, hold_s: float) -> dict[str, object]:
    service = ServiceProcess(python, wrap)
    try:
        return {"eight_rigs": _under_load(service.pid, service.endpoint, 8, seconds, hold_s)}
    finally:
        service.stop()


def _engine_step(python: str, dataset: Path) -> dict[str, float]:
    """``vmci bench``'s per-sample time on the shared demos at 20 Hz, run by ``python``."""
    with tempfile.TemporaryDirectory() as folder:
        result = Path(folder) / "bench.json"
        subprocess.run([python, "-m", "vmci_services.cli", "bench", "--dataset", str(dataset), "--hours", "0.01",
                        "--json", str(result)], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                       cwd=folder)
        run = json.loads(result.read_text())["runs"][0]
    return {"p50_us": round(run["per_sample_us"]["p50"], 1), "p99_us": round(run["per_sample_us"]["p99"], 1),
            "change_points": run["change_points"]}


def bare_subscriber(endpoint: str) -> None:
    """A Zenoh session with one ring-channel subscriber on every rig's frames, taking every sample: the floor."""
    import zenoh

    session = zenoh.open(session_config([endpoint], [], timestamping=True))
    subscriber = session.declare_subscriber(f"{_PREFIX}/*/frames", zenoh.handlers.RingChannel(4096))
    print(READY_LINE, file=sys.stderr, flush=True)
    try:
        for _ in subscriber:  # blocks in Rust between samples, as a consumer woken on data would
            pass
    finally:
        session.close()


def _bare_floor(seconds: float, batch_hold_s: float) -> dict[str, float]:
    endpoint = free_loopback_endpoint()
    process = subprocess.Popen([sys.executable, "-m", "vmci_services.harness.footprint_bench", "--bare-subscriber", endpoint],
                               stderr=subprocess.PIPE, text=True)
    try:
        assert process.stderr is not None
        process.stderr.readline()
        time.sleep(0.5)
        return _under_load(process.pid, endpoint, 1, seconds, batch_hold_s)
    finally:
        process.kill()
        process.wait()


def run_footprint_bench(
    *, dataset: Path, baseline: str | None = None, seconds: float = 60.0, idle_s: float = 5.0, starts: int = 3,
    wrap: str = "", batch_hold_s: float = BATCH_HOLD_S, progress: Callable[[str], None] = lambda line: None,
) -> dict[str, object]:
    """Every footprint figure for this code and, with ``baseline`` (an interpreter), for that code too.

    ``wrap`` is a command line that runs the service in a budget and then execs it (same process), e.g.
    ``"taskset -c 1"`` or ``"systemd-run --scope -p MemoryMax=80M -p CPUQuota=10%"``. ``batch_hold_s`` is how
    long this code's rigs hold a frame to send it with later ones (the baseline's send each alone).
    """
    prefix = shlex.split(wrap)
    pythons = {"this": sys.executable, **({"baseline": baseline} if baseline else {})}
    figures: dict[str, dict[str, object]] = {name: {"python": python} for name, python in pythons.items()}
    steps: dict[str, list[dict[str, float]]] = {name: [] for name in pythons}
    for round_ in range(ENGINE_ROUNDS):  # interleaved: a slow spell of the machine hits both codes alike
        for name, python in pythons.items():
            progress(f"{name}: engine step, round {round_ + 1} of {ENGINE_ROUNDS}")
            steps[name].append(_engine_step(python, dataset))
    for name in pythons:
        figures[name]["engine_step"] = {
            "p50_us": statistics.median(s["p50_us"] for s in steps[name]),
            "p50_us_best": min(s["p50_us"] for s in steps[name]),
            "p99_us": statistics.median(s["p99_us"] for s in steps[name]),
            "p99_us_best": min(s["p99_us"] for s in steps[name]),
            "change_points": sorted({s["change_points"] for s in steps[name]}),
        }
    # Each phase for every interpreter before the next phase: a slow spell of the machine hits both alike.
    start_times: dict[str, list[float]] = {name: [] for name in pythons}
    for _ in range(starts):
        for name, python in pythons.items():
            start_times[name].append(_start_to_ready_s(python, prefix))
    for name in pythons:
        figures[name]["start_to_ready_s"] = round(statistics.median(start_times[name]), 3)
    # The code before several frames per message read one frame per payload: its rigs send each frame alone.
    holds = {"this": batch_hold_s, "baseline": 0.0}
    for name, python in pythons.items():
        progress(f"{name}: idle {idle_s:g} s, then 1 rig for {seconds:g} s")
        figures[name].update(_idle_and_one_rig(python, prefix, seconds, idle_s, holds[name]))
    for name, python in pythons.items():
        progress(f"{name}: 8 rigs for {seconds:g} s")
        figures[name].update(_eight_rigs(python, prefix, seconds, holds[name]))
        progress(f"{name}: {json.dumps(figures[name])}")
    progress(f"bare Zenoh subscriber, 1 rig for {seconds:g} s")
    floor = _bare_floor(seconds, batch_hold_s)
    progress(f"this code in-process: one rig's payloads and engine steps back to back and paced, {PACED_S:g} s each")
    result: dict[str, object] = {"footprint": figures, "bare_zenoh_subscriber_one_rig": floor,
                                 "paced_in_process": paced_costs(seconds=PACED_S, hold_s=batch_hold_s),
                                 "seconds": seconds, "rate_hz": 500.0, "service_wrapped_in": wrap,
                                 "batch_hold_s": batch_hold_s}
    if baseline:
        result["ratios_this_over_baseline"] = _ratios(figures["this"], figures["baseline"])
    return result


def _ratios(this: dict[str, object], baseline: dict[str, object]) -> dict[str, float | None]:
    def ratio(a: float, b: float) -> float | None:
        return round(a / b, 3) if b else None

    pairs = {
        "start_to_ready_s": (this["start_to_ready_s"], baseline["start_to_ready_s"]),
        "idle_rss_mb": (this["idle_rss_mb"], baseline["idle_rss_mb"]),
        "one_rig_cpu_fraction": (this["one_rig"]["cpu_fraction"], baseline["one_rig"]["cpu_fraction"]),  # type: ignore[index]
        "eight_rigs_cpu_fraction": (this["eight_rigs"]["cpu_fraction"], baseline["eight_rigs"]["cpu_fraction"]),  # type: ignore[index]
        "one_rig_rss_mb": (this["one_rig"]["rss_mb"], baseline["one_rig"]["rss_mb"]),  # type: ignore[index]
        "eight_rigs_rss_mb": (this["eight_rigs"]["rss_mb"], baseline["eight_rigs"]["rss_mb"]),  # type: ignore[index]
        "engine_step_p50_us": (this["engine_step"]["p50_us"], baseline["engine_step"]["p50_us"]),  # type: ignore[index]
        "engine_step_p50_us_best": (this["engine_step"]["p50_us_best"],  # type: ignore[index]
                                    baseline["engine_step"]["p50_us_best"]),  # type: ignore[index]
        "engine_step_p99_us": (this["engine_step"]["p99_us"], baseline["engine_step"]["p99_us"]),  # type: ignore[index]
    }
    return {name: ratio(float(a), float(b)) for name, (a, b) in pairs.items()}


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--bare-subscriber":
        bare_subscriber(sys.argv[2])
    else:
        raise SystemExit("usage: vmci bench --footprint [--baseline PYTHON] [--seconds S]")
