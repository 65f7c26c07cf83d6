"""Stream benchmark: 500 Hz rigs in real time through Zenoh into one segmenter process.

The segmenter service runs in this process, exactly as ``vmci serve`` runs
it; the frames come from a separate publisher process (``--publish``), paced
in real time, over loopback TCP. First one rig for ``duration_s``
(drops, latencies, where the time goes), then the largest number of
concurrent rigs the process sustains: zero drops, every frame processed, and
no queue building up in the steady state (see ``SUSTAINED_STEADY_P99_MS``).
``vmci bench --stream`` calls :func:`run_stream_bench`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypedDict

import msgspec
import zenoh

from vmci_services.programs.serve import SegmenterService
from vmci_services.transport import encodings
from vmci_services.transport.zenoh_config import free_loopback_endpoint, session_config, wait_matched
from vmci_stream.bench.stream_load import LoadSource, difference, merged_percentiles, next_rig_count, per_frame
from vmci_stream.service.config import ServiceConfig
from vmci_stream.service.percentiles import percentiles
from vmci_stream.wire.frames import BATCH_HOLD_S, FrameBatcher, frames_per_message
from vmci_stream.wire.messages import EndOfStream, Percentiles, SegmentEvent, decode_message, encode_message

SUSTAINED_BACKLOG_S = 1.0
PUBLISHER_SLACK_S = 0.5
"""A trial counts only if the publisher kept real time (its run at most this much longer than planned):
beyond that the machine, not the segmenter, set the rate."""
SUSTAINED_STEADY_P99_MS = 50.0
STEADY_AFTER_S = 10.0
"""A rig count is sustained when no frame is dropped, the backlog left when the publisher stops is
processed within ``SUSTAINED_BACKLOG_S``, and in the steady state (frames from ``STEADY_AFTER_S``
into the trial) the frame arrival-to-processed p99 stays under ``SUSTAINED_STEADY_P99_MS`` beyond the longest
a frame was held at the source to go with later ones (a frame's latency counts from when it would have
arrived alone: see ``RigStream.handle``): a queue
that keeps growing (a segmenter falling behind on average) would drop frames in a longer run even
when a short trial shows none. Every rig starts in the same frame (as after a restart of the
service). With the warm-up priors (``priors="warmup"``) all finish their 5 s warm-up together and
catch up its samples at once: a one-off backlog of up to a second of frames, which the 5 s after it
give time to absorb; the default physical priors have no warm-up."""
RIG_TRIAL_S = 15.0
_PREFIX = "bench"


# ---------------------------------------------------------------- publisher process
def publish(endpoint: str, rigs: int, rate_hz: float, duration_s: float, prefix: str = _PREFIX,
            hold_s: float = BATCH_HOLD_S) -> dict[str, float]:
    """Publish ``rigs`` rigs at ``rate_hz`` for ``duration_s`` in real time on ``<prefix>/<rig>/frames``, frames
    spread over each period, each rig's frames sent as a source holding them up to ``hold_s`` does
    (:func:`~vmci_stream.wire.frames.frames_per_message` frames per message)."""
    source = LoadSource(rate_hz)
    session = zenoh.open(session_config([], [endpoint]))
    names = [f"r{k:03d}" for k in range(rigs)]
    publishers = [session.declare_publisher(f"{prefix}/{name}/frames",
                                            congestion_control=zenoh.CongestionControl.BLOCK) for name in names]
    try:
        if not asyncio.run(wait_matched(publishers, 15.0)):
            raise SystemExit("publisher: no subscriber")
        frames = int(duration_s * rate_hz)
        batchers = [FrameBatcher(frames_per_message(rate_hz, hold_s)) for _ in names]
        period = 1.0 / rate_hz
        slot = period / rigs
        start = time.perf_counter() + 0.05
        max_lag = 0.0
        for i in range(frames):
            for k, publisher in enumerate(publishers):
                due = start + i * period + k * slot
                ahead = due - time.perf_counter()
                if ahead > 2e-4:
                    time.sleep(ahead)
                else:
                    max_lag = max(max_lag, -ahead)
                payload = batchers[k].add(source.payload(names[k], k, i))
                if payload is not None:
                    publisher.put(payload, encoding=encodings.FRAME)
        wall = time.perf_counter() - start
        for name, publisher, batcher in zip(names, publishers, batchers):
            if (payload := batcher.flush()) is not None:
                publisher.put(payload, encoding=encodings.FRAME)
            publisher.put(encode_message(EndOfStream(rig=name, frames=frames)), encoding=encodings.JSON)
        return {"published": frames * rigs, "wall_s": wall, "max_lag_ms": max_lag * 1e3,
                "frames_per_message": batchers[0].frames}
    finally:
        for publisher in publishers:
            publisher.undeclare()
        session.close()


def _held_ms(frames_per_message: int, rate_hz: float) -> float:
    """The longest a frame waits at its source for the rest of its message."""
    return 1000.0 * (frames_per_message - 1) / rate_hz


# ---------------------------------------------------------------- one trial
Rounded = dict[str, float | int | None]
"""A :class:`Percentiles` as plain values, rounded (``_rounded``)."""


class Trial(TypedDict):
    """What one trial measured: a row of the report's ``rig_trials``."""

    rigs: int
    rate_hz: float
    duration_s: float
    frames: int
    published: int
    frames_per_message: int
    dropped: int
    rejected: int
    service_refused: dict[str, int]
    sustained: bool
    backlog_s: float
    publisher_max_lag_ms: float
    publisher_wall_s: float
    publisher_kept_pace: bool
    latency_ms: Rounded
    latency_after_warmup_ms: Rounded
    frame_latency_ms: Rounded
    frame_latency_steady_ms: Rounded
    processing_us: Rounded
    cpu: dict[str, float | None]
    events: int


