"""Configuration of the segmenter service (``vmci serve --config FILE``), validated by msgspec.

A TOML or JSON file; every field has a default, so an empty file is a valid
configuration. Errors name the file and the bad field, e.g.
``serve.toml: segmenter.rate_hz: Input should be greater than 0 (got -5)``.

Example (TOML)::

    rigs = ["lab-a", "lab-b"]      # or ["*"]: every rig on vmci/*/frames
    hand_marker = "Hand top"       # the marker segmented, by its label (vmci serve --hand-marker)
    source_rate_hz = 500           # used when frames do not carry their rate
    queue_capacity = 32768
    metrics_interval_s = 1.0
    idle_end_s = 30.0              # a rig silent this long has its stream ended; 0 = never
    gallery = "gallery.json"       # optional: name each building block (`vmci gallery`)
    max_rigs = 256                 # live rigs at most; beyond, new rigs are refused
    new_rigs_per_s = 50            # rigs taken on per second at most
    evict_after_s = 10.0           # an ended rig silent this long is forgotten

    [zenoh]
    mode = "peer"
    listen = ["tcp/127.0.0.1:7447"]
    connect = []
    config_file = "zenoh.json5"    # TLS, user/password, access control: see docs/multi-host.md

    [segmenter]                    # vmci_stream.params.SegmenterParams
    rate_hz = 20
    tentative = false

    [ros2]                         # ROS 2 over Zenoh, as rmw_zenoh publishes (docs/ros2.md)
    enabled = false                # or --ros2: events and rig status on ROS 2 topics, no bridge needed
    domain_id = 0                  # ROS_DOMAIN_ID of the ROS 2 side
    node_name = "vmci_segmenter"
    namespace = "/"                # the topics are vmci/... in it
    bridge = false                 # or --ros2-bridge: also the events on the key zenoh-bridge-ros2dds maps
"""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec
from msgspec import Meta

from vmci_stream.errors import FileFormatError
from vmci_stream.io.files import parse_problem, read_regular_file
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.params import SegmenterParams
from vmci_stream.validated import ValidatedStruct
from vmci_stream.wire.endpoints import DEFAULT_ENDPOINT
from vmci_stream.wire.keys import KEY_PREFIX, chunk_matches
from vmci_stream.wire.messages import MAX_MESSAGE_BYTES, check_json_bounds
from vmci_stream.wire.rejections import PayloadError
from vmci_stream.wire.ros2_graph import MAX_DOMAIN_ID, check_namespace, check_node_name

MAX_CONFIG_BYTES = MAX_MESSAGE_BYTES
"""The largest service configuration read (1 MiB): a configuration of every field and a thousand rigs is
about 20 kB."""

_ENDPOINT = re.compile(r"^[a-z0-9]+/\S+$")
# A rig is one key chunk: no '/', and the wildcards and verbatim marker only as key expressions allow
# ('$*' never twice in a row: Zenoh refuses '$*$*').
_RIG = re.compile(r"^(\*|[^/*$#?@]*(\$\*[^/*$#?@]+)*(\$\*)?)$")
# The prefix is whole chunks: no wildcard, no empty chunk (no leading, trailing or doubled '/').
_PREFIX = r"^[^/*$#?@]+(/[^/*$#?@]+)*$"


def _endpoints(endpoints: list[str]) -> None:
    for endpoint in endpoints:
        if not _ENDPOINT.match(endpoint):
            raise ValueError(f"{endpoint!r} is not a Zenoh endpoint like 'tcp/127.0.0.1:7447'")


class ZenohSettings(ValidatedStruct, frozen=True):
    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = msgspec.field(default_factory=lambda: [DEFAULT_ENDPOINT])
    connect: list[str] = msgspec.field(default_factory=list)
    config_file: Annotated[str, Meta(min_length=1, description=(
        "a full Zenoh configuration file (JSON5): TLS, user/password, access control; mode, listen and connect set "
        "here win over it (docs/multi-host.md). Default: $ZENOH_CONFIG if set"))] | None = None

    def __post_init__(self) -> None:
        _endpoints(self.listen)
        _endpoints(self.connect)


class Ros2Settings(ValidatedStruct, frozen=True):
    """``vmci serve``'s ROS 2 outputs: one node publishing the way rmw_zenoh does (``enabled``), and the key
    zenoh-bridge-ros2dds maps (``bridge``); both on the service's Zenoh session."""

    enabled: Annotated[bool, Meta(description=(
        "publish every segment event (as std_msgs/msg/String JSON and vmci_msgs/msg/SegmentEvent) and every rig's "
        "status (vmci_msgs/msg/RigStatus, and the metrics JSON) on ROS 2 topics, with rmw_zenoh's keys, attachments "
        "and liveliness tokens: a ROS 2 with RMW_IMPLEMENTATION=rmw_zenoh_cpp finds them (docs/ros2.md)"))] = False
    domain_id: Annotated[int, Meta(ge=0, le=MAX_DOMAIN_ID, description="the ROS 2 side's ROS_DOMAIN_ID")] = 0
    node_name: Annotated[str, Meta(description="the node that publishes, as `ros2 node list` shows it")] = (
        "vmci_segmenter")
    namespace: Annotated[str, Meta(description="the node's namespace; the topics are vmci/... in it")] = "/"
    bridge: Annotated[bool, Meta(description=(
        "also every event's JSON as a CDR std_msgs/msg/String on the plain key vmci_segment_events, which "
        "zenoh-bridge-ros2dds maps to the ROS 2 topic /vmci_segment_events"))] = False

    def __post_init__(self) -> None:
        check_node_name(self.node_name)
        check_namespace(self.namespace)


