"""The ROS 2 formats of the library against independent implementations: type hashes and CDR against rosbags
(its own .msg parser, REP-2011 hasher and CDR codec, with the definitions of ROS 2 Jazzy and Kilted it ships),
rmw_zenoh's keys, tokens and attachments against zenoh-ros2-sdk's builders; and bad CDR."""

from __future__ import annotations

import math
import re
from typing import Any

import msgspec
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from zenoh_ros2_sdk.attachment import Attachment as SdkAttachment
from zenoh_ros2_sdk.discovery import _parse_liveliness_keyexpr
from zenoh_ros2_sdk.entity import EndpointEntity, EntityKind, NodeEntity
from zenoh_ros2_sdk.keyexpr import endpoint_liveliness_keyexpr, node_liveliness_keyexpr, topic_keyexpr
from zenoh_ros2_sdk.qos import QosProfile
from zenoh_ros2_sdk.utils import get_type_hash

from vmci_stream.errors import FileFormatError
from vmci_stream.service.config import parse_config
from vmci_stream.wire.frames import decode_frames
from vmci_stream.wire.messages import Metrics, Percentiles, RejectionCounts, SegmentEvent
from vmci_stream.wire.ros2 import (
    RIG_STATUS_TYPE,
    SEGMENT_EVENT_TYPE,
    SERVICE_TOPICS,
    encode_rig_status,
    encode_segment_event,
)
from vmci_stream.wire.ros2_cdr import CdrError, decode, encode
from vmci_stream.wire.ros2_graph import (
    DEFAULT_QOS,
    decode_attachment,
    encode_attachment,
    endpoint_token,
    node_token,
    parse_endpoint_token,
    resolve_topic,
    topic_key,
)
from vmci_stream.wire.ros2_poses import POSE_STAMPED, TF_MESSAGE, TRANSFORM_STAMPED, PoseFrames
from vmci_stream.wire.ros2_types import (
    DEFINITIONS,
    OWN_DEFINITIONS,
    dds_type_name,
    fields_of,
    parse_definition,
    referenced_types,
    type_hash,
)

from conftest import REPO

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
"""std_msgs/msg/String's hash, as every ROS 2 from Iron on computes it (and rmw_zenoh puts in its keys)."""
PACKAGE = REPO / "schemas" / "ros2"
FAST = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def rosbags_store(store: Stores = Stores.ROS2_JAZZY) -> Any:
    """rosbags' type store of a distribution, with our interface package's messages added from their files."""
    typestore = get_typestore(store)
    for path in sorted((PACKAGE / "msg").glob("*.msg")):
        typestore.register(get_types_from_msg(path.read_text(encoding="utf-8"), f"vmci_msgs/msg/{path.stem}"))
    return typestore


def test_the_hash_of_std_msgs_string_is_the_one_ros2_computes() -> None:
    assert type_hash("std_msgs/msg/String") == STRING_HASH


@pytest.mark.parametrize("store", [Stores.ROS2_JAZZY, Stores.ROS2_KILTED])
def test_every_hash_is_rosbags_one_for_jazzy_and_kilted(store: Stores) -> None:
    """rosbags ships each distribution's definitions and hashes them with its own code: the standard types we
    publish and read are the same in both, and so are their hashes; our own messages, read from the package's
    files by rosbags' parser, hash the same as from our definitions."""
    typestore = rosbags_store(store)
    assert {name: typestore.hash_rihs01(name) for name in DEFINITIONS} == {name: type_hash(name) for name in DEFINITIONS}


def test_zenoh_ros2_sdk_computes_the_same_hashes_from_the_same_definitions() -> None:
    for name, text in DEFINITIONS.items():
        assert get_type_hash(name, text, {ref: DEFINITIONS[ref] for ref in referenced_types(name)}) == type_hash(name)


