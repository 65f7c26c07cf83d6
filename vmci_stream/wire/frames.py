"""Frames on the wire: the ``VMF1`` binary layout, and the JSON form MCAP recordings store.

Frames (hundreds per second per rig) travel in a compact binary layout, the
``VMF1`` layout below; every other message is JSON (:mod:`vmci_stream.wire.messages`).
``schemas/README.md`` documents both and the measurement behind the choice.
``encode_frame``/``decode_frame`` are the only way frames are put on or
taken off the wire; ``frame_to_json``/``frame_from_json`` are the JSON form
MCAP recordings store (in the form Foxglove reads; the binary layout it cannot).

``VMF1`` frame layout, little-endian, no padding::

    offset  size  field
    0       4     magic  b"VMF1" (format and version)
    4       8     i64    time_ns       source timestamp, integer nanoseconds
    12      4     u32    frame_number
    16      8     f64    rate_hz       source frame rate; 0 = not given
    24      1     u8     rig_len       (1..255)
    25      1     u8     marker_count  (0..255)
    26      ...   rig    UTF-8, rig_len bytes
    ...     ...   marker_count x (u8 name_len, UTF-8 name)
    ...     24*n  marker_count x 3 x f64 positions in mm, NaN where occluded

The size is fully determined by the header and the names: a payload of any
other size is rejected as ``wrong_size``.
"""

from __future__ import annotations

import math
import struct
from itertools import chain
from typing import Annotated, NamedTuple

import msgspec
from msgspec import Meta

from vmci_stream.wire.rejections import PayloadError

FRAME_MAGIC = b"VMF1"
FRAME_ENCODING = "application/vnd.vmci.vmf1"
"""The media type a ``VMF1`` frame is published with (its Zenoh encoding), so receivers need not sniff the magic."""
_FRAME_HEADER = struct.Struct("<4sqIdBB")
_FIXED_FIELDS = struct.Struct("<4sqId")
_NAMES_CACHE_LIMIT = 4096


def _nan_for_null(payload: object) -> object:
    # JSON has no NaN: recordings written before the list form stored occluded coordinates as null.
    markers = payload.get("markers") if isinstance(payload, dict) else None
    if not isinstance(markers, dict):
        return payload
    return {**payload, "markers": {name: [math.nan if c is None else c for c in xyz] if isinstance(xyz, list) else xyz
                                   for name, xyz in markers.items()}}


FrameNumber = Annotated[int, Meta(ge=0, lt=2**32)]
TimeNs = Annotated[int, Meta(ge=-(2**63), le=2**63 - 1,
                             description="source timestamp of the frame, integer nanoseconds")]
Name = Annotated[str, Meta(min_length=1, max_length=255)]
RateHz = Annotated[float, Meta(gt=0, description="source frame rate, when the source knows it")] | None


class MocapFrame(msgspec.Struct, frozen=True, kw_only=True):
    """One motion-capture frame: marker positions in millimetres, NaN where occluded.

    Constructing one checks nothing (the decoders check what they read, and a frame the codec cannot carry
    fails in :func:`encode_frame`)."""

    rig: Name
    frame_number: FrameNumber
    time_ns: TimeNs
    markers: Annotated[dict[str, tuple[float, float, float]], Meta(
        max_length=255, description="marker name -> (x, y, z) in mm")]
    rate_hz: RateHz = None


# Every default of the frame's JSON form is None: omit_defaults leaves out exactly the absent values.
class MarkerPosition(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True, omit_defaults=True):
    """One marker in a frame's JSON form; an occluded marker has only its name."""

    name: Name
    x: Annotated[float, Meta(description="mm; left out where occluded")] | None = None
    y: Annotated[float, Meta(description="mm; left out where occluded")] | None = None
    z: Annotated[float, Meta(description="mm; left out where occluded")] | None = None


class FrameRecord(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True, omit_defaults=True):
    """A motion-capture frame in the JSON form MCAP recordings store: markers as a list of ``{name, x, y, z}``
    (Foxglove's schema parser reads no maps), absent values left out rather than null."""

    rig: Name
    frame_number: FrameNumber
    time_ns: TimeNs
    markers: Annotated[list[MarkerPosition], Meta(
        max_length=255, description="marker positions in mm, in frame order")]
    rate_hz: RateHz = None


class MarkerSample(NamedTuple):
    """The one marker the segmenter needs from a frame, decoded without building a :class:`MocapFrame`."""

    rig: str
    frame_number: int
    time_ns: int
    rate_hz: float | None
    position_mm: tuple[float, float, float]


_prefix_cache: dict[tuple[str, tuple[str, ...]], bytes] = {}