class ServiceConfig(ValidatedStruct, frozen=True):
    """What ``vmci serve`` runs: which rigs, which marker, how much buffering, which model."""

    zenoh: ZenohSettings = msgspec.field(default_factory=ZenohSettings)
    key_prefix: Annotated[str, Meta(min_length=1, pattern=_PREFIX)] = KEY_PREFIX
    rigs: Annotated[list[str], Meta(min_length=1, description=(
        "rig names or key-expression chunks ('*', 'lab-$*'): one subscriber on <prefix>/<rig>/frames each"
    ))] = msgspec.field(default_factory=lambda: ["*"])
    hand_marker: Annotated[str, Meta(min_length=1, max_length=255, description=(
        "the marker segmented as the hand, by its label in the frames (QTM's label, a C3D file's POINT:LABELS); a "
        "frame without it is refused (missing_marker), the log naming the markers it has. vmci serve --hand-marker "
        "overrides it"))] = HAND_MARKER
    source_rate_hz: Annotated[float, Meta(gt=0, le=100_000, description=(
        "source rate for frames that do not carry it"))] | None = None
    queue_capacity: Annotated[int, Meta(ge=1, le=1 << 20, description=(
        "payloads buffered in Zenoh's ring per key expression of `rigs` (all rigs it matches together; a payload is "
        "a frame or several of one rig) until the service moves them to each rig's own queue, every turn of its "
        "loop: 0.16 s of 50 rigs at 500 Hz sending each frame alone; when full the oldest is dropped. Each slot "
        "costs 256 bytes once the ring has gone round"))] = 4096
    queue_bytes: Annotated[int, Meta(ge=1 << 18, le=1 << 34, description=(
        "bytes (each payload counted with ~160 bytes of overhead) all rigs' own queues hold together: the service "
        "moves what Zenoh delivers into each rig's queue every turn and serves the queues round-robin, one payload "
        "of each per round, so a busy rig delays another by one payload at most. When full, the oldest payloads of "
        "the queue holding the most are dropped: a rig within its share never loses one to another's flood, and "
        "one rig alone (a replay as fast as possible) may use all of it. Payloads of rigs not taken on yet share "
        "one queue"))] = 32 << 20
    max_lead_s: Annotated[float, Meta(gt=0, le=86_400, description=(
        "how far a rig's stream time may run ahead of the wall clock, over the rig's life (each 1/20 s of stream is "
        "an engine step): frames beyond it are refused (ahead_of_wall_clock). A live source stays near 0; this "
        "covers the bursts a network or bridge holds back"))] = 2.0
    unpaced_rigs: Annotated[list[str], Meta(description=(
        "rig names or key-expression chunks ('replay-$*', '*') whose stream time may run ahead of the wall clock "
        "without bound: recordings replayed faster than real time (vmci replay --max, --speed above 1)"))] = (
        msgspec.field(default_factory=list))
    metrics_interval_s: Annotated[float, Meta(ge=0.01, le=3600)] = 1.0
    idle_end_s: Annotated[float, Meta(ge=0, le=86_400, description=(
        "a rig whose frames stop this long (wall clock) without an end of stream has its stream ended by the "
        "service: its last change points are flushed and what comes next is a new stream; 0 = never. Checked "
        "every metrics interval."))] = 30.0
    max_rigs: Annotated[int, Meta(ge=1, le=10_000, description=(
        "live rigs at most: a new rig beyond them is refused (counted as too_many_rigs) until one is evicted; each "
        "costs ~13 kB, two publishers and a metrics message per interval"))] = 256
    new_rigs_per_s: Annotated[float, Meta(gt=0, le=10_000, description=(
        "rigs taken on per second at most (a burst of as many): taking one on declares two publishers, ~3 ms, and "
        "a flood of names must not starve the running rigs; frames of a rig not yet taken on are refused "
        "(admission_limited)"))] = 50.0
    evict_after_s: Annotated[float, Meta(ge=0, le=86_400, description=(
        "a rig whose stream has ended (end of stream or idle_end_s) and that sent nothing since for this long is "
        "forgotten: its state, publishers and metrics go; if it comes back it starts a new run"))] = 10.0
    max_time_jump_s: Annotated[float, Meta(gt=0, le=86_400, description=(
        "a frame whose time runs further ahead of the previous frame's than the wall time between their arrivals "
        "plus this is refused (time_jump)"))] = 1.0
    clock_change_frames: Annotated[int, Meta(ge=2, le=100_000, description=(
        "this many frames in a row refused by the stream's clock that agree with each other restart the stream on "
        "their clock (stream_started reason clock_changed)"))] = 10
    segmenter: SegmenterParams = msgspec.field(default_factory=SegmenterParams)
    gallery: Annotated[str, Meta(min_length=1, description=(
        "gallery file (`vmci gallery`): each segment event names the building block it closes; relative paths "
        "from the working directory"))] | None = None
    ros2: Ros2Settings = msgspec.field(default_factory=Ros2Settings)

    def __post_init__(self) -> None:
        for rig in (*self.rigs, *self.unpaced_rigs):
            if not rig or not _RIG.match(rig):
                raise ValueError(f"{rig!r} is not a rig name or a one-chunk key expression like '*' or 'lab-$*'")

    def max_lead_s_of(self, rig: str) -> float | None:
        """The lead ``rig``'s stream time may take over the wall clock; None when it is unpaced."""
        return None if any(chunk_matches(pattern, rig) for pattern in self.unpaced_rigs) else self.max_lead_s

    def frames_key_expressions(self) -> list[str]:
        return [f"{self.key_prefix}/{rig}/frames" for rig in self.rigs]


