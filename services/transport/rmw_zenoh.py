"""ROS 2 on a Zenoh session, the way rmw_zenoh does it: a node's liveliness tokens, publishers whose samples carry
rmw_zenoh's attachment, subscriptions a ROS 2 graph sees, and publishers found through their tokens.

The formats are :mod:`vmci_stream.wire.ros2_graph`'s; this module declares them. A ROS 2 with
``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` whose sessions reach ours (through its router, docs/ros2.md) lists the
node and its topics (``ros2 node list``, ``ros2 topic list``) and echoes them.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable

import zenoh

from vmci_stream.service.config import Ros2Settings
from vmci_stream.wire.messages import Metrics, SegmentEvent
from vmci_stream.wire.ros2 import (
    CDR_ENCODING,
    ROS2_KEY,
    SERVICE_TOPICS,
    encode_rig_status,
    encode_segment_event,
    encode_string_message,
)
from vmci_stream.wire.ros2_graph import (
    Endpoint,
    encode_attachment,
    endpoint_token,
    gid_of,
    node_token,
    parse_endpoint_token,
    publishers_of,
    resolve_topic,
    topic_key,
)

log = logging.getLogger("vmci.ros2")
CDR = zenoh.Encoding(CDR_ENCODING)


class Ros2Publisher:
    """One topic's publisher of a :class:`Ros2Node`: every sample with its sequence number, source timestamp
    and the publisher's GID attached. The Zenoh publisher is declared before the token that announces it, so
    that whoever finds the token can already be reached."""

    def __init__(self, node: Ros2Node, topic: str, type_name: str, entity_id: int,
                 congestion_control: zenoh.CongestionControl) -> None:
        self.topic = topic
        self.key = topic_key(node.domain_id, topic, type_name)
        self._publisher = node.session.declare_publisher(self.key, encoding=CDR,
                                                         congestion_control=congestion_control)
        token = endpoint_token(node.domain_id, node.zid, node.node_id, entity_id, "MP", node.namespace, node.name,
                               topic, type_name)
        self.gid = gid_of(token)
        self._token = node.session.liveliness().declare_token(token)
        self._sequence = 0

    def put(self, payload: bytes) -> None:
        self._sequence += 1
        self._publisher.put(payload, attachment=encode_attachment(self._sequence, time.time_ns(), self.gid))

    def undeclare(self) -> None:
        self._token.undeclare()
        self._publisher.undeclare()


class Ros2Node:
    """A ROS 2 node on an open Zenoh session: its liveliness token, and the entities it declares.

    Node and entity ids come from one counter, as rmw_zenoh's do: unique within the session, whose Zenoh id
    is in every token.
    """

    def __init__(self, session: zenoh.Session, domain_id: int, namespace: str, name: str) -> None:
        self.session = session
        self.domain_id = domain_id
        self.namespace = namespace
        self.name = name
        self.zid = str(session.info.zid())
        self._ids = itertools.count()
        self.node_id = next(self._ids)
        self._token = session.liveliness().declare_token(node_token(domain_id, self.zid, self.node_id, namespace,
                                                                    name))
        self._entities: list[Ros2Publisher | zenoh.LivelinessToken] = []

    def topic(self, name: str) -> str:
        """``name`` resolved in the node's namespace."""
        return resolve_topic(name, self.namespace)

    def publisher(self, topic: str, type_name: str,
                  congestion_control: zenoh.CongestionControl = zenoh.CongestionControl.DROP) -> Ros2Publisher:
        publisher = Ros2Publisher(self, self.topic(topic), type_name, next(self._ids), congestion_control)
        self._entities.append(publisher)
        return publisher

    def announce_subscription(self, topic: str, type_name: str) -> None:
        """Declare the token of a subscription to ``topic`` (the caller subscribes to its key): ``ros2 topic
        info`` counts it."""
        token = endpoint_token(self.domain_id, self.zid, self.node_id, next(self._ids), "MS", self.namespace,
                               self.name, self.topic(topic), type_name)
        self._entities.append(self.session.liveliness().declare_token(token))

    def close(self) -> None:
        for entity in reversed(self._entities):
            entity.undeclare()
        self._entities.clear()
        self._token.undeclare()