async def _trial(rigs: int, rate_hz: float, duration_s: float) -> Trial:
    endpoint = free_loopback_endpoint()
    # The service's defaults (queue, metrics every second) but admission: every rig of a trial starts at once,
    # and at the default 50 new rigs a second the 51st's first frames were refused. The drill measures admission.
    config = ServiceConfig(key_prefix=_PREFIX, new_rigs_per_s=10_000)
    session = zenoh.open(session_config([endpoint], [], timestamping=True))
    service = SegmenterService(session, config)
    events: list[SegmentEvent] = []
    # As a consumer sees them (list.append is atomic: the callback may run on any Zenoh thread).
    listener = session.declare_subscriber(f"{_PREFIX}/*/segments", lambda sample: _keep_event(sample, events))
    task = asyncio.create_task(service.run())
    try:
        await service.ready.wait()
        cpu_before, wall_before = time.process_time(), time.perf_counter()
        publisher = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "vmci_services.harness.stream_bench", "--publish", endpoint, "--rigs", str(rigs),
            "--rate", str(rate_hz), "--duration", str(duration_s), stdout=asyncio.subprocess.PIPE)
        out, _ = await asyncio.wait_for(publisher.communicate(), duration_s + 60)
        if publisher.returncode != 0:
            raise RuntimeError(f"publisher failed with exit code {publisher.returncode}")
        sent = json.loads(out.decode().strip().splitlines()[-1])
        publisher_done = time.perf_counter()
        deadline = publisher_done + 10.0
        while (sum(s.frames_in for s in service.streams.values()) < sent["published"] + rigs
               and service.dropped == 0 and time.perf_counter() < deadline):
            await asyncio.sleep(0.005)
        backlog_s = time.perf_counter() - publisher_done
        cpu, wall = time.process_time() - cpu_before, time.perf_counter() - wall_before
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        listener.undeclare()
        session.close()
    streams = list(service.streams.values())
    accepted = sum(s.frames_accepted for s in streams)
    dropped = service.dropped
    processing = merged_percentiles([s.processing_us.run_values() for s in streams])
    frame_latency = merged_percentiles([s.frame_latency_ms.run_values() for s in streams])
    skip = int(min(STEADY_AFTER_S, duration_s / 2) * rate_hz)
    steady_latency = merged_percentiles([s.frame_latency_ms.run_values()[skip:] for s in streams])
    warm_up_s = config.segmenter.warmup_s if config.segmenter.priors == "warmup" else 0.0
    steady_events = percentiles([e.processing_latency_ms for e in events if e.emitted_at_s > warm_up_s + 1.0])
    event_latency = merged_percentiles([s.latency_ms.run_values() for s in streams])
    rejected = sum(sum(s.rejected.values()) for s in streams)
    publisher_kept_pace = sent["wall_s"] <= duration_s + PUBLISHER_SLACK_S
    sustained = (dropped == 0 and rejected == 0 and not service.refused and accepted == sent["published"]
                 and publisher_kept_pace
                 and backlog_s <= SUSTAINED_BACKLOG_S
                 and steady_latency.p99 is not None
                 and steady_latency.p99 < SUSTAINED_STEADY_P99_MS + _held_ms(sent["frames_per_message"], rate_hz))
    mean_processing = per_frame(sum(sum(s.processing_us.run_values()) for s in streams),
                                sum(len(s.processing_us.run_values()) for s in streams))
    return {
        "rigs": rigs, "rate_hz": rate_hz, "duration_s": duration_s, "frames": accepted, "published": sent["published"],
        "frames_per_message": sent["frames_per_message"],
        "dropped": dropped, "rejected": rejected, "service_refused": dict(service.refused), "sustained": sustained,
        "backlog_s": round(backlog_s, 3),
        "publisher_max_lag_ms": sent["max_lag_ms"], "publisher_wall_s": round(sent["wall_s"], 3),
        "publisher_kept_pace": publisher_kept_pace,
        "latency_ms": _rounded(event_latency), "latency_after_warmup_ms": _rounded(steady_events),
        "frame_latency_ms": _rounded(frame_latency),
        "frame_latency_steady_ms": _rounded(steady_latency),
        "processing_us": _rounded(processing),
        "cpu": {
            "segmenter_process_cpu_s": cpu, "wall_s": wall,
            "cpu_us_per_frame": per_frame(cpu * 1e6, accepted),
            "segmenter_us_per_frame": mean_processing,
            "zenoh_and_bridge_us_per_frame": difference(per_frame(cpu * 1e6, accepted), mean_processing),
        },
        "events": event_latency.count,
    }


