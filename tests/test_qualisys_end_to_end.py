"""QTM emulator (500 Hz) -> qtm-rt bridge -> Zenoh -> segmenter service -> segment events, on loopback,
with the QTM connection dropped and restored mid-stream."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import time

import zenoh

from service_helpers import LoopbackSessions, subscribed, until
from vmci_services.programs.qtm_emulator import QtmEmulator
from vmci_services.programs.qualisys import BridgeSettings, QualisysBridge
from vmci_stream.wire.keys import status_key
from vmci_stream.wire.messages import BridgeStatus, decode_message
from vmci_services.programs.serve import SegmenterService
from vmci_services.transport.zenoh_config import free_loopback_endpoint
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.service.config import ServiceConfig
from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration
from vmci_stream.stream.pipeline import SegmenterParams, StreamSegmenter
from vmci_stream.wire.frames import FRAME_MAGIC, MocapFrame, decode_frames
from vmci_stream.wire.messages import EndOfStream, Metrics, SegmentEvent, decode_message

RATE_HZ = 500.0
PARAMS = SegmenterParams()


class Observer:
    """Everything of rig1 that crosses Zenoh: frames, status, events, metrics, ends (each kind in arrival order).

    Frames on every rig's key: the service takes rig1's alone, so a probe of another rig's frames matches this
    subscription only (:meth:`reached`)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.frames: list[MocapFrame] = []
        self.statuses: list[BridgeStatus] = []
        self.messages: list[object] = []
        self._subscribers = [
            session.declare_subscriber(status_key("rig1"), lambda s: self.statuses.append(decode_message(s.payload.to_bytes()))),
            session.declare_subscriber("vmci/*/frames", self._on_frame),
            session.declare_subscriber("vmci/rig1/segments", lambda s: self.messages.append(decode_message(s.payload.to_bytes()))),
            session.declare_subscriber("vmci/rig1/metrics", lambda s: self.messages.append(decode_message(s.payload.to_bytes()))),
        ]

    async def reached(self, bridge_side: zenoh.Session, service_side: zenoh.Session) -> None:
        """Until the bridge's and the service's sessions know these subscriptions: nothing they publish from then
        on is missed (the bridge starts once the service alone takes its frames)."""
        for session, key in ((bridge_side, status_key("rig1")), (bridge_side, "vmci/probe/frames"),
                             (service_side, "vmci/rig1/segments"), (service_side, "vmci/rig1/metrics")):
            await subscribed(session, key)

    def _on_frame(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if payload.startswith(FRAME_MAGIC):
            self.frames.extend(decode_frames(payload))

    def of(self, kind: type) -> list:
        return [m for m in self.messages if isinstance(m, kind)]


async def test_emulator_bridge_segmenter_with_a_dropped_connection(sessions: LoopbackSessions) -> None:
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=RATE_HZ, duration_s=9.0), seed=21)
    endpoint = free_loopback_endpoint()
    service_side = sessions([endpoint])
    # Peers do not route for each other: each also listens, so that gossip meshes them.
    bridge_side = sessions(connect=[endpoint], timestamping=False)
    observer_side = sessions(connect=[endpoint], timestamping=False)
    emulator = QtmEmulator(recording)
    port = await emulator.start()
    service = SegmenterService(service_side, ServiceConfig(rigs=["rig1"], segmenter=PARAMS, metrics_interval_s=0.2))
    service_task = asyncio.create_task(service.run())
    bridge = QualisysBridge(BridgeSettings(host="127.0.0.1", port=port, rig="rig1", backoff_initial_s=0.05,
                                           backoff_max_s=0.4, status_interval_s=0.2, wait_for_subscriber_s=5.0,
                                           command_timeout_s=2.0), bridge_side)
    try:
        await asyncio.wait_for(service.ready.wait(), 10)
        observer = Observer(observer_side)
        await observer.reached(bridge_side, service_side)
        bridge_task = asyncio.create_task(bridge.run())
        await until(lambda: len(observer.frames) >= 2000, 30)
        went_away = time.monotonic()
        await emulator.stop()  # QTM goes away mid-stream ...
        await until(lambda: any("cannot connect to QTM" in s.detail for s in observer.statuses if s.event == "error"),
                    30, what="the bridge's failed reconnection")
        await emulator.start(port=port)  # ... and comes back; the bridge reconnects
        back = time.monotonic()
        await asyncio.wait_for(emulator.wait_finished(), 30)
        await until(lambda: bool(observer.of(EndOfStream)), 30)
        # The metrics that count every frame of the stream (the last interval's, after its end).
        await until(lambda: bool(metrics := observer.of(Metrics))
                    and metrics[-1].frames_accepted == observer.of(EndOfStream)[0].frames, 30,
                    what="metrics with every frame of the stream")
        bridge.stop()
        await asyncio.wait_for(bridge_task, 10)
    finally:
        service_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await service_task
        await emulator.stop()

    numbers = [frame.frame_number for frame in observer.frames]
    jumps = [(a, b) for a, b in itertools.pairwise(numbers) if b != a + 1]
    assert len(jumps) == 1, jumps
    lost = jumps[0][1] - jumps[0][0] - 1
    # The outage is a real hole in the stream (every frame that fell due while QTM was away) ...
    assert lost > 0 and lost >= (back - went_away) * RATE_HZ - 2, (lost, back - went_away)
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