MAX_PUBLISHERS = 64
"""Publishers of one topic a :class:`PublisherWatch` keeps track of: a topic has one or a few; tokens beyond these
(anyone on the network can declare them) are counted in ``ignored``, not kept."""


class PublisherWatch:
    """The publishers of one topic in a domain, as their liveliness tokens come and go.

    ``on_change(publishers)`` runs on a Zenoh thread with every publisher of the topic known now (a token
    already declared counts: the subscriber asks for the history), at most :data:`MAX_PUBLISHERS`.
    """

    def __init__(self, session: zenoh.Session, domain_id: int, topic: str,
                 on_change: Callable[[dict[str, Endpoint]], None]) -> None:
        self.topic = topic
        self._domain_id = domain_id
        self._on_change = on_change
        self._lock = threading.Lock()
        self.publishers: dict[str, Endpoint] = {}
        self.ignored = 0
        """Tokens of the topic beyond :data:`MAX_PUBLISHERS`."""
        self._subscriber = session.liveliness().declare_subscriber(publishers_of(domain_id), self._on_token,
                                                                   history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        endpoint = parse_endpoint_token(key, self._domain_id)
        if endpoint is None or endpoint.topic != self.topic:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                if key not in self.publishers and len(self.publishers) >= MAX_PUBLISHERS:
                    self.ignored += 1
                    return
                self.publishers[key] = endpoint
            elif self.publishers.pop(key, None) is None:
                return
            known = dict(self.publishers)
        self._on_change(known)

    def undeclare(self) -> None:
        self._subscriber.undeclare()


class ServiceRos2Output:
    """What ``vmci serve --ros2`` (and ``--ros2-bridge``) publishes: :data:`~vmci_stream.wire.ros2.SERVICE_TOPICS`
    from one node, and the bridge-mapped key. Events wait for congestion rather than be lost; status does not."""

    def __init__(self, session: zenoh.Session, settings: Ros2Settings) -> None:
        self._node: Ros2Node | None = None
        self._event_topics: list[tuple[Ros2Publisher, Callable[[SegmentEvent, bytes], bytes]]] = []
        self._metrics_topics: list[tuple[Ros2Publisher, Callable[[Metrics, bytes], bytes]]] = []
        if settings.enabled:
            self._node = node = Ros2Node(session, settings.domain_id, settings.namespace, settings.node_name)
            for topic in SERVICE_TOPICS:
                typed = topic.type_name != "std_msgs/msg/String"
                if topic.carries == "event":
                    publisher = node.publisher(topic.name, topic.type_name, zenoh.CongestionControl.BLOCK)
                    self._event_topics.append((publisher, _typed_event if typed else _json_string))
                else:
                    publisher = node.publisher(topic.name, topic.type_name)
                    self._metrics_topics.append((publisher, _typed_status if typed else _json_string))
            log.info("ROS 2 node %s in domain %d publishing %s", node.topic(node.name), settings.domain_id,
                     ", ".join(f"{publisher.topic}" for publisher, _ in (*self._event_topics, *self._metrics_topics)))
        self._bridge = session.declare_publisher(ROS2_KEY, encoding=CDR,
                                                 congestion_control=zenoh.CongestionControl.BLOCK) \
            if settings.bridge else None

    def event(self, event: SegmentEvent, payload: bytes) -> None:
        """One segment event (``payload``: its JSON as on ``vmci/<rig>/segments``)."""
        for publisher, encode in self._event_topics:
            publisher.put(encode(event, payload))
        if self._bridge is not None:
            self._bridge.put(encode_string_message(payload.decode()))

    def metrics(self, metrics: Metrics, payload: bytes) -> None:
        """One rig's metrics (``payload``: its JSON as on ``vmci/<rig>/metrics``)."""
        for publisher, encode in self._metrics_topics:
            publisher.put(encode(metrics, payload))

    def close(self) -> None:
        if self._node is not None:
            self._node.close()
        if self._bridge is not None:
            self._bridge.undeclare()


def _json_string(_: object, payload: bytes) -> bytes:
    return encode_string_message(payload.decode())


def _typed_event(event: SegmentEvent, _: bytes) -> bytes:
    return encode_segment_event(event)


def _typed_status(metrics: Metrics, _: bytes) -> bytes:
    return encode_rig_status(metrics)

