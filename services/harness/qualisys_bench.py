"""Benchmark of the live Qualisys path: QTM emulator -> qtm-rt bridge -> Zenoh subscriber, on loopback.

One process, three parties: the emulator serves a synthetic recording at
``rate_hz``; the bridge streams it with ``qtm-rt`` and publishes on its own
Zenoh session; a second session, connected over loopback TCP, subscribes.
Latency runs from the emulator's write of a frame (its ``on_frame_sent``
hook) to the subscriber's callback, both on this host's monotonic clock: for
a frame the bridge held to publish with later ones, its hold time included.
``lost`` counts frames the emulator sent that never reached the subscriber.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

from vmci_services.programs.qtm_emulator import QtmEmulator
from vmci_services.programs.qualisys import BridgeSettings, QualisysBridge
from vmci_services.transport.zenoh_config import free_loopback_endpoint, session_config
from vmci_stream.io.qtm_tsv import HAND_MARKER, QtmRecording
from vmci_stream.wire.frames import BATCH_HOLD_S, FRAME_MAGIC, decode_frames
from vmci_stream.wire.keys import frames_key

RIG = "bench"
MARKERS = (HAND_MARKER, "Hand right", "Hand left", "Thumb", "Index", "Middle", "Back top", "Back right", "Back left",
           "Shoulder", "Elbow", "Box back", "Box left")
"""The pick-and-place rig's 13 labelled markers, so frames have the size of that rig's."""


def bench_recording(seconds: float, rate_hz: float) -> QtmRecording:
    """A hand circling at 0.5 Hz with the other markers at fixed offsets from it."""
    frames = round(seconds * rate_hz)
    time_s = np.arange(frames) / rate_hz
    angle = 2 * np.pi * 0.5 * time_s
    hand = np.stack([400 + 200 * np.cos(angle), 250 + 200 * np.sin(angle), np.full(frames, -420.0)], axis=1)
    markers = {name: hand + [10.0 * i, -5.0 * i, 3.0 * i] for i, name in enumerate(MARKERS)}
    return QtmRecording(frame_numbers=np.arange(1, frames + 1), time_s=time_s, markers=markers, rate_hz=rate_hz)


async def run_qualisys_bench(seconds: float = 60, rate_hz: float = 500, batch_hold_s: float = BATCH_HOLD_S) -> dict:
    sent_ns: dict[int, int] = {}
    emulator = QtmEmulator(bench_recording(seconds, rate_hz), on_frame_sent=sent_ns.__setitem__)
    arrivals: list[tuple[int, bytes]] = []
    endpoint = free_loopback_endpoint()
    bridge_side = zenoh.open(session_config(listen=[endpoint]))
    subscriber_side = zenoh.open(session_config(connect=[endpoint]))
    try:
        subscriber = subscriber_side.declare_subscriber(
            frames_key(RIG), lambda sample: arrivals.append((time.monotonic_ns(), sample.payload.to_bytes()))
        )
        port = await emulator.start()
        bridge = QualisysBridge(BridgeSettings("127.0.0.1", port, rig=RIG, wait_for_subscriber_s=10,
                                               batch_hold_s=batch_hold_s), bridge_side)
        running = asyncio.create_task(bridge.run())
        try:
            await asyncio.wait_for(emulator.wait_finished(), seconds + 30)
            # The end-of-stream message is the last publication on the frames key.
            async with asyncio.timeout(10):
                while not (arrivals and not arrivals[-1][1].startswith(FRAME_MAGIC)):
                    await asyncio.sleep(0.01)
        finally:
            bridge.stop()
            await asyncio.wait_for(running, 10)
            await emulator.stop()
            subscriber.undeclare()
    finally:
        subscriber_side.close()
        bridge_side.close()
    received: dict[int, int] = {}
    for arrival_ns, payload in arrivals:
        if payload.startswith(FRAME_MAGIC):
            received.update((frame.frame_number, arrival_ns) for frame in decode_frames(payload))
    latency_ms = np.array([(arrival_ns - sent_ns[number]) / 1e6 for number, arrival_ns in received.items()])
    return {"qualisys": {
        "rate_hz": rate_hz,
        "seconds": seconds,
        "batch_hold_s": batch_hold_s,
        "messages": sum(payload.startswith(FRAME_MAGIC) for _, payload in arrivals),
        "markers": len(MARKERS),
        "frames_sent": len(sent_ns),
        "frames": len(received),
        "lost": len(sent_ns.keys() - received.keys()),
        "gaps": bridge.counters.gaps,
        "dropped": bridge.counters.dropped,
        "latency_ms": {
            "p50": float(np.percentile(latency_ms, 50)),
            "p99": float(np.percentile(latency_ms, 99)),
            "max": float(latency_ms.max()),
        },
    }}


def main_bench(seconds: float = 60.0, rate_hz: float = 500.0) -> dict:
    """``vmci bench --qualisys``: 60 s at 500 Hz through emulator and bridge."""
    return asyncio.run(run_qualisys_bench(seconds, rate_hz))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vmci_services.harness.qualisys_bench", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--rate", type=float, default=500.0, metavar="HZ")
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the result here")
    args = parser.parse_args(argv)
    result = main_bench(args.seconds, args.rate)
    text = json.dumps(result, indent=2)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