def test_the_interface_package_holds_our_definitions_and_builds_each() -> None:
    """``schemas/ros2/`` is what a ROS 2 user builds with colcon: its .msg files are the definitions whose hashes
    vmci serve puts in its keys (``python -m vmci_stream.wire.ros2_types schemas/ros2/msg`` writes them)."""
    files = {f"vmci_msgs/msg/{p.stem}": p.read_text(encoding="utf-8") for p in (PACKAGE / "msg").glob("*.msg")}
    assert files == OWN_DEFINITIONS
    cmake = (PACKAGE / "CMakeLists.txt").read_text(encoding="utf-8")
    assert sorted(re.findall(r'"(msg/\w+\.msg)"', cmake)) == sorted(f"msg/{name.rsplit('/', 1)[1]}.msg" for name in files)
    package = (PACKAGE / "package.xml").read_text(encoding="utf-8")
    assert "<name>vmci_msgs</name>" in package and "project(vmci_msgs)" in cmake
    # Every package our messages refer to is a dependency of the package.
    used = {ref.split("/")[0] for name in OWN_DEFINITIONS for ref in referenced_types(name)} - {"vmci_msgs"}
    assert used == {"std_msgs", "builtin_interfaces"}
    assert "<depend>std_msgs</depend>" in package and "DEPENDENCIES std_msgs" in cmake  # builtin_interfaces through it


def test_definitions_read_every_form_of_field() -> None:
    fields = parse_definition(
        "# a comment\nint32 A=3\nstring B = 'x'\nfloat64 x 1.5\nuint8[4] fixed\nint16[] any\nbool[<=2] few\n"
        "string<=8 short\nwstring<=3[<=5] shorts\nHeader h\ngeometry_msgs/Point p\nchar c\n", "std_msgs")
    assert [(f.name, f.base, f.kind, f.capacity, f.string_bound) for f in fields] == [
        ("x", "float64", "single", 0, 0), ("fixed", "uint8", "array", 4, 0), ("any", "int16", "sequence", 0, 0),
        ("few", "bool", "bounded", 2, 0), ("short", "string", "single", 0, 8), ("shorts", "wstring", "bounded", 5, 3),
        ("h", "std_msgs/msg/Header", "single", 0, 0), ("p", "geometry_msgs/msg/Point", "single", 0, 0),
        ("c", "char", "single", 0, 0)]
    with pytest.raises(ValueError, match="not a field"):
        parse_definition("float64\n", "x")


def test_dds_names_are_rmw_zenohs() -> None:
    assert dds_type_name("vmci_msgs/msg/SegmentEvent") == "vmci_msgs::msg::dds_::SegmentEvent_"