async def _idle_cpu_fraction(seconds: float) -> float:
    """CPU the service takes, as a fraction of one core, while no frame comes."""
    session = zenoh.open(session_config([free_loopback_endpoint()], [], timestamping=True))
    service = SegmenterService(session, ServiceConfig(key_prefix=_PREFIX))
    task = asyncio.create_task(service.run())
    try:
        await service.ready.wait()
        await asyncio.sleep(0.2)  # past the start-up
        cpu_before = time.process_time()
        await asyncio.sleep(seconds)
        return (time.process_time() - cpu_before) / seconds
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        session.close()


def _keep_event(sample: zenoh.Sample, events: list[SegmentEvent]) -> None:
    message = decode_message(sample.payload.to_bytes())
    if isinstance(message, SegmentEvent):
        events.append(message)


def _rounded(summary: Percentiles) -> Rounded:
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in msgspec.structs.asdict(summary).items()}


# ---------------------------------------------------------------- the benchmark
async def run_stream_bench(
    *, rate_hz: float = 500.0, duration_s: float = 30.0, rig_trial_s: float = RIG_TRIAL_S, max_rigs: int = 128,
    search_rigs: bool = True, idle_s: float = 3.0, progress: Callable[[str], None] | None = None,
) -> dict[str, object]:
    """One rig for ``duration_s`` in real time, then the rig-count search (trials of ``rig_trial_s``).

    Returns ``{"stream": {"rate_hz", "frames", "dropped", "latency_ms": {"p50", "p99", "max"},
    "max_rigs_without_drops", ...}}``; ``latency_ms`` is frame arrival to event publication
    (``latency_after_warmup_ms``: the events decided from a second after the warm-up, if any, whose
    backlog is caught up a few samples per frame); ``idle_cpu_fraction`` is measured over ``idle_s`` without frames.
    """
    report = progress or (lambda line: None)
    idle = await _idle_cpu_fraction(idle_s)
    report(f"idle service: {idle:.1%} of a core")
    single = await _trial(1, rate_hz, duration_s)
    report(f"1 rig for {duration_s:g} s: {single['dropped']} dropped, event latency {single['latency_ms']}")
    trials: dict[int, Trial] = {}
    if search_rigs:
        sustained: dict[int, bool] = {}
        count = next_rig_count(sustained, max_rigs)
        while count is not None:
            trials[count] = await _trial(count, rate_hz, rig_trial_s)
            sustained[count] = bool(trials[count]["sustained"])
            trial = trials[count]
            report(f"{count} rigs: {'sustained' if sustained[count] else 'not sustained'} ({trial['dropped']} dropped, "
                   f"frame latency p99 {trial['frame_latency_ms']['p99']} ms, steady "
                   f"{trial['frame_latency_steady_ms']['p99']} ms)")
            count = next_rig_count(sustained, max_rigs)
    best = max((n for n, t in trials.items() if t["sustained"]), default=0)
    no_drops = max((n for n, t in trials.items() if t["dropped"] == 0), default=0)
    busiest = trials.get(best, single)
    return {"stream": {
        "rate_hz": rate_hz,
        "frames_per_message": single["frames_per_message"],
        "frames": single["frames"],
        "dropped": single["dropped"],
        "latency_ms": single["latency_ms"],
        "latency_after_warmup_ms": single["latency_after_warmup_ms"],
        "frame_latency_ms": single["frame_latency_ms"],
        "frame_latency_steady_ms": single["frame_latency_steady_ms"],
        "processing_us": single["processing_us"],
        "events": single["events"],
        "idle_cpu_fraction": round(idle, 4),
        "where_the_time_goes": {
            "single_rig": single["cpu"],
            f"{busiest['rigs']}_rigs": busiest["cpu"],
            "note": "CPU of the segmenter process per frame: segmenter_us_per_frame is RigStream.handle (decode + "
                    "StreamSegmenter.push, the engine); zenoh_and_bridge_us_per_frame is the rest (Zenoh's threads "
                    "receiving and queueing, taking samples from its ring channel, the event loop). At one rig "
                    "much of it is Zenoh's own reception and one loop wake-up per frame (the doorbell); under "
                    "load the loop polls and a turn takes many frames. The publisher "
                    "process shares the machine's 2 cores.",
        },
        "max_rigs_without_drops": best if search_rigs else None,
        "max_rigs_without_drops_in_a_trial": no_drops if search_rigs else None,
        "sustained_criterion": f"0 dropped (queue {ServiceConfig().queue_capacity} payloads), none refused, every frame processed, "
                               f"the publisher within {PUBLISHER_SLACK_S:g} s of real time, "
                               f"backlog at the publisher's end processed within {SUSTAINED_BACKLOG_S:g} s, frame "
                               f"arrival-to-processed p99 from {STEADY_AFTER_S:g} s into the trial "
                               f"< {SUSTAINED_STEADY_P99_MS:g} ms + the source's longest hold "
                               f"({_held_ms(single['frames_per_message'], rate_hz):g} ms)",
        "rig_trials": [trials[n] for n in sorted(trials)],
        "single_rig_trial": single,
    }}


