"""ROS 2 message definitions and their RIHS01 type hashes (REP-2011), computed here from the ``.msg`` text.

rmw_zenoh puts a type's hash in every key expression and liveliness token
(:mod:`vmci_stream.wire.ros2_graph`): a subscriber whose hash differs from the
publisher's never meets it. ROS 2 computes the hash at build time
(``rosidl_generator_type_description``); this module computes the same value
from the same definitions, without ROS:

1. each ``.msg`` becomes a type description: its type name and, per field
   (constants left out, default values ignored), the name, a type id
   (``type_description_interfaces/msg/FieldType``: a base id per primitive, 1
   for a nested type, +48 for a fixed array, +96 for a bounded and +144 for an
   unbounded sequence), the array or sequence capacity, the string bound and
   the nested type's name;
2. with it, every type it refers to, directly or not, sorted by name;
3. that document as JSON with the separators ``", "`` and ``": "``, keys in
   the order above; its SHA-256 in hex after ``RIHS01_``.

Our own messages (``vmci_msgs``) are defined here too: ``python -m
vmci_stream.wire.ros2_types DIR`` writes them as the ``msg/`` files of the
interface package a ROS 2 user builds with colcon (``schemas/ros2/``, whose
``.msg`` files ``tests/test_ros2_types.py`` holds to these definitions).

Examples
--------
>>> type_hash("std_msgs/msg/String")
'RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18'
>>> dds_type_name("geometry_msgs/msg/PoseStamped")
'geometry_msgs::msg::dds_::PoseStamped_'
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
from functools import cache
from pathlib import Path
from typing import NamedTuple

INTERFACE_PACKAGE = "vmci_msgs"
"""Our interface package (``schemas/ros2/``): its name in ``package.xml`` and in the type names."""

STANDARD_DEFINITIONS: dict[str, str] = {
    # As in ROS 2 Jazzy and Kilted (rcl_interfaces, common_interfaces, geometry2), comments left out: they do not
    # count in the hash. Quaternion's defaults (w = 1) do not either.
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "std_msgs/msg/String": "string data\n",
    "geometry_msgs/msg/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/msg/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/msg/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/msg/Pose": "Point position\nQuaternion orientation\n",
    "geometry_msgs/msg/PoseStamped": "std_msgs/Header header\nPose pose\n",
    "geometry_msgs/msg/Transform": "Vector3 translation\nQuaternion rotation\n",
    "geometry_msgs/msg/TransformStamped": "std_msgs/Header header\nstring child_frame_id\nTransform transform\n",
    "tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
}
"""The standard types vmci publishes or reads, as their ``.msg`` files define them."""

SEGMENT_EVENT_MSG = """\
# One change point in a rig's hand movement, as `vmci serve --ros2` publishes it: the JSON segment_event
# (vmci_stream/wire/messages.py, schemas/segment_event.schema.json) as a typed message. Every rig's events go to
# one topic; `rig` says whose. docs/ros2.md describes the topics.

uint8 STATUS_FINAL=0
uint8 STATUS_TENTATIVE=1
uint8 STATUS_RETRACTED=2

std_msgs/Header header          # stamp: the service's wall clock just before publication; frame_id: empty
string rig                      # the rig's name, as in the Zenoh key vmci/<rig>/segments
uint64 run_id                   # segmenter run: a new value means the service restarted and sequence began at 0
uint64 epoch                    # segmenter restart counter: +1 after every end of stream
uint64 sequence                 # per rig and run, +1 for every event the service publishes
uint8 status                    # STATUS_FINAL, STATUS_TENTATIVE or STATUS_RETRACTED
uint64 sample_index             # segmentation-rate sample index of the change point
float64 time_s                  # stream time of the change point
uint64 segment_start_index      # the closed segment, from its start ...
float64 segment_start_s
uint64 segment_end_index        # ... to its exclusive end (= sample_index)
float64 segment_end_s
uint8 centre                    # winning speed-model centre (1, 2, 3 = 1/4, 1/2, 3/4; 0 for MCI)
float64 posterior
bool forced                     # nothing settled within the maximum segment length
float64 emitted_at_s            # stream time of the sample whose arrival decided the event
float64 detection_delay_s       # emitted_at_s - time_s
float64 sample_rate_hz          # segmentation rate the indices count
uint32 trigger_frame_number     # source frame whose arrival decided the event
float64 processing_latency_ms   # the triggering frame's arrival to just before publication
string label                    # name of the closed building block; empty without a gallery
float64 label_distance          # mm to the nearest example of that class; NaN without a gallery
string runner_up                # the next class; empty without a gallery
float64 runner_up_distance      # NaN without a gallery
"""

RIG_STATUS_MSG = """\
# One rig's health in `vmci serve`, every metrics interval: the JSON metrics (schemas/metrics.schema.json),
# summed up as a typed message. Counters are totals since the service started; latencies cover the interval and
# are NaN when nothing was measured in it.

