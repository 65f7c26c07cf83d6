"""ROS 2 over real loopback Zenoh, against an independent implementation: zenoh-ros2-sdk finds ``vmci serve
--ros2``'s topics through rmw_zenoh's liveliness tokens alone and decodes its CDR with rosbags; poses it publishes
the rmw_zenoh way become, through ``vmci ros2-source`` and the service, the offline path's events.

The SDK runs on the project's test Zenoh configuration (loopback, no multicast scouting) and with every message
definition given, so that it never reaches for the network (it would clone definitions from GitHub).
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from zenoh_ros2_sdk import ROS2Publisher, ROS2Subscriber, ZenohSession, get_topic_info, get_topic_names_and_types
from zenoh_ros2_sdk.entity import EndpointEntity, EntityKind, NodeEntity
from zenoh_ros2_sdk.keyexpr import endpoint_liveliness_keyexpr
from zenoh_ros2_sdk.qos import QosProfile
from zenoh_ros2_sdk.utils import get_type_hash

from vmci_services.cli import main as vmci
from vmci_services.programs.replay import replay
from vmci_services.programs.ros2_source import MAX_SUBSCRIPTIONS, Ros2Source, SourceSettings
from vmci_services.programs.serve import SegmenterService
from vmci_services.transport.rmw_zenoh import MAX_PUBLISHERS
from vmci_services.transport.zenoh_config import ANY_LOOPBACK_PORT, session_config
from vmci_stream.io.qtm_tsv import HAND_MARKER, read_tsv
from vmci_stream.io.recording.reader import read_recording
from vmci_stream.io.recording.replay import replay_plan
from vmci_stream.service.config import Ros2Settings, ServiceConfig
from vmci_stream.stream.pipeline import SegmenterParams, StreamSegmenter
from vmci_stream.wire.frames import FRAME_MAGIC, MocapFrame, decode_frames
from vmci_stream.wire.messages import BridgeStatus, EndOfStream, SegmentEvent, decode_message
from vmci_stream.wire.ros2_graph import decode_attachment
from vmci_stream.wire.ros2_poses import POSE_STAMPED, TF_MESSAGE
from vmci_stream.wire.ros2_types import DEFINITIONS, dds_type_name, referenced_types

from service_helpers import UNPACED, Lines, LoopbackSessions, running, subscribed, until, wait_for

DEMO = "subject1_run5"
"""A shared demonstration: 18 s at 60 Hz, 1057 frames."""


@pytest.fixture
def sdk(endpoint: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[[], ZenohSession]]:
    """Opens zenoh-ros2-sdk's shared session on loopback: the project's test configuration (multicast scouting
    off), connected to the test's endpoint, listening on a port the OS picks; git may fetch nothing."""
    config = tmp_path / "sdk-zenoh.json5"
    config.write_text(str(session_config([ANY_LOOPBACK_PORT], [endpoint])), encoding="utf-8")
    monkeypatch.setenv("ZENOH_SESSION_CONFIG_URI", str(config))
    monkeypatch.delenv("ZENOH_CONFIG_OVERRIDE", raising=False)
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    cache = tmp_path / "sdk-cache"
    monkeypatch.setenv("ZENOH_ROS2_SDK_CACHE", str(cache))
    monkeypatch.setenv("GIT_ALLOW_PROTOCOL", "file")  # a clone of message definitions from GitHub fails at once
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)

    def open_sdk() -> ZenohSession:
        session = ZenohSession.get_instance(host, int(port))
        assert session.conf.get_json("scouting/multicast/enabled") == "false"
        assert session.conf.get_json("connect/endpoints") == f'["{endpoint}"]'
        return session

    yield open_sdk
    if ZenohSession._instance is not None:
        ZenohSession._instance.close()
    assert not cache.exists(), "the SDK tried to download message definitions"


def register(session: ZenohSession, type_name: str, definition: str | None = None) -> str:
    """Register ``type_name`` (and what it refers to) in the SDK from definitions given; its hash as the SDK
    computes it from them."""
    for name in referenced_types(type_name):
        session.register_message_type(DEFINITIONS[name], name)
    text = definition if definition is not None else DEFINITIONS[type_name]
    session.register_message_type(text, type_name)
    return get_type_hash(type_name, text, {name: DEFINITIONS[name] for name in referenced_types(type_name)})