def _time(ns: int) -> dict[str, int]:
    return {"sec": ns // 10**9, "nanosec": ns % 10**9}


def _transform(ns: int, child: str, xyz: tuple[float, float, float]) -> dict[str, Any]:
    return {"header": {"stamp": _time(ns), "frame_id": "world"}, "child_frame_id": child,
            "transform": {"translation": dict(zip("xyz", xyz)), "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}


def _pose(ns: int, xyz: tuple[float, float, float]) -> dict[str, Any]:
    return {"header": {"stamp": _time(ns), "frame_id": "world"},
            "pose": {"position": dict(zip("xyz", xyz)), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}


def _as_rosbags(typestore: Any, type_name: str, value: Any) -> Any:
    """``value`` (our mapping form) as rosbags' message object of ``type_name``."""
    cls = typestore.types[type_name]
    built = {}
    for field in fields_of(type_name):
        item = value[field.name]
        if field.nested:
            item = ([_as_rosbags(typestore, field.base, v) for v in item] if field.kind != "single"
                    else _as_rosbags(typestore, field.base, item))
        built[field.name] = item
    return cls(**built)


READ_TYPES = {
    POSE_STAMPED: _pose(1_700_000_000_123_456_789, (0.5, -1.25, 2.0)),
    TRANSFORM_STAMPED: _transform(5, "hand", (1.0, 2.0, 3.0)),
    TF_MESSAGE: {"transforms": [_transform(7, "hand", (1.0, 2.0, 3.0)), _transform(7, "elbow", (4.0, 5.0, 6.0))]},
}


@pytest.mark.parametrize("type_name", list(READ_TYPES))
def test_poses_rosbags_serialises_in_either_byte_order_decode_as_they_were(type_name: str) -> None:
    typestore = rosbags_store()
    message = _as_rosbags(typestore, type_name, READ_TYPES[type_name])
    for little in (True, False):
        payload = bytes(typestore.serialize_cdr(message, type_name, little_endian=little))
        assert decode(payload, type_name) == READ_TYPES[type_name]
    assert encode(type_name, READ_TYPES[type_name]) == bytes(typestore.serialize_cdr(message, type_name))


def _event(**changes: Any) -> SegmentEvent:
    fields: dict[str, Any] = dict(
        rig="lab-a", sequence=12, epoch=1, run_id=1_766_000_000_000_000_000, status="tentative", sample_index=400,
        time_s=20.0, segment_start_index=350, segment_start_s=17.5, segment_end_index=400, segment_end_s=20.0,
        centre=3, posterior=0.75, forced=True, emitted_at_s=20.6, detection_delay_s=0.6, sample_rate_hz=20.0,
        trigger_frame_number=2**32 - 1, processing_latency_ms=0.25, label="reach", label_distance=12.5,
        runner_up="grasp", runner_up_distance=30.0, wall_time_ns=1_766_000_000_987_654_321)
    return SegmentEvent(**{**fields, **changes})


def test_our_segment_events_decode_in_rosbags_as_a_ros2_node_reads_them() -> None:
    typestore = rosbags_store()
    for event in (_event(), _event(status="final", label=None, label_distance=None, runner_up=None,
                                   runner_up_distance=None, wall_time_ns=None)):
        message = typestore.deserialize_cdr(encode_segment_event(event), SEGMENT_EVENT_TYPE)
        assert (message.rig, message.run_id, message.epoch, message.sequence, message.sample_index) == (
            event.rig, event.run_id, event.epoch, event.sequence, event.sample_index)
        assert message.status == {"final": message.STATUS_FINAL, "tentative": message.STATUS_TENTATIVE}[event.status]
        assert (message.segment_start_index, message.segment_end_index, message.centre, message.forced,
                message.trigger_frame_number) == (event.segment_start_index, event.segment_end_index, event.centre,
                                                  event.forced, event.trigger_frame_number)
        assert (message.time_s, message.posterior, message.detection_delay_s) == (
            event.time_s, event.posterior, event.detection_delay_s)
        assert message.header.stamp.sec * 10**9 + message.header.stamp.nanosec == (event.wall_time_ns or 0)
        assert message.label == (event.label or "") and message.runner_up == (event.runner_up or "")
        assert (math.isnan(message.label_distance) if event.label_distance is None
                else message.label_distance == event.label_distance)


def test_a_rig_status_sums_up_its_metrics_for_rosbags() -> None:
    metrics = Metrics(rig="lab-a", sequence=3, wall_time_ns=1_766_000_000_000_000_001, interval_s=1.0, epoch=0,
                      run_id=9, frames_in=500, frames_accepted=498, dropped=2, occluded_frames=7, gaps=1,
                      rejected=RejectionCounts(time_jump=1, malformed=1), queue_depth=0, queue_capacity=1 << 25,
                      events_published=4, processing_us=Percentiles(count=0), frame_latency_ms=Percentiles(count=0),
                      latency_ms=Percentiles(count=4, p50=1.5, p99=3.0, max=3.5), alive_particles=40,
                      state_bytes=13_000, live_rigs=2)
    message = rosbags_store().deserialize_cdr(encode_rig_status(metrics), RIG_STATUS_TYPE)
    assert (message.rig, message.frames_in, message.dropped, message.rejected, message.latency_p99_ms,
            message.live_rigs, message.header.stamp.nanosec) == ("lab-a", 500, 2, 2, 3.0, 2, 1)
    idle = msgspec.structs.replace(metrics, latency_ms=Percentiles(count=0))
    assert math.isnan(rosbags_store().deserialize_cdr(encode_rig_status(idle), RIG_STATUS_TYPE).latency_p50_ms)


def test_bad_cdr_is_a_cdr_error_at_every_truncation() -> None:
    payload = encode(TF_MESSAGE, READ_TYPES[TF_MESSAGE])
    for size in range(len(payload)):
        with pytest.raises(CdrError):
            decode(payload[:size], TF_MESSAGE)
    assert decode(payload + b"\0\0\0", TF_MESSAGE) == READ_TYPES[TF_MESSAGE]  # trailing padding is allowed


@pytest.mark.parametrize(("payload", "why"), [
    (b"\x00\x01\x00\x00\xff\xff\xff\x7f", "more than the"),  # 2**31 transforms announced in 4 bytes
    (b"\x00\x07\x00\x00" + bytes(60), "not classic CDR"),
    (b"\x00\x01\x00\x00" + bytes(8) + b"\x03\x00\x00\x00ab\x01", "NUL"),
    (b"\x00\x01\x00\x00" + bytes(8) + b"\x03\x00\x00\x00\xff\xfe\x00", "not UTF-8"),
    (bytes(2 << 20), "more than the"),
])
def test_bad_cdr_says_what_is_wrong_without_reading_past_it(payload: bytes, why: str) -> None:
    type_name = TF_MESSAGE if len(payload) < 12 else POSE_STAMPED
    with pytest.raises(CdrError, match=why):
        decode(payload, type_name)


@FAST
@given(st.binary(max_size=300), st.sampled_from(list(READ_TYPES)))
def test_any_bytes_decode_or_raise_cdr_error(payload: bytes, type_name: str) -> None:
    try:
        decode(b"\x00\x01\x00\x00" + payload, type_name)
    except CdrError:
        pass


def test_poses_become_frames_numbered_by_their_stamps_and_refusals_are_counted() -> None:
    frames = PoseFrames("rig1", "Hand top", 100.0, child_frame="/hand")
    tf = [encode(TF_MESSAGE, {"transforms": [_transform(10**9 + k * 10_000_000, "elbow", (9.0, 9.0, 9.0)),
                                             _transform(10**9 + k * 10_000_000, "hand", (0.001 * k, nan, 0.0))]})
          for k, nan in ((0, 0.0), (1, 0.0), (3, math.nan), (3, 0.0), (2, 0.0))]
    made = [frame for payload in tf for frame in frames.frames(payload, TF_MESSAGE)]
    decoded = [f for payload in made for f in decode_frames(payload)]
    assert [f.frame_number for f in decoded] == [0, 1, 3]
    assert decoded[1].markers["Hand top"] == (1.0, 0.0, 0.0) and decoded[1].rate_hz == 100.0
    assert all(math.isnan(v) for v in decoded[2].markers["Hand top"])  # a NaN coordinate: occluded
    assert (frames.lost, frames.gaps, dict(frames.refused)) == (1, 1, {"not_after_previous": 2})
    frames.frames(encode(TRANSFORM_STAMPED, _transform(0, "hand", (0.0, 0.0, 0.0))), TRANSFORM_STAMPED)
    frames.frames(encode(TRANSFORM_STAMPED, _transform(5 * 10**9, "hand", (math.inf, 0.0, 0.0))), TRANSFORM_STAMPED)
    frames.frames(encode(POSE_STAMPED, _pose(5, (0.0, 0.0, 0.0)))[:-3], POSE_STAMPED)
    assert dict(frames.refused) == {"not_after_previous": 2, "unstamped": 1, "non_finite": 1, "bad_cdr": 1}
    frames.restart()
    again = frames.frames(encode(POSE_STAMPED, _pose(3, (0.0, 0.0, 0.0))), POSE_STAMPED)
    assert [decode_frames(f)[0].frame_number for f in again] == []  # a PoseStamped has no child frame "hand"
    assert [decode_frames(f)[0].frame_number for f in PoseFrames("r", "m", 60.0).frames(
        encode(POSE_STAMPED, _pose(3, (0.0, 0.0, 0.0))), POSE_STAMPED)] == [0]


def _sdk_node(zid: str, node_id: int, namespace: str, name: str) -> NodeEntity:
    return NodeEntity(domain_id=7, session_id=zid, node_id=node_id, node_name=name, namespace=namespace)


@pytest.mark.parametrize("namespace", ["/", "/lab/rig_a"])
def test_keys_and_tokens_are_those_zenoh_ros2_sdk_builds(namespace: str) -> None:
    """The SDK writes rmw_zenoh's formats with code of its own: our keys and tokens are its, character for
    character, and its discovery reads ours."""
    zid, topic, type_name = "8e1d5c2f9a", resolve_topic("vmci/segments", namespace), "vmci_msgs/msg/SegmentEvent"
    node = _sdk_node(zid, 0, namespace, "vmci_segmenter")
    assert node_token(7, zid, 0, namespace, "vmci_segmenter") == node_liveliness_keyexpr(node)
    sdk = EndpointEntity(node=node, entity_id=3, kind=EntityKind.PUBLISHER, name=topic,
                         dds_type_name=dds_type_name(type_name), type_hash=type_hash(type_name),
                         qos=QosProfile().encode())
    ours = endpoint_token(7, zid, 0, 3, "MP", namespace, "vmci_segmenter", topic, type_name)
    assert ours == endpoint_liveliness_keyexpr(sdk) and DEFAULT_QOS == QosProfile().encode()
    assert topic_key(7, topic, type_name) == topic_keyexpr(7, topic, dds_type_name(type_name), type_hash(type_name))
    parsed = _parse_liveliness_keyexpr(ours)
    assert parsed is not None and (parsed["qualified_name"], parsed["namespace"], parsed["kind"]) == (
        topic, namespace, "MP")
    endpoint = parse_endpoint_token(ours, 7)
    assert endpoint is not None and (endpoint.topic, endpoint.namespace, endpoint.entity_id) == (topic, namespace, 3)
    assert parse_endpoint_token(ours, 0) is None and parse_endpoint_token(node_token(7, zid, 0, "/", "n"), 7) is None


def test_attachments_are_those_zenoh_ros2_sdk_reads_and_writes() -> None:
    gid = bytes(range(100, 116))
    ours = encode_attachment(41, 1_766_000_000_000_000_000, gid)
    assert ours == SdkAttachment(sequence_id=41, timestamp_ns=1_766_000_000_000_000_000, gid=gid).to_bytes()
    assert tuple(decode_attachment(ours) or ()) == (41, 1_766_000_000_000_000_000, gid)
    assert decode_attachment(ours[:-1]) is None


@FAST
@given(st.dictionaries(
    st.sampled_from(["enabled", "domain_id", "node_name", "namespace", "bridge", "bogus"]),
    st.one_of(st.booleans(), st.integers(-5, 300), st.text(max_size=12),
              st.sampled_from(["/", "/lab", "/lab/rig_a", "lab", "//", "/a/", "/1a", "vmci_2", "a%b", "a*"])),
    max_size=4))
def test_any_ros2_section_is_valid_or_a_clear_error_and_valid_ones_give_valid_keys(section: dict[str, Any]) -> None:
    try:
        config = parse_config({"ros2": section}, "serve.toml")
    except FileFormatError as error:
        assert str(error).startswith("serve.toml: ros2")
        return
    settings = config.ros2
    zenoh.KeyExpr(node_token(settings.domain_id, "a1b2", 0, settings.namespace, settings.node_name))
    for topic in SERVICE_TOPICS:
        qualified = resolve_topic(topic.name, settings.namespace)
        zenoh.KeyExpr(topic_key(settings.domain_id, qualified, topic.type_name))
        zenoh.KeyExpr(endpoint_token(settings.domain_id, "a1b2", 0, 1, "MP", settings.namespace, settings.node_name,
                                     qualified, topic.type_name))


def test_names_that_are_not_ros_names_are_refused() -> None:
    for name in ("1topic", "a//b", "a b", "/a/", ""):
        with pytest.raises(ValueError, match="not a ROS topic"):
            resolve_topic(name)
    with pytest.raises(ValueError, match="namespace"):
        resolve_topic("a", "lab")
