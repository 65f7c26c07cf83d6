"""The services over real loopback Zenoh sessions, with real MCAP files (no mocks)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import zenoh

from foxglove_reading import assert_foxglove_reads
from service_helpers import UNPACED, LoopbackSessions, running, subscribed, until
from vmci_services.cli import main as vmci
from vmci_services.programs.evaluator import run_live_evaluation
from vmci_services.programs.record import Recorder
from vmci_services.programs.replay import replay
from vmci_services.programs.serve import SegmenterService, config_with_overrides
from vmci_services.programs.serve import add_arguments as add_serve_arguments
from vmci_services.programs.serve import main as serve_main
from vmci_stream.evaluation.demos import evaluate_demo, evaluate_demos
from vmci_stream.evaluation.plot import hand_speed
from vmci_stream.evaluation.scoring import inner
from vmci_stream.io.foxglove_channels import FoxgloveChannels
from vmci_stream.io.qtm_tsv import read_tsv
from vmci_stream.io.recording.reader import read_recording
from vmci_stream.io.recording.replay import replay_plan
from vmci_stream.io.recording.writer import RecordingWriter
from vmci_stream.service.config import ServiceConfig
from vmci_stream.service.rig_stream import RigStream
from vmci_stream.stream.pipeline import SegmenterParams, StreamSegmenter
from vmci_stream.wire.frames import MocapFrame, encode_frame
from vmci_stream.wire.published import RecordedMessage
from vmci_stream.wire.messages import EndOfStream, Metrics, SegmentEvent, decode_message, encode_message

DEMOS = [f"subject1_run{r}" for r in range(1, 10)] + [f"subject2_run{r}" for r in range(1, 7)]


class Sink:
    """Every message on the segments and metrics keys of ``rigs`` (key-expression chunks); each key's in the
    order it came (each subscription's callback has a thread of its own, so not across keys)."""

    def __init__(self, session: zenoh.Session, *rigs: str) -> None:
        self.messages: list[object] = []
        self._loop = asyncio.get_running_loop()
        self._subscribers = [session.declare_subscriber(f"vmci/{rig}/{channel}", self._callback)
                             for rig in rigs or ("*",) for channel in ("segments", "metrics")]

    def _callback(self, sample: zenoh.Sample) -> None:
        message = decode_message(sample.payload.to_bytes())
        self._loop.call_soon_threadsafe(self.messages.append, message)

    def ends(self, rig: str | None = None) -> list[EndOfStream]:
        return [m for m in self.messages if isinstance(m, EndOfStream) and (rig is None or m.rig == rig)]

    def events(self, rig: str) -> list[SegmentEvent]:
        return [m for m in self.messages if isinstance(m, SegmentEvent) and m.rig == rig]

    def metrics(self, rig: str) -> list[Metrics]:
        return [m for m in self.messages if isinstance(m, Metrics) and m.rig == rig]


class CountingWriter(RecordingWriter):
    """A recording writer that also counts what it wrote on each topic: when the recorder has written what."""

    def __init__(self, path: Path, chunk_bytes: int) -> None:
        super().__init__(path, chunk_bytes=chunk_bytes)
        self.topics: Counter[str] = Counter()

    def write(self, message: RecordedMessage, log_time_ns: int, topic: str | None = None) -> None:
        super().write(message, log_time_ns, topic=topic)
        self.topics[topic or ""] += 1


def direct_change_points(tsv: Path) -> list[tuple[str, int, int, int]]:
    """What ``vmci evaluate`` online computes: the TSV's frames of ``Hand top`` through one StreamSegmenter."""
    recording = read_tsv(tsv)
    segmenter = StreamSegmenter(SegmenterParams(), source_rate_hz=recording.rate_hz)
    points = []
    for time_s, position in zip(recording.time_s, recording.marker("Hand top")):
        points += segmenter.push(float(time_s), position)
    points += segmenter.finish()
    return [(p.status, p.sample_index, p.segment_start_index, p.centre) for p in points]


@pytest.fixture(scope="module")
def imported(dataset_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    directory = tmp_path_factory.mktemp("imported")
    for demo in DEMOS:
        assert vmci(["import", str(dataset_dir / f"{demo}.tsv"), "-o", str(directory / f"{demo}.mcap")]) == 0
    return {demo: directory / f"{demo}.mcap" for demo in DEMOS}


async def test_every_shared_demo_through_zenoh_gives_the_change_points_of_the_tsv(
    dataset_dir: Path, imported: dict[str, Path], endpoint: str, sessions: LoopbackSessions
) -> None:
    # The service and the sink name their rigs, the evaluator takes every rig: probe keys of another rig match
    # the evaluator's subscriptions alone, and tell when they have reached the replayer and the service.
    service = SegmenterService(sessions([endpoint]), ServiceConfig(unpaced_rigs=UNPACED, rigs=["left", "right"], queue_capacity=1 << 16))
    client = sessions(connect=[endpoint])
    sink = Sink(client, "left", "right")
    evaluator_ready = asyncio.Event()
    async with running(service):
        for rig in ("left", "right"):  # the service's subscriptions: nobody else takes frames yet
            await subscribed(client, f"vmci/{rig}/frames")
        evaluation = asyncio.create_task(run_live_evaluation(sessions(connect=[endpoint]), demos=len(DEMOS),
                                                             ready=evaluator_ready, timeout_s=180))
        await asyncio.wait_for(evaluator_ready.wait(), 10)
        await subscribed(client, "vmci/probe/frames")
        await subscribed(service.session, "vmci/probe/segments")
        # Two rigs at once, each with its own segmenter state: demos alternate between them.
        async def replay_all(rig: str, demos: list[str]) -> None:
            for demo in demos:
                await replay(client, replay_plan(read_recording(imported[demo]), rig=rig), speed=math.inf,
                             wait_for=("frames", "labels"))

        await asyncio.wait_for(asyncio.gather(replay_all("left", DEMOS[0::2]), replay_all("right", DEMOS[1::2])), 120)
        await until(lambda: len(sink.ends()) == len(DEMOS), 120)
        live = await evaluation
    # The live evaluator scores them as `vmci evaluate` does.
    offline = evaluate_demos([dataset_dir / f"{demo}.tsv" for demo in DEMOS])
    assert sorted(r.demo or "" for r in live.reports) == sorted(DEMOS)
    summary = live.summary()
    assert summary["mean"] == pytest.approx(offline["mean"]) and summary["pooled"] == offline["pooled"]
    assert summary["f1_at_delay"] == pytest.approx(offline["f1_at_delay"])
    assert summary["f1_at_deadline"] == pytest.approx(offline["f1_at_deadline"])
    assert summary["label_delay_s"] == pytest.approx(offline["label_delay_s"])
    for rig, demos in (("left", DEMOS[0::2]), ("right", DEMOS[1::2])):
        ends = sink.ends(rig)
        assert [end.demo for end in ends] == demos and [end.epoch for end in ends] == list(range(len(demos)))
        events = sink.events(rig)
        assert [e.sequence for e in events] == list(range(len(events)))
        for end in ends:
            tsv = dataset_dir / f"{end.demo}.tsv"
            got = [(e.status, e.sample_index, e.segment_start_index, e.centre) for e in events if e.epoch == end.epoch]
            assert got == direct_change_points(tsv), end.demo
            # ... and the final ones are exactly what `vmci evaluate` (online) detects on the TSV.
            finals = [e.sample_index for e in events if e.epoch == end.epoch and e.status == "final"]
            assert finals == inner(evaluate_demo(tsv).change_points), end.demo
            assert end.frames == len(read_tsv(dataset_dir / f"{end.demo}.tsv").time_s)
    assert service.dropped == 0


def frame_payload(rig: str, i: int, hand: tuple[float, float, float] | None = None, time_ns: int | None = None) -> bytes:
    position = hand if hand is not None else (400.0 + 100.0 * math.sin(i / 30), 250.0, -300.0 + i * 0.1)
    return encode_frame(MocapFrame(rig=rig, frame_number=i, time_ns=time_ns if time_ns is not None else i * 2_000_000,
                                   rate_hz=500.0, markers={"Hand top": position}))


def test_holes_in_the_frame_numbers_are_counted_as_dropped_except_rejected_frames() -> None:
    stream = RigStream("rig", SegmenterParams(), "Hand top", None)
    for i in (0, 1, 2, 5):  # 3 and 4 never arrive
        assert stream.handle(frame_payload("rig", i), time.perf_counter_ns()).rejected is None
    assert stream.dropped == 2
    assert stream.handle(frame_payload("rig", 6)[:-5], time.perf_counter_ns()).rejected is not None  # frame 6, cut
    stream.handle(frame_payload("rig", 7), time.perf_counter_ns())
    assert stream.dropped == 2 and stream.rejected == {"wrong_size": 1}  # 6 is rejected, not dropped
    stream.handle(encode_message(EndOfStream(rig="rig", frames=5)), time.perf_counter_ns())
    stream.handle(frame_payload("rig", 100), time.perf_counter_ns())  # a new stream may start anywhere
    stream.handle(frame_payload("rig", 102), time.perf_counter_ns())
    assert stream.dropped == 3 and stream.metrics(interval_s=1.0, queue_depth=0, queue_capacity=1).dropped == 3


async def test_bad_payloads_are_counted_by_kind_logged_once_and_the_service_keeps_running(
    endpoint: str, sessions: LoopbackSessions, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="vmci.serve")
    service = SegmenterService(sessions([endpoint]), ServiceConfig(metrics_interval_s=0.1))
    client = sessions(connect=[endpoint])
    sink = Sink(client)
    good = frame_payload("bad", 0)
    bad = {
        "wrong_size": good[:-3],
        "wrong_type": b"hello",
        "malformed": b'{"kind": "end_of_stream", "rig": "bad", "frames": -1}',
        "non_finite": frame_payload("bad", 1, hand=(math.nan, 1.0, 2.0)),
        "missing_marker": encode_frame(MocapFrame(rig="bad", frame_number=1, time_ns=1, markers={"Elbow": (0, 0, 0)})),
        "rig_mismatch": frame_payload("other", 1),
        "time_backwards": frame_payload("bad", 1, time_ns=0),
    }
    async with running(service):
        publisher = client.declare_publisher("vmci/bad/frames", congestion_control=zenoh.CongestionControl.BLOCK)
        await until(lambda: publisher.matching_status.matching)
        publisher.put(good)
        for payload in bad.values():
            publisher.put(payload)
            publisher.put(payload)
        publisher.put(frame_payload("bad", 1, hand=(math.inf, 0.0, 0.0)))
        for i in range(1, 200):  # still segmenting after all that
            publisher.put(frame_payload("bad", i))
        publisher.put(encode_message(EndOfStream(rig="bad", demo="after", frames=200)))
        await until(lambda: bool(sink.ends("bad")))
        await until(lambda: any(m.frames_accepted == 200 for m in sink.metrics("bad")))
        publisher.undeclare()
    expected = {kind: 2 for kind in bad} | {"non_finite": 3}
    metrics = sink.metrics("bad")[-1]
    assert metrics.rejected == expected
    assert metrics.frames_in == 1 + 2 * len(bad) + 1 + 199 + 1
    assert sink.ends("bad")[0].frames == 200 and sink.ends("bad")[0].demo == "after"
    warnings = [r.getMessage() for r in caplog.records if "rejected payload" in r.getMessage()]
    assert len(warnings) == len(bad) and all(any(kind in w for w in warnings) for kind in bad)


async def test_full_queue_drops_the_oldest_and_counts_it(
    endpoint: str, sessions: LoopbackSessions
) -> None:
    """A queue of 50 that 300 frames reach while the loop is busy keeps the newest 50 and counts 250 dropped;
    the time the kept ones waited in the queue is in their latency (it counts from Zenoh's reception stamp)."""
    service = SegmenterService(sessions([endpoint]), ServiceConfig(queue_capacity=50, metrics_interval_s=0.1))
    client = sessions(connect=[endpoint])
    sink = Sink(client)
    delivered = threading.Event()
    delivered_ns: list[int] = []

    def on_delivered(_sample: zenoh.Sample) -> None:
        delivered_ns.append(time.perf_counter_ns())
        delivered.set()

    # On the service's own session: Zenoh's receive thread takes the link's samples in order (one link, one
    # priority) and puts frames straight into the service's ring channel, so by the time this marker, put after
    # the 300 frames, reaches its callback, all 300 are in the ring.
    marker = service.session.declare_subscriber("test/busy/delivered", on_delivered)
    async with running(service):
        publisher = client.declare_publisher("vmci/busy/frames", congestion_control=zenoh.CongestionControl.BLOCK)
        await until(lambda: publisher.matching_status.matching)
        await subscribed(client, "test/busy/delivered")
        publisher.put(frame_payload("busy", 0))
        await until(lambda: bool(sink.metrics("busy")))
        # Occupy the event loop as a slow segmenter would, while Zenoh keeps delivering (on its own threads).
        for i in range(1, 301):
            publisher.put(frame_payload("busy", i))
        client.put("test/busy/delivered", b"", congestion_control=zenoh.CongestionControl.BLOCK)
        assert delivered.wait(30), "the 300 frames did not reach the service's session within 30 s"
        time.sleep(0.5)  # the slow segmenter's turn goes on, with the kept frames queued: not a wait for anything
        held_ms = (time.perf_counter_ns() - delivered_ns[0]) / 1e6
        await until(lambda: bool(sink.metrics("busy")) and sink.metrics("busy")[-1].dropped == 250)
        await until(lambda: sink.metrics("busy")[-1].frames_in == 51)
        publisher.undeclare()
    marker.undeclare()
    last = sink.metrics("busy")[-1]
    # Dropped by Zenoh's ring of 50, not from the rig's own queue, which the loop fills from the ring every turn.
    assert (last.frames_in, last.dropped, last.queue_dropped) == (51, 250, 0)
    assert service.streams["busy"].rejected == {}  # only the newest 50 were kept, still in order
    # Arrival is Zenoh's reception stamp (every kept frame had it before the marker came), so the time the loop
    # stayed busy after the marker is in their latency: counted from when the loop took them, it would be ~0.
    assert service.queue is not None and service.queue.unstamped == 0
    assert max(m.frame_latency_ms.max or 0.0 for m in sink.metrics("busy")) >= held_ms - 1.0


async def test_only_configured_rigs_are_segmented_each_with_its_own_state(
    imported: dict[str, Path], endpoint: str, sessions: LoopbackSessions
) -> None:
    config = ServiceConfig(rigs=["lab-$*"], metrics_interval_s=0.2)
    service = SegmenterService(sessions([endpoint]), config)
    client = sessions(connect=[endpoint])
    sink = Sink(client)
    plan = replay_plan(read_recording(imported["subject2_run3"]), rig="lab-a")
    other = replay_plan(read_recording(imported["subject2_run3"]), rig="office")
    async with running(service):
        await replay(client, plan, speed=math.inf)
        with pytest.raises(Exception, match="no subscriber"):
            await replay(client, other, speed=math.inf, wait_s=0.3)
        await until(lambda: bool(sink.ends("lab-a")))
    assert set(service.streams) == {"lab-a"}


async def test_recorder_writes_what_flows_and_the_recording_replays_the_same(
    imported: dict[str, Path], endpoint: str, sessions: LoopbackSessions, tmp_path: Path
) -> None:
    # The service and the sink name their rig, the recorder takes every rig ("*"): a probe key of another rig
    # then matches the recorder's subscriptions alone, and tells when each has reached the session it must.
    service = SegmenterService(sessions([endpoint]), ServiceConfig(unpaced_rigs=UNPACED, rigs=["rig1"], metrics_interval_s=0.2))
    client = sessions(connect=[endpoint])
    sink = Sink(client, "rig1")
    output = tmp_path / "live.mcap"
    writer = CountingWriter(output, chunk_bytes=16 * 1024)
    recorder = Recorder(sessions(connect=[endpoint]), writer, ["*"], flush_interval_s=0.2,
                        view=FoxgloveChannels(writer))
    source = read_recording(imported["subject2_run1"])
    async with running(service), running(recorder):
        for session, channels in ((client, ("frames", "labels")), (service.session, ("segments", "metrics"))):
            for channel in channels:
                await subscribed(session, f"vmci/probe/{channel}")
        await replay(client, replay_plan(source), speed=20.0, wait_for=("frames", "labels"))
        await until(lambda: len(sink.ends()) == 1)
        await until(lambda: any(m.events_published == len(sink.events("rig1")) for m in sink.metrics("rig1")))
        # An end of stream comes after everything before it on its key (frames, events). Each subscription's
        # callback has a thread of its own, so labels and metrics are awaited in the file itself.
        await until(lambda: recorder.ends["frames"] == 1 and recorder.ends["segments"] == 1
                    and writer.topics["vmci/rig1/labels"] >= 1 and writer.topics["vmci/rig1/metrics"] >= 1,
                    what="the recorder to have written both ends of stream, the labels and metrics")
    writer.close()
    recorded = read_recording(output)
    assert not recorded.truncated and recorded.skipped == 0
    assert_foxglove_reads(output, {"vmci/rig1/frames", "vmci/rig1/labels", "vmci/rig1/segments", "vmci/rig1/metrics",
                                   "vmci/rig1/markers", "vmci/rig1/hand_speed", "vmci/rig1/log"})
    topics = {item.topic for item in recorded.messages}
    assert {"vmci/rig1/frames", "vmci/rig1/labels", "vmci/rig1/segments", "vmci/rig1/metrics"} <= topics
    assert recorded.frames() == source.frames() and recorded.labels() == source.labels()
    assert [m.message for m in recorded.of_type(SegmentEvent)] == sink.events("rig1")
    log_times = [item.log_time_ns for item in recorded.messages]
    assert log_times == sorted(log_times)

    # The live recording, replayed, segments the same way again (the events in it are not replayed).
    sink.messages.clear()
    async with running(service):
        await replay(client, replay_plan(recorded), speed=math.inf)
        await until(lambda: len(sink.ends()) == 1)
    again = [(e.sample_index, e.segment_start_index) for e in sink.events("rig1")]
    first = [(e.message.sample_index, e.message.segment_start_index) for e in recorded.of_type(SegmentEvent)]
    assert again == first


def test_serve_config_errors_name_the_field(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "serve.toml"
    config.write_text('hand_marker = "Hand top"\n[segmenter]\nrate_hz = -5\n')
    assert serve_main(_serve_args(["--config", str(config)])) == 2
    assert "serve.toml: segmenter.rate_hz: Input should be greater than 0 (got -5)" in capsys.readouterr().err
    config.write_text('rigz = ["a"]\n')
    assert serve_main(_serve_args(["--config", str(config)])) == 2
    assert "rigz: unknown field" in capsys.readouterr().err
    config.write_text('rigs = ["a"]\n[zenoh]\nlisten = ["tcp/127.0.0.1:7999"]\n')
    merged, explicit = config_with_overrides(
        _serve_args(["--config", str(config), "--rig", "b", "--listen", "tcp/127.0.0.1:1"]))
    assert merged.rigs == ["b"] and merged.zenoh.listen == ["tcp/127.0.0.1:1"] and explicit == {"listen"}


def _serve_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_serve_arguments(parser)
    return parser.parse_args(argv)


def test_hand_speed_is_finite_where_the_marker_is_seen() -> None:
    t = np.arange(100) / 500.0
    position = np.column_stack([t * 1000.0, np.zeros(100), np.zeros(100)])
    np.testing.assert_allclose(hand_speed(t, position), 1000.0)


async def test_every_publication_names_its_encoding(
    imported: dict[str, Path], endpoint: str, sessions: LoopbackSessions
) -> None:
    """Frames go out as ``application/vnd.vmci.vmf1``, every JSON message as ``application/json``: a receiver
    can tell them apart without looking at the bytes."""
    service = SegmenterService(sessions([endpoint]), ServiceConfig(rigs=["rig1"], metrics_interval_s=0.2))
    client = sessions(connect=[endpoint])
    sink = Sink(client, "rig1")
    loop = asyncio.get_running_loop()
    seen: list[tuple[str, str, bytes]] = []
    ready = asyncio.Event()
    evaluator_session = sessions(connect=[endpoint])
    async with running(service):
        # The watcher below is on the replayer's own session and takes every key: the replay's wait for its
        # subscribers would end at once. So first the others, each on a probe key only it covers.
        await subscribed(client, "vmci/rig1/frames")  # the service's: nobody else takes frames yet
        evaluation = asyncio.create_task(run_live_evaluation(evaluator_session, demos=1, ready=ready, timeout_s=60))
        await asyncio.wait_for(ready.wait(), 10)
        for session, channel in ((client, "frames"), (client, "labels"), (service.session, "segments")):
            await subscribed(session, f"vmci/probe/{channel}")  # the evaluator's, on every rig
        watcher = client.declare_subscriber("vmci/**", lambda sample: loop.call_soon_threadsafe(
            seen.append, (str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes()[:4])))
        for session in (service.session, evaluator_session):  # the watcher's: what they publish reaches it
            await subscribed(session, "vmci/probe/report")
        await replay(client, replay_plan(read_recording(imported["subject2_run1"])), speed=math.inf,
                     wait_for=("frames", "labels"))
        await until(lambda: len(sink.ends()) == 1 and bool(sink.metrics("rig1")))
        await evaluation
        await until(lambda: any(key.endswith("/report") for key, _, _ in seen))
    watcher.undeclare()
    by_channel: dict[tuple[str, str], int] = {}
    for key, encoding, head in seen:
        assert encoding == ("application/vnd.vmci.vmf1" if head == b"VMF1" else "application/json"), (key, head)
        assert head == b"VMF1" or head.startswith(b"{")
        channel = (key.rsplit("/", 1)[-1], encoding)
        by_channel[channel] = by_channel.get(channel, 0) + 1
    assert {("frames", "application/vnd.vmci.vmf1"), ("frames", "application/json"), ("labels", "application/json"),
            ("segments", "application/json"), ("metrics", "application/json"),
            ("report", "application/json")} <= set(by_channel)


async def test_with_ros2_on_every_event_also_goes_out_as_a_cdr_string_a_ros2_subscriber_decodes(
    imported: dict[str, Path], endpoint: str, sessions: LoopbackSessions
) -> None:
    """Decoded with rosbags' CDR deserializer and its ROS 2 type store, as a ROS 2 node behind
    zenoh-bridge-ros2dds would receive them; each holds the event that went out on the JSON key."""
    from rosbags.typesys import Stores, get_typestore

    from vmci_stream.wire.ros2 import ROS2_KEY, ROS2_TYPE

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    from vmci_stream.service.config import Ros2Settings

    service = SegmenterService(sessions([endpoint]), ServiceConfig(unpaced_rigs=UNPACED, ros2=Ros2Settings(bridge=True)))
    client = sessions(connect=[endpoint])
    sink = Sink(client)
    loop = asyncio.get_running_loop()
    ros: list[tuple[str, bytes]] = []
    subscriber = client.declare_subscriber(ROS2_KEY, lambda sample: loop.call_soon_threadsafe(
        ros.append, (str(sample.encoding), sample.payload.to_bytes())))
    started_ns = time.time_ns()
    async with running(service):
        await subscribed(service.session, ROS2_KEY)  # its events are not held for a subscriber, as segments are
        await replay(client, replay_plan(read_recording(imported["subject2_run1"])), speed=math.inf)
        await until(lambda: len(sink.ends()) == 1)
        await until(lambda: len(ros) == len(sink.events("rig1")))
    subscriber.undeclare()
    events = sink.events("rig1")
    assert len(events) >= 5 and {encoding for encoding, _ in ros} == {"application/cdr"}
    decoded = [typestore.deserialize_cdr(payload, ROS2_TYPE).data for _, payload in ros]
    assert [decode_message(text) for text in decoded] == events
    assert all(started_ns <= e.wall_time_ns <= time.time_ns() for e in events if e.wall_time_ns is not None)
    assert all(e.wall_time_ns is not None for e in events)