def _names_prefix(rig: str, names: tuple[str, ...]) -> bytes:
    prefix = _prefix_cache.get((rig, names))
    if prefix is None:
        encoded = [name.encode() for name in names]
        if any(not 0 < len(name) < 256 for name in encoded):
            raise PayloadError("malformed", "marker names must be 1..255 bytes of UTF-8")
        rig_bytes = rig.encode()
        if not 0 < len(rig_bytes) < 256 or len(encoded) > 255:
            raise PayloadError("malformed", "rig must be 1..255 bytes of UTF-8, at most 255 markers")
        prefix = bytes((len(rig_bytes), len(encoded))) + rig_bytes + b"".join(bytes((len(n),)) + n for n in encoded)
        if len(_prefix_cache) >= _NAMES_CACHE_LIMIT:
            _prefix_cache.clear()
        _prefix_cache[(rig, names)] = prefix
    return prefix


def encode_frame(frame: MocapFrame) -> bytes:
    """The ``VMF1`` binary payload of ``frame``."""
    return encode_frame_values(frame.rig, frame.frame_number, frame.time_ns, frame.rate_hz, tuple(frame.markers),
                               list(chain.from_iterable(frame.markers.values())))


def encode_frame_values(rig: str, frame_number: int, time_ns: int, rate_hz: float | None, names: tuple[str, ...],
                        coordinates: list[float]) -> bytes:
    """``VMF1`` payload from plain values (x, y, z per name, in order), for senders that skip the model."""
    if len(coordinates) != 3 * len(names):
        raise PayloadError("malformed", f"{len(coordinates)} coordinates for {len(names)} markers")
    return b"".join((
        _FIXED_FIELDS.pack(FRAME_MAGIC, time_ns, frame_number, rate_hz or 0.0),
        _names_prefix(rig, names),
        struct.pack(f"<{len(coordinates)}d", *coordinates),
    ))


class _Names(NamedTuple):
    rig: str
    names: tuple[str, ...]
    index: dict[str, int]


# A stream repeats the same rig and marker names in every frame: parsing them once per distinct
# name block keeps the per-frame decode at a few microseconds.
_names_cache: dict[bytes, _Names] = {}
_NAMES_AT = 24  # rig_len, marker_count, rig, names follow the fixed fields


def _parse_names(block: bytes, size: int) -> _Names:
    rig_len, count = block[0], block[1]
    at = 2
    try:
        rig = block[at : at + rig_len].decode()
        at += rig_len
        names = []
        for _ in range(count):
            name_len = block[at]
            names.append(block[at + 1 : at + 1 + name_len].decode())
            at += 1 + name_len
    except IndexError:
        raise PayloadError("wrong_size", f"{size} bytes, truncated inside the names") from None
    except UnicodeDecodeError as error:
        raise PayloadError("malformed", f"rig or marker name is not UTF-8: {error}") from None
    if at != len(block):
        raise PayloadError("wrong_size", f"{size} bytes, the header and names say {size - len(block) + at}")
    if not rig:
        raise PayloadError("malformed", "empty rig name")
    if len(set(names)) != len(names):
        raise PayloadError("malformed", f"duplicate marker names {names}")
    return _Names(rig, tuple(names), {name: i for i, name in enumerate(names)})


def _parse_layout(data: bytes) -> tuple[int, int, float | None, _Names, int]:
    size = len(data)
    if data[:4] != FRAME_MAGIC:
        raise PayloadError("wrong_type", f"not a VMF1 frame (starts with {bytes(data[:8])!r})")
    if size < _FRAME_HEADER.size:
        raise PayloadError("wrong_size", f"{size} bytes, shorter than the {_FRAME_HEADER.size}-byte header")
    _, time_ns, frame_number, rate_hz, _, count = _FRAME_HEADER.unpack_from(data)
    coordinates_at = size - 24 * count
    if coordinates_at < _FRAME_HEADER.size:
        raise PayloadError("wrong_size", f"{size} bytes, too short for {count} markers")
    block = bytes(data[_NAMES_AT:coordinates_at])
    names = _names_cache.get(block)
    if names is None:
        names = _parse_names(block, size)
        if len(_names_cache) >= _NAMES_CACHE_LIMIT:
            _names_cache.clear()
        _names_cache[block] = names
    if not (math.isfinite(rate_hz) and rate_hz >= 0):
        raise PayloadError("malformed", f"rate_hz {rate_hz} is not a non-negative number")
    return time_ns, frame_number, rate_hz or None, names, coordinates_at


def _check_marker(x: float, y: float, z: float, name: str) -> None:
    # Occlusion is all three NaN; inf, or a marker only partly NaN, is a corrupt payload.
    if math.isinf(x) or math.isinf(y) or math.isinf(z) or (x != x) + (y != y) + (z != z) in (1, 2):
        raise PayloadError("non_finite", f"marker {name!r}: {[x, y, z]}")


def decode_frame(data: bytes) -> MocapFrame:
    """The frame in a ``VMF1`` payload; :class:`PayloadError` names what is wrong with a bad one."""
    time_ns, frame_number, rate_hz, names, at = _parse_layout(data)
    values = struct.unpack_from(f"<{3 * len(names.names)}d", data, at)
    triples = iter(values)
    markers = dict(zip(names.names, zip(triples, triples, triples)))
    if not math.isfinite(sum(values)):  # a finite sum proves every coordinate finite: one check per frame
        for name, xyz in markers.items():
            _check_marker(*xyz, name)
    return MocapFrame(rig=names.rig, frame_number=frame_number, time_ns=time_ns, markers=markers, rate_hz=rate_hz)


