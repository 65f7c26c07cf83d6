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

A frame's size is fully determined by its header and names. A payload holds
one frame, or up to ``MAX_FRAMES_PER_PAYLOAD`` frames of one rig back to back
(oldest first), each a complete ``VMF1`` frame: a source at hundreds of hertz
sends a few frames per message, because the receiver's cost is mostly per
message (Zenoh's receive path and the wake-up of its loop), not per byte. A
payload whose frames do not end exactly at its end is rejected as ``wrong_size``.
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
MAX_FRAMES_PER_PAYLOAD = 64
"""Most frames one payload may hold: bounds what one message costs the receiver before it is refused."""
MAX_MARKERS = 255
MAX_NAME_BYTES = 255
"""What one ``VMF1`` frame carries: it counts its markers, and the UTF-8 bytes of each name (the rig's too), in
one byte."""
MAX_FRAME_BYTES = _FRAME_HEADER.size + MAX_NAME_BYTES + MAX_MARKERS * (1 + MAX_NAME_BYTES) + MAX_MARKERS * 24
"""The largest one ``VMF1`` frame can be: a 255-byte rig name and 255 markers with 255-byte names."""
MAX_PAYLOAD_BYTES = 128 << 10
"""Most bytes a frames payload may have; a receiver refuses a larger one before copying it out of Zenoh.

Zenoh's queue bounds the payloads it holds by count, not size, and taking one out copies it: a flood
of 1 MB payloads outran that copy and grew ``vmci serve`` from 57 to 578 MB (``vmci drill``), while refusing
them by their length alone kept it under 100 MB. One frame of any layout fits, and a source's
:class:`FrameBatcher` keeps its payloads under this: a 25-frame payload of a 500 Hz rig with 50
named markers is about 50 kB."""


def _nan_for_null(payload: object) -> object:
    # JSON has no NaN: recordings written before the list form stored occluded coordinates as null.
    if not isinstance(payload, dict) or not isinstance(markers := payload.get("markers"), dict):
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


BATCH_HOLD_S = 0.05
"""How long a source may hold a frame to send it with later ones, by default: one period of the segmenter's
default 20 Hz. A message then carries the frames of one segmentation sample (25 at 500 Hz, 3 at 60 Hz) and
ends with the frame that completes it (:class:`FrameBatcher`), so segment events wait for no held frame;
only other consumers of the raw frames see them up to 50 ms late. A receiver's cost is mostly per message
(thread wake-ups), whatever its size: a bare Zenoh subscriber fed one 500 Hz rig takes about a fifth of the
CPU at 25 frames per message that it takes at one (``vmci bench --footprint``)."""


MAX_HELD_NS = 250_000_000
"""Most time a frame is taken to have waited at its source (:func:`held_ns`): sources hold frames for
tens of milliseconds, and a payload's times are not trusted further."""


def held_ns(time_ns: int, last_time_ns: int) -> int:
    """How long the source held a frame (at ``time_ns``) to send it with later ones, up to the payload's last
    frame (at ``last_time_ns``), in source time: its arrival alone would have been that much earlier."""
    return min(max(last_time_ns - time_ns, 0), MAX_HELD_NS)


def frames_per_message(rate_hz: float, hold_s: float = BATCH_HOLD_S) -> int:
    """Frames a source at ``rate_hz`` sends per message so that none waits longer than ``hold_s`` (at least 1).

    Examples
    --------
    >>> frames_per_message(500.0), frames_per_message(60.0), frames_per_message(500.0, hold_s=0.0)
    (25, 3, 1)
    """
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be a positive number, got {rate_hz}")
    if not (math.isfinite(hold_s) and hold_s >= 0):
        raise ValueError(f"hold_s must be a non-negative number of seconds, got {hold_s}")
    return max(1, min(MAX_FRAMES_PER_PAYLOAD, int(rate_hz * hold_s + 1e-9)))


_FRAME_NUMBER = struct.Struct("<I")


def _occlusions(frame: bytes) -> tuple[bool, ...]:
    """Which markers of an encoded frame are occluded (NaN), in frame order."""
    count = frame[_NAMES_AT + 1]
    values = struct.unpack_from(f"<{3 * count}d", frame, len(frame) - 24 * count)
    return tuple(x != x for x in values[::3])


class FrameBatcher:
    """One rig's ``VMF1`` frames grouped into payloads of up to ``frames`` frames, oldest first.

    Frames go out in groups on the stream's grid of frame numbers: the stream's first frame alone, then
    each group ends with the frame numbered ``first + n * frames``. The segmenter samples every
    ``factor``-th frame from a stream's first (:class:`~vmci_stream.stream.signal.Downsampler`; bridged
    occlusions and lost frames keep its count in step with the frame numbers), so when ``frames`` divides
    the factor (as the default hold makes it: 25 frames from 500 Hz to 20 Hz) every frame it samples ends
    its payload and waits for no later frame. A frame in which an occluded marker reappears goes out at
    once with what is held: it completes the samples bridged across the occlusion, which can decide
    change points. Frames so large that ``frames`` of them would not fit in ``MAX_PAYLOAD_BYTES`` go fewer
    to a message (a divisor of ``frames``, so that groups still end on the sampled frames), and a frame of
    another size starts a new grid. A source sends what is held with :meth:`flush` when its stream pauses
    (the hold time runs out), so that no frame waits for a next one that may not come, and calls
    :meth:`end_stream` when a stream ends.

    Examples
    --------
    >>> batcher = FrameBatcher(2)
    >>> payloads = [encode_frame_values("rig1", k, k * 2_000_000, 500.0, ("hand",), [0.0, 0.0, float(k)])
    ...             for k in range(4)]
    >>> [batcher.add(p) is not None for p in payloads], batcher.held
    ([True, False, True, False], 1)
    >>> [sample.position_mm[2] for sample in MarkerDecoder("hand").decode_all(batcher.end_stream())]
    [3.0]
    """

    def __init__(self, frames: int) -> None:
        if not (isinstance(frames, int) and 1 <= frames <= MAX_FRAMES_PER_PAYLOAD):
            raise ValueError(f"frames per message must be an integer in 1..{MAX_FRAMES_PER_PAYLOAD}, got {frames!r}")
        self.frames = frames
        self._group_frames = frames
        """``frames``, or fewer where the stream's frames are so large that as many would not fit in
        ``MAX_PAYLOAD_BYTES``; fixed with the grid."""
        self._frame_bytes = 0
        self._held: list[bytes] = []
        self._held_since = 0.0
        self._first: int | None = None
        """The stream's first frame number: the grid's origin."""
        self._group = 0
        self._occluded: tuple[bool, ...] = ()

    @property
    def held(self) -> int:
        """Frames waiting to be sent."""
        return len(self._held)

    def due(self, hold_s: float) -> float | None:
        """When the held frames must be sent (the first one's :meth:`add` time plus ``hold_s``); None if none is."""
        return self._held_since + hold_s if self._held else None

    def add(self, frame: bytes, now: float = 0.0) -> bytes | None:
        """Hold one encoded frame, added at time ``now`` (any clock, for :meth:`due`); the payload to send when
        there is one (its group is complete, or the frame must go at once)."""
        if self.frames == 1:
            return frame
        number = _FRAME_NUMBER.unpack_from(frame, 12)[0]
        occluded = _occlusions(frame)
        reappeared = len(occluded) == len(self._occluded) and any(
            was_hidden and not is_hidden for was_hidden, is_hidden in zip(self._occluded, occluded))
        self._occluded = occluded
        # A new stream, a new numbering, or frames of another layout (whose size the grid's group was made for).
        new_grid = self._first is None or not 0 <= number - self._first < 2**31 or len(frame) != self._frame_bytes
        if new_grid:
            self._first = number
            self._frame_bytes = len(frame)
            # What is held (frames of the old size, fewer than its group) and one frame of any size must fit too;
            # a divisor of ``frames``, so that groups still end on the frames the segmenter samples.
            fit = (MAX_PAYLOAD_BYTES - MAX_FRAME_BYTES) // len(frame)
            self._group_frames = max(n for n in range(1, self.frames + 1) if self.frames % n == 0 and n <= max(fit, 1))
        frames = self._group_frames
        offset = number - self._first
        group = -(-offset // frames)
        # What is held belongs to an earlier grid, or to a group whose last frame was lost: it goes first.
        out = self._held[:] if new_grid or group != self._group else []
        if out:
            self._held.clear()
        if not self._held:
            self._held_since = now
        self._group = group
        self._held.append(frame)
        if offset % frames == 0 or reappeared:
            out += self._held
            self._held.clear()
        return b"".join(out) if out else None

    def flush(self) -> bytes | None:
        """The payload of the held frames (None when none is held); nothing is held afterwards."""
        if not self._held:
            return None
        payload = b"".join(self._held)
        self._held.clear()
        return payload

    def end_stream(self) -> bytes | None:
        """:meth:`flush`, and the next frame starts a new stream (and grid)."""
        self._first = None
        self._occluded = ()
        return self.flush()


class _Names(NamedTuple):
    rig: str
    names: tuple[str, ...]
    by_name: dict[str, int]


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


def split_frames(data: bytes) -> list[bytes]:
    """The ``VMF1`` frames of a payload, oldest first (a one-frame payload is returned as it is).

    Only the framing is checked here (magic, sizes, the frame count); each frame's content is checked
    when it is decoded.
    """
    size = len(data)
    if size > MAX_PAYLOAD_BYTES:
        raise PayloadError("wrong_size", f"{size} bytes, over the {MAX_PAYLOAD_BYTES} bytes a frames payload may have")
    frames: list[bytes] = []
    at = 0
    while at < size:
        if len(frames) == MAX_FRAMES_PER_PAYLOAD:
            raise PayloadError("malformed", f"more than {MAX_FRAMES_PER_PAYLOAD} frames in one payload")
        if not data.startswith(FRAME_MAGIC, at):
            raise PayloadError("wrong_type", f"not a VMF1 frame at byte {at} (starts with {bytes(data[at:at + 8])!r})")
        names_at = at + _FRAME_HEADER.size
        if names_at > size:
            raise PayloadError("wrong_size", f"{size} bytes, truncated inside the header of the frame at byte {at}")
        end = names_at + data[at + _NAMES_AT]
        for _ in range(data[at + _NAMES_AT + 1]):
            if end >= size:
                raise PayloadError("wrong_size", f"{size} bytes, truncated inside the names of the frame at byte {at}")
            end += 1 + data[end]
        end += 24 * data[at + _NAMES_AT + 1]
        if end > size:
            raise PayloadError("wrong_size", f"{size} bytes, truncated inside the frame at byte {at}")
        if at == 0 and end == size:
            return [data]
        frames.append(bytes(data[at:end]))
        at = end
    if not frames:
        raise PayloadError("wrong_size", "an empty payload")
    return frames


def decode_frames(data: bytes) -> list[MocapFrame]:
    """Every frame of a payload of one or more ``VMF1`` frames, oldest first (:func:`decode_frame` each)."""
    return [decode_frame(frame) for frame in split_frames(data)]


_XYZ = struct.Struct("<3d")


def _marker_layout(data: bytes, marker: str) -> tuple[MarkerSample, int, _Names, int]:
    """The marker's sample, its byte offset, the name block and where the coordinates start."""
    time_ns, frame_number, rate_hz, names, coordinates_at = _parse_layout(data)
    index = names.by_name.get(marker)
    if index is None:
        raise PayloadError("missing_marker", f"no marker {marker!r} in frame {frame_number}; "
                           f"markers are {list(names.names)}")
    offset = coordinates_at + 24 * index
    xyz: tuple[float, float, float] = _XYZ.unpack_from(data, offset)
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

    def decode_all(self, data: bytes) -> list[MarkerSample]:
        """The marker of every frame of a payload of one or more ``VMF1`` frames, oldest first; one bad frame
        refuses the whole payload.

        Frames of one layout back to back are read at fixed offsets, with no split.
        """
        size = self._size
        if len(data) == size:
            return [self.decode(data)]
        count = len(data) // size if size > 0 else 0
        if count < 2 or count * size != len(data) or count > MAX_FRAMES_PER_PAYLOAD or len(data) > MAX_PAYLOAD_BYTES:
            return [self.decode(frame) for frame in split_frames(data)]
        block, magic, fields, names_at = self._block, FRAME_MAGIC, self._fields, _NAMES_AT
        samples = []
        for at in range(0, len(data), size):
            if not (data.startswith(magic, at) and data.startswith(block, at + names_at)):
                return [self.decode(frame) for frame in split_frames(data)]
            samples.append(self._sample(*fields.unpack_from(data, at)))  # type: ignore[union-attr]
        return samples

    def decode(self, data: bytes) -> MarkerSample:
        if len(data) != self._size or not data.startswith(self._block, _NAMES_AT) or not data.startswith(FRAME_MAGIC):
            return self._learn(data)
        return self._sample(*self._fields.unpack_from(data))  # type: ignore[union-attr]

    def _sample(self, time_ns: int, frame_number: int, rate_hz: float, x: float, y: float, z: float) -> MarkerSample:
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
