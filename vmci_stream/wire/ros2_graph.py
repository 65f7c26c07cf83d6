"""rmw_zenoh's formats, as ROS 2's Zenoh middleware (``RMW_IMPLEMENTATION=rmw_zenoh_cpp``) writes them.

A ROS 2 node on rmw_zenoh is a Zenoh session; what ``ros2 topic list`` and
``ros2 topic echo`` find is made of three things (rmw_zenoh's
``docs/design.md``; docs/ros2.md says which distributions and what is verified):

* a topic's samples go on ``<domain>/<topic>/<DDS type name>/<type hash>``, the
  fully qualified topic without its leading slash: ``/vmci/segments`` of
  ``vmci_msgs/msg/SegmentEvent`` in domain 0 is
  ``0/vmci/segments/vmci_msgs::msg::dds_::SegmentEvent_/RIHS01_81d4...``;
* each sample carries an attachment: the publisher's sequence number (i64,
  from 1), the source timestamp (i64 ns since the epoch) and the publisher's
  GID (16 bytes, after its length as one byte), little-endian, 33 bytes;
* liveliness tokens announce the graph, one per node and one per publisher or
  subscription (``/`` in names written ``%``, ``%`` alone for ``/`` or none)::

    @ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>
    @ros2_lv/<domain>/<zid>/<node id>/<entity id>/MP/<enclave>/<namespace>/<node>/<topic>/<DDS type>/<hash>/<QoS>

  ``MS`` for a subscription. The QoS chunk writes each setting that differs
  from ROS 2's default profile, empty otherwise: ``::,10:,:,:,,`` is reliable,
  volatile, keep last 10, no deadline, lifespan or liveliness lease.

Nothing here opens a session: the programs declare these keys and tokens (`services/transport/rmw_zenoh.py`).

Examples
--------
>>> topic_key(0, "/vmci/segment_events", "std_msgs/msg/String")
'0/vmci/segment_events/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18'
>>> node_token(0, "a1b2", 3, "/", "vmci_segmenter")
'@ros2_lv/0/a1b2/3/3/NN/%/%/vmci_segmenter'
"""

from __future__ import annotations

import hashlib
import re
import struct
from typing import NamedTuple

from vmci_stream.wire.ros2_types import dds_type_name, type_hash

ADMIN_SPACE = "@ros2_lv"
NO_ENCLAVE = "%"
DEFAULT_QOS = "::,10:,:,:,,"
"""ROS 2's default QoS profile (reliable, volatile, keep last 10) in a token: what our publishers offer."""
MAX_DOMAIN_ID = 232
"""The largest ROS domain id (ROS 2's ``ROS_DOMAIN_ID`` range: 0 to 232)."""
GID_BYTES = 16
"""A GID's size in ROS 2 Jazzy and later (``RMW_GID_STORAGE_SIZE``)."""
_ATTACHMENT = struct.Struct(f"<qqB{GID_BYTES}s")
ATTACHMENT_BYTES = _ATTACHMENT.size

_TOKEN = r"[A-Za-z_][A-Za-z0-9_]*"
_NODE_NAME = re.compile(rf"^{_TOKEN}$")
_NAMESPACE = re.compile(rf"^/({_TOKEN}(/{_TOKEN})*)?$")
_TOPIC = re.compile(rf"^/?{_TOKEN}(/{_TOKEN})*$")


def check_node_name(name: str) -> str:
    """``name`` if it is a valid ROS node name (letters, digits, underscores, not starting with a digit).

    Examples
    --------
    >>> check_node_name("vmci-segmenter")
    Traceback (most recent call last):
    ...
    ValueError: 'vmci-segmenter' is not a ROS node name (letters, digits and '_', not starting with a digit)
    """
    if not _NODE_NAME.match(name) or len(name) > 255:
        raise ValueError(f"{name!r} is not a ROS node name (letters, digits and '_', not starting with a digit)")
    return name


def check_namespace(namespace: str) -> str:
    """``namespace`` if it is a valid absolute ROS namespace such as ``/`` or ``/lab/rig_a``."""
    if not _NAMESPACE.match(namespace) or len(namespace) > 255:
        raise ValueError(f"{namespace!r} is not an absolute ROS namespace like '/' or '/lab'")
    return namespace


def check_domain_id(domain_id: int) -> int:
    if not 0 <= domain_id <= MAX_DOMAIN_ID:
        raise ValueError(f"a ROS domain id is 0 to {MAX_DOMAIN_ID}, got {domain_id}")
    return domain_id


def resolve_topic(name: str, namespace: str = "/") -> str:
    """The fully qualified topic: a relative ``name`` (no leading ``/``) is resolved in ``namespace``.

    Examples
    --------
    >>> resolve_topic("vmci/segments", "/lab"), resolve_topic("/mocap/hand", "/lab")
    ('/lab/vmci/segments', '/mocap/hand')
    """
    check_namespace(namespace)
    if not _TOPIC.match(name) or len(name) > 255:
        raise ValueError(f"{name!r} is not a ROS topic name like '/mocap/hand/pose' (letters, digits, '_', '/')")
    if name.startswith("/"):
        return name
    return f"{namespace.rstrip('/')}/{name}"