_BOUND = re.compile(r"^Expected `\w+` (>=|<=|>|<) (\S+)$")
_BOUND_WORDS = {">": "greater than", ">=": "greater than or equal to", "<": "less than",
                "<=": "less than or equal to"}
_UNKNOWN = re.compile(r"^Object contains unknown field `(.*)`$")
_PART = re.compile(r"\.([^.\[]+)|\[(\d+)\]")


def describe_validation_error(error: msgspec.ValidationError, payload: object) -> str:
    """One line naming the bad field of ``payload``: ``segmenter.rate_hz: Input should be greater than 0 (got -5)``."""
    problem, _, at = str(error).partition(" - at `$")
    parts: list[str | int] = [int(index) if index else name for name, index in _PART.findall(at.rstrip("`"))]
    got: Any = payload
    for part in parts:
        got = got[part]  # the path msgspec names is in the payload it converted
    if unknown := _UNKNOWN.match(problem):
        return ".".join(map(str, [*parts, unknown.group(1)])) + ": unknown field"
    if bound := _BOUND.match(problem):
        problem = f"Input should be {_BOUND_WORDS[bound.group(1)]} {bound.group(2).removesuffix('.0')}"
    if not parts:  # the whole configuration, or a check of several fields that names them itself
        return problem
    # A table's own check (a __post_init__) names what it checks; the table's value would only repeat it.
    return f"{'.'.join(map(str, parts))}: {problem}" + ("" if isinstance(got, dict) else f" (got {got!r})")


def parse_config(payload: object, source: object = "<config>") -> ServiceConfig:
    try:
        return msgspec.convert(payload, ServiceConfig)
    except msgspec.ValidationError as error:
        raise FileFormatError(source, describe_validation_error(error, payload)) from None


def load_config(path: str | Path) -> ServiceConfig:
    """Read a ``.toml`` or ``.json`` service configuration; errors name the file and the field."""
    return parse_config(read_config_payload(path), path)


def read_config_payload(path: str | Path) -> object:
    """The tables and values of a ``.toml`` or ``.json`` file, not yet checked as a configuration (which of
    them the file sets is the caller's to see); FileFormatError when the file cannot be read or parsed (a FIFO
    or device, more than :data:`MAX_CONFIG_BYTES`, nested too deep, an integer too long to convert)."""
    path = Path(path)
    raw = read_regular_file(path, "service configuration", MAX_CONFIG_BYTES)
    try:
        text = check_json_bounds(raw, MAX_CONFIG_BYTES).decode("utf-8")
    except UnicodeDecodeError as error:
        raise FileFormatError(path, f"cannot read: {error}") from None
    except PayloadError as error:  # nested deeper than any configuration (TOML tables too)
        raise FileFormatError(path, str(error).removeprefix("malformed: ").replace("JSON", "text")) from None
    kind = "JSON" if path.suffix.lower() == ".json" else "TOML"
    try:
        payload = json.loads(text) if kind == "JSON" else tomllib.loads(text)
    except json.JSONDecodeError as error:
        raise FileFormatError(path, f"invalid JSON: {error.msg}", error.lineno) from None
    except tomllib.TOMLDecodeError as error:
        raise FileFormatError(path, f"invalid TOML: {error}") from None
    except ValueError as error:
        raise FileFormatError(path, f"invalid {kind}: {parse_problem(error)}") from None
    return payload