def main_bench() -> dict[str, object]:
    """``vmci bench --stream``: the default benchmark (30 s single rig, then the rig search)."""
    return asyncio.run(run_stream_bench(progress=lambda line: print(f"  stream bench: {line}", file=sys.stderr,
                                                                    flush=True)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--publish", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--rigs", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--prefix", default=_PREFIX, help=argparse.SUPPRESS)
    parser.add_argument("--hold", type=float, default=BATCH_HOLD_S, help=argparse.SUPPRESS)
    parser.add_argument("--rate", type=float, default=500.0, help="source rate in Hz (default 500)")
    parser.add_argument("--duration", type=float, default=30.0, help="single-rig run in seconds (default 30)")
    parser.add_argument("--rig-trial", type=float, default=RIG_TRIAL_S,
                        help=f"seconds per rig-count trial (default {RIG_TRIAL_S:g})")
    parser.add_argument("--max-rigs", type=int, default=128, help="upper end of the rig search (default 128)")
    parser.add_argument("--no-search", action="store_true", help="single rig only")
    parser.add_argument("--json", type=Path, help="also write the result here")
    args = parser.parse_args()
    if args.publish:
        print(json.dumps(publish(args.publish, args.rigs, args.rate, args.duration, args.prefix, args.hold)),
              flush=True)
        return
    result = asyncio.run(run_stream_bench(rate_hz=args.rate, duration_s=args.duration, rig_trial_s=args.rig_trial,
                                          max_rigs=args.max_rigs, search_rigs=not args.no_search,
                                          progress=lambda line: print(line, file=sys.stderr, flush=True)))
    text = json.dumps(result, indent=1)
    if args.json:
        args.json.write_text(text + "\n", encoding="utf-8")
    print(text)


if __name__ == "__main__":
    main()