def mangle(name: str) -> str:
    """A name as one key chunk: ``/`` written ``%`` (``%`` alone for the root namespace).

    Examples
    --------
    >>> mangle("/lab/vmci/segments"), mangle("/"), demangle("%lab")
    ('%lab%vmci%segments', '%', '/lab')
    """
    return name.replace("/", "%") if name and name != "/" else "%"


def demangle(chunk: str) -> str:
    return "/" if chunk == "%" else chunk.replace("%", "/")


def topic_key(domain_id: int, topic: str, type_name: str, hash_: str | None = None) -> str:
    """Where rmw_zenoh puts the samples of fully qualified ``topic`` of ``type_name`` (our hash unless given)."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(type_name)}/{hash_ or type_hash(type_name)}"


def node_token(domain_id: int, zid: str, node_id: int, namespace: str, name: str) -> str:
    """The liveliness token that announces a node."""
    return f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{node_id}/NN/{NO_ENCLAVE}/{mangle(namespace)}/{name}"


def endpoint_token(domain_id: int, zid: str, node_id: int, entity_id: int, kind: str, namespace: str, node: str,
                   topic: str, type_name: str, qos: str = DEFAULT_QOS) -> str:
    """The liveliness token that announces a publisher (``kind`` ``MP``) or subscription (``MS``) of a node."""
    if kind not in ("MP", "MS"):
        raise ValueError(f"an endpoint is MP (publisher) or MS (subscription), not {kind!r}")
    return (f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{entity_id}/{kind}/{NO_ENCLAVE}/{mangle(namespace)}/{node}/"
            f"{mangle(topic)}/{dds_type_name(type_name)}/{type_hash(type_name)}/{qos}")


def publishers_of(domain_id: int) -> str:
    """The key expression of every publisher token in ``domain_id``."""
    return f"{ADMIN_SPACE}/{domain_id}/*/*/*/MP/**"


class Endpoint(NamedTuple):
    """A publisher or subscription as its liveliness token announces it."""

    zid: str
    node_id: int
    entity_id: int
    kind: str
    namespace: str
    node: str
    topic: str
    dds_type: str
    type_hash: str
    qos: str


def parse_endpoint_token(key: str, domain_id: int) -> Endpoint | None:
    """The endpoint a liveliness token of ``domain_id`` announces; None for a token of another kind or form.

    Examples
    --------
    >>> token = endpoint_token(0, "a1b2", 3, 4, "MP", "/", "mocap", "/rig/hand", "geometry_msgs/msg/PoseStamped")
    >>> endpoint = parse_endpoint_token(token, 0)
    >>> endpoint.topic, endpoint.dds_type, endpoint.type_hash == type_hash("geometry_msgs/msg/PoseStamped")
    ('/rig/hand', 'geometry_msgs::msg::dds_::PoseStamped_', True)
    """
    chunks = key.split("/")
    if len(chunks) != 13 or chunks[0] != ADMIN_SPACE or chunks[1] != str(domain_id) or chunks[5] not in ("MP", "MS"):
        return None
    if not (chunks[3].isdigit() and chunks[4].isdigit()):
        return None
    topic = demangle(chunks[9])
    return Endpoint(zid=chunks[2], node_id=int(chunks[3]), entity_id=int(chunks[4]), kind=chunks[5],
                    namespace=demangle(chunks[7]), node=chunks[8], topic=topic if topic.startswith("/") else f"/{topic}",
                    dds_type=chunks[10], type_hash=chunks[11], qos=chunks[12])


def gid_of(token: str) -> bytes:
    """A publisher's GID, from its token (which names its session, node and entity: unique in the graph)."""
    return hashlib.sha256(token.encode()).digest()[:GID_BYTES]


class Attachment(NamedTuple):
    sequence: int
    source_timestamp_ns: int
    gid: bytes


def encode_attachment(sequence: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The attachment of one sample.

    Examples
    --------
    >>> attachment = encode_attachment(1, 2, bytes(range(16)))
    >>> len(attachment), decode_attachment(attachment).sequence
    (33, 1)
    """
    if len(gid) != GID_BYTES:
        raise ValueError(f"a GID has {GID_BYTES} bytes, got {len(gid)}")
    return _ATTACHMENT.pack(sequence, source_timestamp_ns, GID_BYTES, gid)


def decode_attachment(data: bytes) -> Attachment | None:
    """A sample's attachment; None when it is not one (another length, or a GID that is not 16 bytes)."""
    if len(data) != ATTACHMENT_BYTES:
        return None
    sequence, timestamp, gid_length, gid = _ATTACHMENT.unpack(data)
    return Attachment(sequence, timestamp, gid) if gid_length == GID_BYTES else None
