"""QTM emulator (500 Hz) -> qtm-rt bridge -> Zenoh -> segmenter service -> segment events, on loopback,
with the QTM connection dropped and restored mid-stream."""

from __future__ import annotations

import asyncio
import contextlib
import itertools

import zenoh

from service_helpers import until
from vmci_services.programs.qtm_emulator import QtmEmulator
from vmci_services.programs.qualisys import BridgeSettings, QualisysBridge
from vmci_stream.wire.keys import status_key
from vmci_stream.wire.messages import BridgeStatus, decode_message
from vmci_services.programs.serve import SegmenterService
from vmci_services.transport.zenoh_config import ANY_LOOPBACK_PORT, free_loopback_endpoint, session_config
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.service.config import ServiceConfig
from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration
from vmci_stream.stream.pipeline import SegmenterParams, StreamSegmenter
from vmci_stream.wire.frames import FRAME_MAGIC, MocapFrame, decode_frames
from vmci_stream.wire.messages import EndOfStream, Metrics, SegmentEvent, decode_message

RATE_HZ = 500.0
PARAMS = SegmenterParams()


class Observer:
    """Everything of rig1 that crosses Zenoh: frames, status, events, metrics, ends (in arrival order)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.frames: list[MocapFrame] = []
        self.statuses: list[BridgeStatus] = []
        self.messages: list[object] = []
        self._subscribers = [
            session.declare_subscriber(status_key("rig1"), lambda s: self.statuses.append(decode_message(s.payload.to_bytes()))),
            session.declare_subscriber("vmci/rig1/frames", self._on_frame),
            session.declare_subscriber("vmci/rig1/segments", lambda s: self.messages.append(decode_message(s.payload.to_bytes()))),
            session.declare_subscriber("vmci/rig1/metrics", lambda s: self.messages.append(decode_message(s.payload.to_bytes()))),
        ]

    def _on_frame(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if payload.startswith(FRAME_MAGIC):
            self.frames.extend(decode_frames(payload))

    def of(self, kind: type) -> list:
        return [m for m in self.messages if isinstance(m, kind)]


async def test_emulator_bridge_segmenter_with_a_dropped_connection() -> None:
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=RATE_HZ, duration_s=9.0), seed=21)
    endpoint = free_loopback_endpoint()
    service_side = zenoh.open(session_config(listen=[endpoint], timestamping=True))
    # Peers do not route for each other: each also listens, so that gossip meshes them.
    bridge_side = zenoh.open(session_config(listen=[ANY_LOOPBACK_PORT], connect=[endpoint]))
    observer_side = zenoh.open(session_config(listen=[ANY_LOOPBACK_PORT], connect=[endpoint]))
    emulator = QtmEmulator(recording)
    port = await emulator.start()
    service = SegmenterService(service_side, ServiceConfig(segmenter=PARAMS, metrics_interval_s=0.2))
    service_task = asyncio.create_task(service.run())
    bridge = QualisysBridge(BridgeSettings(host="127.0.0.1", port=port, rig="rig1", backoff_initial_s=0.05,
                                           backoff_max_s=0.4, status_interval_s=0.2, wait_for_subscriber_s=5.0,
                                           command_timeout_s=2.0), bridge_side)
    try:
        await asyncio.wait_for(service.ready.wait(), 10)
        observer = Observer(observer_side)
        bridge_task = asyncio.create_task(bridge.run())
        await until(lambda: len(observer.frames) >= 2000, 20)
        await emulator.stop()  # QTM goes away mid-stream ...
        await asyncio.sleep(0.4)
        await emulator.start(port=port)  # ... and comes back; the bridge reconnects
        await asyncio.wait_for(emulator.wait_finished(), 20)
        await until(lambda: bool(observer.of(EndOfStream)), 20)
        await asyncio.sleep(0.5)  # the last metrics interval
        bridge.stop()
        await asyncio.wait_for(bridge_task, 10)
    finally:
        service_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await service_task
        await emulator.stop()
        for session in (observer_side, bridge_side, service_side):
            session.close()

    numbers = [frame.frame_number for frame in observer.frames]
    jumps = [(a, b) for a, b in itertools.pairwise(numbers) if b != a + 1]
    assert len(jumps) == 1, jumps
    lost = jumps[0][1] - jumps[0][0] - 1
    assert lost > 0.3 * RATE_HZ  # the outage is a real hole in the stream ...
    gaps = [s for s in observer.statuses if s.event == "gap"]
    assert len(gaps) == 1 and gaps[0].lost == lost  # ... that the bridge reports ...
    metrics = observer.of(Metrics)[-1]
    assert metrics.gaps >= 1  # ... and the segmenter counts (it restarted cleanly after it) ...
    # ... as frames missing from the sequence: none of those that reached Zenoh was dropped.
    assert metrics.frames_accepted == len(numbers) and metrics.dropped == lost and not metrics.rejected

    events = observer.of(SegmentEvent)
    assert [e.sequence for e in events] == list(range(len(events)))
    finals = [e for e in events if e.status == "final"]
    assert len(finals) >= 4
    # The segmenter saw exactly these frames: the same frames through one StreamSegmenter give the same events.
    direct = StreamSegmenter(PARAMS, source_rate_hz=RATE_HZ)
    points = [p for f in observer.frames for p in direct.push(f.time_ns / 1e9, f.markers[HAND_MARKER])]
    points += direct.finish()
    assert [(e.sample_index, e.segment_start_index) for e in finals] == [
        (p.sample_index, p.segment_start_index) for p in points if p.status == "final"]
    (end,) = observer.of(EndOfStream)
    assert end.frames == len(numbers)