std_msgs/Header header          # stamp: the service's wall clock when it measured; frame_id: empty
string rig
uint64 run_id
uint64 epoch
uint64 sequence                 # +1 for every status of this rig
float64 interval_s              # wall time the latencies cover
uint64 frames_in                # payloads received on the rig's frames key
uint64 frames_accepted
uint64 dropped                  # frames missing from the rig's frame-number sequence
uint64 occluded_frames          # accepted frames whose hand marker was occluded
uint64 gaps                     # occlusion gaps
uint64 rejected                 # rejected payloads, every kind together (the JSON metrics count each kind)
uint64 queue_depth              # payloads of this rig waiting in the service now
uint64 queue_dropped            # payloads of this rig dropped from the service's full queues
uint64 events_published
float64 latency_p50_ms          # triggering frame's arrival to event publication
float64 latency_p99_ms
float64 latency_max_ms
uint64 alive_particles          # hypotheses the rig's segmenter keeps now
uint64 state_bytes              # segmenter state memory of the rig
uint64 live_rigs                # rigs the service holds state for now
"""

OWN_DEFINITIONS: dict[str, str] = {
    f"{INTERFACE_PACKAGE}/msg/SegmentEvent": SEGMENT_EVENT_MSG,
    f"{INTERFACE_PACKAGE}/msg/RigStatus": RIG_STATUS_MSG,
}
"""The messages of our interface package, as its ``msg/`` files hold them."""

DEFINITIONS: dict[str, str] = {**STANDARD_DEFINITIONS, **OWN_DEFINITIONS}

# type_description_interfaces/msg/FieldType: a base id per primitive ...
_PRIMITIVE_IDS = {
    "int8": 2, "uint8": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7, "int64": 8, "uint64": 9,
    "float32": 10, "float64": 11, "bool": 15, "byte": 16, "string": 17, "wstring": 18,
    # ... ".msg" ``char`` is an alias of uint8 in ROS 2's IDL (a ``char`` of its own would be 13).
    "char": 3,
}
_NESTED_ID = 1
_BOUNDED_STRING_ID, _BOUNDED_WSTRING_ID = 21, 22
# ... plus one of these for arrays and sequences.
_FIXED_ARRAY, _BOUNDED_SEQUENCE, _UNBOUNDED_SEQUENCE = 48, 96, 144
EMPTY_MEMBER = "structure_needs_at_least_one_member"
"""The one uint8 member ROS 2 gives a message without fields (an IDL struct needs one)."""

_NAME = r"[a-zA-Z][a-zA-Z0-9_]*"
_FIELD = re.compile(
    rf"^(?P<base>{_NAME}(?:/{_NAME})?)(?:<=(?P<string_bound>\d+))?"
    r"(?:\[(?P<bounded><=)?(?P<size>\d*)\])?"
    rf"\s+(?P<name>{_NAME})(?P<rest>.*)$"
)


class Field(NamedTuple):
    """One field of a message: how REP-2011 describes it, and what the CDR codec needs."""

    name: str
    base: str
    """A primitive (``float64``, ``string`` ...) or a full nested type name (``std_msgs/msg/Header``)."""
    kind: str
    """``single``, ``array`` (fixed size), ``bounded`` or ``sequence`` (unbounded)."""
    capacity: int
    """The array's size or the sequence's bound; 0 otherwise."""
    string_bound: int
    """A bounded string's most characters; 0 for an unbounded one and for other types."""

    @property
    def nested(self) -> bool:
        return "/" in self.base


class DefinitionError(ValueError):
    """A ``.msg`` definition this module cannot read (ours and the standard ones it holds all read)."""


def _full_name(base: str, package: str) -> str:
    if base in _PRIMITIVE_IDS:
        return base
    if "/" in base:
        owner, name = base.split("/")
        return f"{owner}/msg/{name}"
    return f"{package}/msg/{base}"


@cache
def fields_of(type_name: str) -> tuple[Field, ...]:
    """The fields of a type this module defines (:data:`DEFINITIONS`), constants left out.

    Examples
    --------
    >>> [(f.name, f.base, f.kind) for f in fields_of("tf2_msgs/msg/TFMessage")]
    [('transforms', 'geometry_msgs/msg/TransformStamped', 'sequence')]
    """
    try:
        text = DEFINITIONS[type_name]
    except KeyError:
        raise DefinitionError(f"no definition of {type_name} here (known: {', '.join(sorted(DEFINITIONS))})") from None
    return parse_definition(text, type_name.split("/")[0])