_XYZ = struct.Struct("<3d")


def _marker_layout(data: bytes, marker: str) -> tuple[MarkerSample, int, _Names, int]:
    """The marker's sample, its byte offset, the name block and where the coordinates start."""
    time_ns, frame_number, rate_hz, names, coordinates_at = _parse_layout(data)
    index = names.index.get(marker)
    if index is None:
        raise PayloadError("missing_marker", f"no marker {marker!r} in frame {frame_number}; "
                           f"markers are {list(names.names)}")
    offset = coordinates_at + 24 * index
    xyz = _XYZ.unpack_from(data, offset)
    _check_marker(*xyz, marker)
    return MarkerSample(names.rig, frame_number, time_ns, rate_hz, xyz), offset, names, coordinates_at


def decode_marker(data: bytes, marker: str) -> MarkerSample:
    """Only ``marker`` of a ``VMF1`` payload, a few microseconds (:class:`MarkerDecoder` for a stream)."""
    return _marker_layout(data, marker)[0]


class MarkerDecoder:
    """:func:`decode_marker` for a stream of frames that repeat one layout: parsed once, then one unpack.

    A rig sends the same rig name and marker names in every frame, so once a
    payload's layout is known, the next payload of the same size and name block
    only needs its times, rate and the marker's three coordinates, read by one
    precompiled struct. Any other payload takes the full parse (and its errors).

    Examples
    --------
    >>> payload = encode_frame_values("rig1", 7, 1_000_000, 500.0, ("elbow", "hand"), [0.0] * 3 + [1.0, 2.0, 3.0])
    >>> MarkerDecoder("hand").decode(payload).position_mm
    (1.0, 2.0, 3.0)
    """

    def __init__(self, marker: str) -> None:
        self.marker = marker
        self._size = -1
        self._block = b""
        self._rig = ""
        self._fields: struct.Struct | None = None

    def decode(self, data: bytes) -> MarkerSample:
        if len(data) != self._size or not data.startswith(self._block, _NAMES_AT) or not data.startswith(FRAME_MAGIC):
            return self._learn(data)
        time_ns, frame_number, rate_hz, x, y, z = self._fields.unpack_from(data)  # type: ignore[union-attr]
        if not 0.0 <= rate_hz < math.inf:
            raise PayloadError("malformed", f"rate_hz {rate_hz} is not a non-negative number")
        total = x + y + z
        if total - total != 0.0:  # not all finite: occluded (all NaN) passes, anything else is refused
            _check_marker(x, y, z, self.marker)
        return MarkerSample(self._rig, frame_number, time_ns, rate_hz or None, (x, y, z))

    def _learn(self, data: bytes) -> MarkerSample:
        sample, at, names, coordinates_at = _marker_layout(data, self.marker)
        self._fields = struct.Struct(f"<4xqId{at - _FIXED_FIELDS.size}x3d")
        self._size, self._block, self._rig = len(data), bytes(data[_NAMES_AT:coordinates_at]), names.rig
        return sample


def frame_to_json(frame: MocapFrame) -> bytes:
    """The JSON form of a frame (:class:`FrameRecord`: occluded markers without coordinates), as MCAP stores it."""
    markers = [MarkerPosition(name=name) if math.isnan(x) else MarkerPosition(name=name, x=x, y=y, z=z)
               for name, (x, y, z) in frame.markers.items()]
    return msgspec.json.encode(FrameRecord(rig=frame.rig, frame_number=frame.frame_number, time_ns=frame.time_ns,
                                    markers=markers, rate_hz=frame.rate_hz))


def frame_from_json(data: bytes | str) -> MocapFrame:
    """The frame in a JSON form: :class:`FrameRecord`, or the marker map of recordings written before it."""
    try:
        record = msgspec.json.decode(data, type=FrameRecord)
    except msgspec.DecodeError as error:
        try:
            return msgspec.convert(_nan_for_null(msgspec.json.decode(data)), MocapFrame)
        except msgspec.DecodeError:
            raise PayloadError("malformed", str(error)) from None
    markers: dict[str, tuple[float, float, float]] = {}
    for marker in record.markers:
        if marker.name in markers:
            raise PayloadError("malformed", f"duplicate marker name {marker.name!r}")
        xyz = (marker.x, marker.y, marker.z)
        if None in xyz and xyz != (None, None, None):
            raise PayloadError("non_finite", f"marker {marker.name!r} has only some of x, y, z: {xyz}")
        markers[marker.name] = (math.nan,) * 3 if marker.x is None else xyz  # type: ignore[assignment]
    return MocapFrame(rig=record.rig, frame_number=record.frame_number, time_ns=record.time_ns, markers=markers,
                      rate_hz=record.rate_hz)