@pytest.fixture(scope="module")
def demo_mcap(dataset_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ros2") / f"{DEMO}.mcap"
    assert vmci(["import", str(dataset_dir / f"{DEMO}.tsv"), "-o", str(path)]) == 0
    return path


class Received:
    """What a callback on a Zenoh or SDK thread hands over, appended on the event loop."""

    def __init__(self) -> None:
        self.items: list[Any] = []
        self._loop = asyncio.get_running_loop()

    def __call__(self, item: Any) -> None:
        self._loop.call_soon_threadsafe(self.items.append, item)


async def test_the_sdk_finds_the_topics_by_liveliness_alone_and_decodes_every_event(
    sdk: Callable[[], ZenohSession], demo_mcap: Path, endpoint: str, sessions: LoopbackSessions
) -> None:
    service = SegmenterService(sessions([endpoint]), ServiceConfig(
        unpaced_rigs=UNPACED, rigs=["rig1"], metrics_interval_s=0.2, ros2=Ros2Settings(enabled=True, namespace="/lab")))
    client = sessions(connect=[endpoint])
    messages, samples = Received(), Received()
    client.declare_subscriber("vmci/rig1/segments", lambda s: messages(decode_message(s.payload.to_bytes())))
    client.declare_subscriber("0/lab/vmci/segment_events/**", lambda s: samples(
        (str(s.encoding), s.attachment.to_bytes() if s.attachment is not None else b"")))
    strings, typed, statuses = Received(), Received(), Received()
    started_ns = time.time_ns()
    async with running(service):
        session = sdk()
        # Only what the liveliness tokens say: the topics, their types and their publishers' type hashes.
        topics = dict(await asyncio.to_thread(get_topic_names_and_types))
        assert {name: types for name, types in topics.items() if name.startswith("/lab/")} == {
            "/lab/vmci/segment_events": ["std_msgs/msg/String"], "/lab/vmci/segments": ["vmci_msgs/msg/SegmentEvent"],
            "/lab/vmci/rig_status": ["vmci_msgs/msg/RigStatus"], "/lab/vmci/metrics": ["std_msgs/msg/String"]}
        info = await asyncio.to_thread(get_topic_info, "/lab/vmci/segments", verbose=True)
        assert info is not None and info.publisher_count == 1
        (publisher,) = info.publishers
        assert (publisher.node_name, publisher.node_namespace) == ("vmci_segmenter", "/lab")
        node_tokens = [str(r.ok.key_expr) for r in session.liveliness.get("@ros2_lv/0/*/*/*/NN/**", timeout=2.0)
                       if r.ok is not None]
        assert [key.rsplit("/", 2)[1:] for key in node_tokens] == [["%lab", "vmci_segmenter"]]
        # Subscribed as a ROS 2 user would: std_msgs/String from its own definition and hash, our message from the
        # package's file, hashed by the SDK (and equal to what the token announces).
        segment_event = (Path(__file__).parents[1] / "schemas/ros2/msg/SegmentEvent.msg").read_text(encoding="utf-8")
        hashed = register(session, "vmci_msgs/msg/SegmentEvent", segment_event)
        assert hashed == publisher.type_hash
        register(session, "vmci_msgs/msg/RigStatus")
        status_info = await asyncio.to_thread(get_topic_info, "/lab/vmci/rig_status", verbose=True)
        assert status_info is not None
        subscribers = [
            ROS2Subscriber("/lab/vmci/segment_events", "std_msgs/msg/String", strings, DEFINITIONS["std_msgs/msg/String"]),
            ROS2Subscriber("/lab/vmci/segments", "vmci_msgs/msg/SegmentEvent", typed, segment_event, type_hash=hashed),
            ROS2Subscriber("/lab/vmci/rig_status", "vmci_msgs/msg/RigStatus", statuses,
                           DEFINITIONS["vmci_msgs/msg/RigStatus"], type_hash=status_info.publishers[0].type_hash),
        ]
        for subscriber in subscribers:
            await subscribed(service.session, subscriber.keyexpr)
        await replay(client, replay_plan(read_recording(demo_mcap), rig="rig1"), speed=math.inf)
        await until(lambda: any(isinstance(m, EndOfStream) for m in messages.items), what="the end of the stream")
        events = [m for m in messages.items if isinstance(m, SegmentEvent)]
        await until(lambda: len(strings.items) == len(typed.items) == len(samples.items) == len(events),
                    what=f"{len(events)} events through the SDK")
        frames = next(m for m in messages.items if isinstance(m, EndOfStream)).frames
        await until(lambda: any(s.rig == "rig1" and s.frames_accepted == frames for s in statuses.items),
                    what="a rig status that counts every frame")
        for subscriber in subscribers:
            subscriber.close()
    assert len(events) >= 6
    assert [decode_message(message.data) for message in strings.items] == events
    assert [(m.rig, m.run_id, m.sequence, m.sample_index, m.segment_start_index, m.centre, m.posterior, m.time_s,
             m.header.stamp.sec * 10**9 + m.header.stamp.nanosec) for m in typed.items] == [
        (e.rig, e.run_id, e.sequence, e.sample_index, e.segment_start_index, e.centre, e.posterior, e.time_s,
         e.wall_time_ns) for e in events]
    # Each sample as rmw_zenoh sends it: CDR, its publisher's sequence numbers from 1, a source timestamp, one GID.
    attachments = [decode_attachment(attachment) for _, attachment in samples.items]
    assert {encoding for encoding, _ in samples.items} == {"application/cdr"} and None not in attachments
    assert [a.sequence for a in attachments if a] == list(range(1, len(events) + 1))
    assert len({a.gid for a in attachments if a}) == 1
    stamps = [a.source_timestamp_ns for a in attachments if a]
    assert started_ns <= stamps[0] and stamps == sorted(stamps) and stamps[-1] <= time.time_ns()


async def test_vmci_serve_with_ros2_is_a_node_a_ros2_graph_lists(sdk: Callable[[], ZenohSession], endpoint: str) -> None:
    """The command as users run it: its node and topics are in the graph (domain 3 here), and gone once it stops."""
    process = subprocess.Popen(
        [sys.executable, "-m", "vmci_services.cli", "serve", "--ros2", "--ros2-domain-id", "3", "--listen", endpoint],
        stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    lines = Lines(process.stderr)  # type: ignore[arg-type]
    try:
        lines.wait_for("ROS 2 node /vmci_segmenter in domain 3 publishing /vmci/segment_events")
        lines.wait_for("segmenting vmci/*/frames")
        sdk()
        topics = dict(await asyncio.to_thread(get_topic_names_and_types, 3))
        assert topics == {"/vmci/segment_events": ["std_msgs/msg/String"], "/vmci/segments": ["vmci_msgs/msg/SegmentEvent"],
                          "/vmci/rig_status": ["vmci_msgs/msg/RigStatus"], "/vmci/metrics": ["std_msgs/msg/String"]}
        assert not await asyncio.to_thread(get_topic_names_and_types, 0)  # another domain
    finally:
        process.send_signal(signal.SIGTERM)
        assert process.wait(30) == 0, "\n".join(lines.join())
    assert "Traceback" not in "\n".join(lines.lines)
    assert not await asyncio.to_thread(get_topic_names_and_types, 3)


def _stamp(session: ZenohSession, time_ns: int) -> Any:
    types = session.store.types
    return types["std_msgs/msg/Header"](stamp=types["builtin_interfaces/msg/Time"](
        sec=time_ns // 10**9, nanosec=time_ns % 10**9), frame_id="world")


async def test_poses_the_sdk_publishes_give_the_events_of_the_offline_path(
    sdk: Callable[[], ZenohSession], dataset_dir: Path, endpoint: str, sessions: LoopbackSessions
) -> None:
    """The SDK publishes a shared demonstration's hand as PoseStamped (metres, stamped with the TSV's times);
    ``vmci ros2-source`` finds the topic's type by its publisher's token; the events equal those of the offline
    path on the same positions. Bad CDR on the topic is counted and dropped, and changes nothing."""
    recording = read_tsv(dataset_dir / f"{DEMO}.tsv")
    times_ns = [round(float(t) * 1e9) for t in recording.time_s]
    metres = [[float(v) / 1000.0 for v in xyz] for xyz in recording.marker(HAND_MARKER)]
    service = SegmenterService(sessions([endpoint]), ServiceConfig(unpaced_rigs=UNPACED, rigs=["ros2"]))
    source_side = sessions(connect=[endpoint])
    observer = sessions(connect=[endpoint])
    messages, statuses = Received(), Received()
    observer.declare_subscriber("vmci/ros2/segments", lambda s: messages(decode_message(s.payload.to_bytes())))
    observer.declare_subscriber("vmci/ros2/status", lambda s: statuses(decode_message(s.payload.to_bytes())))
    async with running(service):
        session = sdk()
        pose_hash = register(session, POSE_STAMPED)
        publisher = ROS2Publisher("/mocap/hand/pose", POSE_STAMPED, DEFINITIONS[POSE_STAMPED], node_name="mocap",
                                  type_hash=pose_hash)
        source = Ros2Source(SourceSettings(topic="mocap/hand/pose", rate_hz=recording.rate_hz, end_after_s=0.2,
                                           status_interval_s=0.2), source_side)
        async with running(source):
            await until(lambda: bool(publisher.pub.matching_status.matching), what="the source's subscription")
            await subscribed(source_side, "vmci/ros2/frames")
            await subscribed(service.session, "vmci/ros2/segments")
            await subscribed(source_side, "vmci/ros2/status")
            for junk in (b"junk", b"\x00\x01\x00\x00\xff\xff\xff\xff", bytes(4)):
                session.session.put(publisher.keyexpr, junk)
            await until(lambda: source.counters.protocol_errors == 3, what="three bad payloads counted")
            types = session.store.types

            def publish_all() -> None:
                for count, (time_ns, (x, y, z)) in enumerate(zip(times_ns, metres), 1):
                    publisher.publish(header=_stamp(session, time_ns), pose=types["geometry_msgs/msg/Pose"](
                        position=types["geometry_msgs/msg/Point"](x=x, y=y, z=z),
                        orientation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))
                    # The SDK's publisher drops what its link cannot take at once (it asks zenoh-python for a
                    # congestion control where 1.x has none): a burst of a thousand lost a hundred. A driver
                    # publishes at its rate; here every 50 poses wait for the source to have taken them.
                    if count % 50 == 0:
                        wait_for(lambda count=count: source.counters.frames >= count,
                                 what=f"the source's first {count} frames")
                publisher.close()  # its token goes: the source ends the stream

            await asyncio.to_thread(publish_all)
            await until(lambda: any(isinstance(m, EndOfStream) for m in messages.items), what="the end of the stream")
            await until(lambda: any(s.event == "end_of_stream" for s in statuses.items), what="the end in the status")
    end = next(m for m in messages.items if isinstance(m, EndOfStream))
    assert end.frames == len(times_ns) and source.counters.frames == len(times_ns)
    offline = StreamSegmenter(SegmenterParams(), source_rate_hz=recording.rate_hz)
    points = [p for time_ns, xyz in zip(times_ns, metres) for p in offline.push(time_ns / 1e9, [v * 1000.0 for v in xyz])]
    points += offline.finish()
    events = [m for m in messages.items if isinstance(m, SegmentEvent)]
    assert len(events) >= 6
    assert [(e.status, e.sample_index, e.segment_start_index, e.centre) for e in events] == [
        (p.status, p.sample_index, p.segment_start_index, p.centre) for p in points]
    kinds = [s.event for s in statuses.items if isinstance(s, BridgeStatus)]
    assert kinds.index("connected") < kinds.index("stream_started") < kinds.index("end_of_stream")
    assert any(s.event == "error" and s.detail.startswith("bad_cdr") for s in statuses.items)
    assert dict(source.poses.refused) == {"bad_cdr": 3} and source.counters.protocol_errors == 3


async def test_vmci_ros2_source_reads_one_child_frame_of_tf(
    sdk: Callable[[], ZenohSession], endpoint: str, sessions: LoopbackSessions
) -> None:
    """The program as users run it, told the type (``--type``): of the transforms of /tf it takes those of the
    child frame asked for, a stamp that never came is a gap it reports; SIGTERM stops it, exit 0."""
    hub = sessions([endpoint])
    frames: list[MocapFrame] = []
    received, statuses = Received(), Received()
    hub.declare_subscriber("vmci/tf_rig/frames", lambda s: received(s.payload.to_bytes()))
    hub.declare_subscriber("vmci/tf_rig/status", lambda s: statuses(decode_message(s.payload.to_bytes())))
    process = subprocess.Popen(
        [sys.executable, "-m", "vmci_services.cli", "ros2-source", "--topic", "/tf", "--type", "TFMessage",
         "--child-frame", "hand", "--rate", "100", "--rig", "tf_rig", "--batch-hold", "0", "--connect", endpoint],
        stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    lines = Lines(process.stderr)  # type: ignore[arg-type]
    try:
        lines.wait_for("reading /tf at 100 Hz")
        session = sdk()
        tf_hash = register(session, TF_MESSAGE)
        publisher = ROS2Publisher("/tf", TF_MESSAGE, DEFINITIONS[TF_MESSAGE], node_name="robot_state", type_hash=tf_hash)
        await until(lambda: bool(publisher.pub.matching_status.matching), what="the program's subscription")
        types = session.store.types

        def transform(time_ns: int, child: str, x: float) -> Any:
            return types["geometry_msgs/msg/TransformStamped"](
                header=_stamp(session, time_ns), child_frame_id=child, transform=types["geometry_msgs/msg/Transform"](
                    translation=types["geometry_msgs/msg/Vector3"](x=x, y=0.25, z=1.0),
                    rotation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))

        start_ns = 1_766_000_000 * 10**9
        published = [k for k in range(51) if k != 25]
        for count, k in enumerate(published, 1):
            time_ns = start_ns + k * 10_000_000
            publisher.publish(transforms=[transform(time_ns, "elbow", 9.0), transform(time_ns, "hand", k / 1000)])
            if count % 10 == 0:  # the SDK's publisher drops what its link cannot take at once: a few at a time
                await until(lambda count=count: len(received.items) == count, what=f"{count} frames of the hand")
        await until(lambda: len(received.items) == len(published), what="every frame of the hand")
        await until(lambda: any(s.event == "gap" for s in statuses.items), what="the gap reported")
        publisher.close()
    finally:
        process.send_signal(signal.SIGTERM)
        assert process.wait(30) == 0, "\n".join(lines.join())
    assert "Traceback" not in "\n".join(lines.lines)
    for payload in received.items:
        assert payload.startswith(FRAME_MAGIC)
        frames.extend(decode_frames(payload))
    assert [f.frame_number for f in frames] == published
    assert [f.markers[HAND_MARKER] for f in frames] == [(k / 1000 * 1000.0, 250.0, 1000.0) for k in published]
    assert {f.rate_hz for f in frames} == {100.0} and frames[0].time_ns == start_ns
    (gap,) = [s for s in statuses.items if s.event == "gap"]
    assert (gap.lost, gap.frame_number, gap.counters.lost, gap.counters.gaps) == (1, 26, 1, 1)


async def test_a_flood_of_publisher_tokens_costs_the_source_a_bounded_watch(
    endpoint: str, sessions: LoopbackSessions
) -> None:
    """Anyone on the network can declare tokens: 100 publishers of the topic, each with a hash of its own (built
    by the SDK's code), leave the source watching 64 and subscribed to 8 keys."""
    flooder = sessions([endpoint])
    source = Ros2Source(SourceSettings(topic="/mocap/hand/pose", rate_hz=60.0), sessions(connect=[endpoint]))
    async with running(source):
        tokens = [flooder.liveliness().declare_token(endpoint_liveliness_keyexpr(EndpointEntity(
            node=NodeEntity(domain_id=0, session_id="f00d", node_id=k, node_name=f"fake{k}"), entity_id=k,
            kind=EntityKind.PUBLISHER, name="/mocap/hand/pose", dds_type_name=dds_type_name(POSE_STAMPED),
            type_hash=f"RIHS01_{k:064x}", qos=QosProfile().encode()))) for k in range(100)]
        assert source.watch is not None
        await until(lambda: source.watch is not None and source.watch.ignored == 100 - MAX_PUBLISHERS,
                    what="the tokens beyond the watch's bound")
        await until(lambda: len(source.publishers) == MAX_PUBLISHERS, what="the publishers the source knows")
        assert len(source.subscribed) == MAX_SUBSCRIPTIONS
        for token in tokens:
            token.undeclare()
        await until(lambda: not source.publishers, what="the publishers gone")


@pytest.mark.parametrize(("argv", "says"), [
    (["ros2-source", "--topic", "1bad", "--rate", "60"], "not a ROS topic name"),
    (["ros2-source", "--topic", "/tf", "--rate", "60", "--type", "TFMessage"], "needs --child-frame"),
    (["ros2-source", "--topic", "/a", "--rate", "60", "--domain-id", "300"], "domain id"),
    (["ros2-source", "--topic", "/a", "--rate", "60", "--rig", "*"], "not a rig name"),
    (["ros2-source", "--topic", "/a", "--rate", "60", "--namespace", "lab"], "namespace"),
    (["serve", "--ros2", "--ros2-namespace", "lab"], "not an absolute ROS namespace"),
    (["serve", "--ros2", "--ros2-domain-id", "-1"], "ros2.domain_id"),
    (["serve", "--ros2-node-name", "my-node"], "not a ROS node name"),
])
def test_bad_ros2_options_are_one_line_and_exit_2(argv: list[str], says: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert vmci(argv) == 2
    err = capsys.readouterr().err.strip()
    assert says in err and len(err.splitlines()) == 1 and err.startswith(f"vmci {argv[0]}: ")


def test_serve_flags_set_the_ros2_section() -> None:
    import argparse

    from vmci_services.programs.serve import add_arguments, config_with_overrides

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    config, _ = config_with_overrides(parser.parse_args(
        ["--ros2", "--ros2-domain-id", "7", "--ros2-namespace", "/lab", "--ros2-node-name", "seg", "--ros2-bridge"]))
    assert config.ros2 == Ros2Settings(enabled=True, domain_id=7, namespace="/lab", node_name="seg", bridge=True)
    default, _ = config_with_overrides(parser.parse_args([]))
    assert default.ros2 == Ros2Settings()