def parse_definition(text: str, package: str) -> tuple[Field, ...]:
    """The fields of a ``.msg`` definition of ``package``; constants (``TYPE NAME=VALUE``) and comments left out.

    Examples
    --------
    >>> parse_definition("uint8 A=1\\nstring<=8[<=3] names  # bounded\\nPoint p\\n", "geometry_msgs")[0]
    Field(name='names', base='string', kind='bounded', capacity=3, string_bound=8)
    """
    fields = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        match = _FIELD.match(line)
        if match is None:
            raise DefinitionError(f"{package} line {number}: not a field or constant: {line!r}")
        rest = match["rest"].strip()
        if rest.startswith("="):  # a constant: not part of the type description
            continue
        size = match["size"]
        if match["bounded"]:
            if not size:
                raise DefinitionError(f"{package} line {number}: a bounded sequence needs its bound: {line!r}")
            kind, capacity = "bounded", int(size)
        elif size:
            kind, capacity = "array", int(size)
        elif "[" in line.split()[0]:
            kind, capacity = "sequence", 0
        else:
            kind, capacity = "single", 0
        base = _full_name(match["base"], package)
        if match["string_bound"] and base not in ("string", "wstring"):
            raise DefinitionError(f"{package} line {number}: only strings take a bound: {line!r}")
        fields.append(Field(match["name"], base, kind, capacity, int(match["string_bound"] or 0)))
    return tuple(fields)


def _type_id(field: Field) -> int:
    if field.nested:
        base = _NESTED_ID
    elif field.string_bound:
        base = _BOUNDED_WSTRING_ID if field.base == "wstring" else _BOUNDED_STRING_ID
    else:
        base = _PRIMITIVE_IDS[field.base]
    return base + {"single": 0, "array": _FIXED_ARRAY, "bounded": _BOUNDED_SEQUENCE,
                   "sequence": _UNBOUNDED_SEQUENCE}[field.kind]


def _description(type_name: str) -> dict[str, object]:
    fields = fields_of(type_name) or (Field(EMPTY_MEMBER, "uint8", "single", 0, 0),)
    return {"type_name": type_name, "fields": [
        {"name": field.name, "type": {"type_id": _type_id(field), "capacity": field.capacity,
                                      "string_capacity": field.string_bound,
                                      "nested_type_name": field.base if field.nested else ""}}
        for field in fields]}


def referenced_types(type_name: str) -> list[str]:
    """Every type ``type_name`` refers to, directly or through others, sorted by name.

    Examples
    --------
    >>> referenced_types("geometry_msgs/msg/PoseStamped")  # doctest: +NORMALIZE_WHITESPACE
    ['builtin_interfaces/msg/Time', 'geometry_msgs/msg/Point', 'geometry_msgs/msg/Pose',
     'geometry_msgs/msg/Quaternion', 'std_msgs/msg/Header']
    """
    found: set[str] = set()
    waiting = [type_name]
    while waiting:
        for field in fields_of(waiting.pop()):
            if field.nested and field.base not in found:
                found.add(field.base)
                waiting.append(field.base)
    return sorted(found)


def type_description_json(type_name: str) -> str:
    """The JSON REP-2011 hashes: the type's description and those of the types it refers to.

    Examples
    --------
    >>> print(type_description_json("std_msgs/msg/String"))  # doctest: +NORMALIZE_WHITESPACE
    {"type_description": {"type_name": "std_msgs/msg/String", "fields": [{"name": "data", "type": {"type_id": 17,
     "capacity": 0, "string_capacity": 0, "nested_type_name": ""}}]}, "referenced_type_descriptions": []}
    """
    document = {"type_description": _description(type_name),
                "referenced_type_descriptions": [_description(name) for name in referenced_types(type_name)]}
    return json.dumps(document, ensure_ascii=True, allow_nan=False, indent=None, separators=(", ", ": "))


@cache
def type_hash(type_name: str) -> str:
    """The RIHS01 hash of a type this module defines, as ROS 2 (Jazzy and later) computes it."""
    return "RIHS01_" + hashlib.sha256(type_description_json(type_name).encode()).hexdigest()


def dds_type_name(type_name: str) -> str:
    """The DDS name rmw_zenoh writes for a ROS type: ``pkg/msg/Name`` is ``pkg::msg::dds_::Name_``."""
    package, kind, name = type_name.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def ros_type_name(dds_name: str) -> str | None:
    """The ROS type a DDS name stands for (the inverse of :func:`dds_type_name`); None if it is not one.

    Examples
    --------
    >>> ros_type_name("tf2_msgs::msg::dds_::TFMessage_"), ros_type_name("TFMessage")
    ('tf2_msgs/msg/TFMessage', None)
    """
    parts = dds_name.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_"):
        return None
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def write_interface_messages(directory: Path) -> list[Path]:
    """Write our messages' ``.msg`` files into ``directory`` (the interface package's ``msg/``)."""
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for type_name, text in OWN_DEFINITIONS.items():
        path = directory / f"{type_name.rsplit('/', 1)[1]}.msg"
        path.write_text(text, encoding="utf-8")
        written.append(path)
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description="write the vmci_msgs .msg files and print every type's RIHS01 hash")
    parser.add_argument("directory", type=Path, help="the interface package's msg/ folder (schemas/ros2/msg)")
    args = parser.parse_args()
    for path in write_interface_messages(args.directory):
        print(f"wrote {path}")
    for name in DEFINITIONS:
        print(f"{name} {type_hash(name)}")


if __name__ == "__main__":
    main()
