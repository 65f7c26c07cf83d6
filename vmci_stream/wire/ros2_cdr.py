"""CDR, the bytes of a ROS 2 message on the wire, for the types of :mod:`vmci_stream.wire.ros2_types`.

ROS 2 serialises with classic CDR (XCDR1, what Fast-CDR writes for rmw_zenoh
in Jazzy and Kilted)::

    offset  size  field
    0       2     encapsulation: 00 01 little-endian (what ROS 2 writes), 00 00 big-endian
    2       2     options, 00 00
    4       ...   the fields in their definition's order, nested types inline:
                  a primitive aligned to its size (at most 8) from offset 4;
                  a string as u32 length (its NUL included), UTF-8 bytes, NUL;
                  a sequence as u32 count, then its elements; a fixed array, its elements alone

:func:`encode` writes little-endian. :func:`decode` reads either byte order and
trusts nothing: a payload over ``max_bytes``, a length or count beyond the
bytes left, a string without its NUL or not UTF-8, an unknown encapsulation
raise :class:`CdrError` (a ``ValueError``) before anything is allocated for them.

Examples
--------
>>> payload = encode("std_msgs/msg/String", {"data": "hi"})
>>> payload
b'\\x00\\x01\\x00\\x00\\x03\\x00\\x00\\x00hi\\x00'
>>> decode(payload, "std_msgs/msg/String")
{'data': 'hi'}
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from typing import Any

from vmci_stream.wire.ros2_types import Field, fields_of

CDR_ENCODING = "application/cdr"
"""The Zenoh encoding of a CDR payload."""
LITTLE_ENDIAN_HEADER = b"\x00\x01\x00\x00"
MAX_CDR_BYTES = 1 << 20
"""The largest payload :func:`decode` reads unless told otherwise: a ``tf2_msgs/msg/TFMessage`` of a thousand
transforms is about 100 kB."""

_FORMATS = {"bool": "?", "byte": "B", "char": "B", "int8": "b", "uint8": "B", "int16": "h", "uint16": "H",
            "int32": "i", "uint32": "I", "int64": "q", "uint64": "Q", "float32": "f", "float64": "d"}
_STRUCTS = {order: {name: struct.Struct(order + code) for name, code in _FORMATS.items()} for order in "<>"}
_COUNT = {order: struct.Struct(order + "I") for order in "<>"}


class CdrError(ValueError):
    """Bytes that are not a CDR message of the expected type."""


def _align(position: int, size: int) -> int:
    return -position % min(size, 8)


class _Writer:
    def __init__(self) -> None:
        self.out = bytearray(LITTLE_ENDIAN_HEADER)

    def primitive(self, base: str, value: object) -> None:
        packer = _STRUCTS["<"][base]
        self.out += bytes(_align(len(self.out) - 4, packer.size))
        try:
            self.out += packer.pack(value)
        except struct.error as error:
            raise ValueError(f"{value!r} does not fit a {base}: {error}") from None

    def count(self, value: int) -> None:
        self.primitive("uint32", value)

    def string(self, value: str) -> None:
        data = value.encode() + b"\0"
        self.count(len(data))
        self.out += data

    def value(self, field: Field, value: Any) -> None:
        if field.kind == "single":
            self.single(field.base, value)
            return
        items: Sequence[Any] = value
        if field.kind == "array" and len(items) != field.capacity:
            raise ValueError(f"{field.name} is an array of {field.capacity}, got {len(items)} items")
        if field.kind == "bounded" and len(items) > field.capacity:
            raise ValueError(f"{field.name} holds at most {field.capacity} items, got {len(items)}")
        if field.kind != "array":
            self.count(len(items))
        for item in items:
            self.single(field.base, item)

    def single(self, base: str, value: Any) -> None:
        if base in ("string", "wstring"):
            self.string(value)
        elif base in _FORMATS:
            self.primitive(base, value)
        else:
            self.message(base, value)

    def message(self, type_name: str, value: Mapping[str, Any]) -> None:
        for field in fields_of(type_name):
            self.value(field, value[field.name])


def encode(type_name: str, value: Mapping[str, Any]) -> bytes:
    """``value`` (a mapping of field names to values, nested types as mappings, sequences as lists) as a
    little-endian CDR payload of ``type_name``. ValueError when a value does not fit its field.

    Examples
    --------
    >>> encode("builtin_interfaces/msg/Time", {"sec": 1, "nanosec": 2}).hex(" ")
    '00 01 00 00 01 00 00 00 02 00 00 00'
    """
    writer = _Writer()
    writer.message(type_name, value)
    return bytes(writer.out)


class _Reader:
    def __init__(self, data: bytes, order: str) -> None:
        self.data = data
        self.position = 4
        self.structs = _STRUCTS[order]
        self.counts = _COUNT[order]

    def take(self, size: int) -> int:
        at = self.position
        if at + size > len(self.data):
            raise CdrError(f"truncated: {size} bytes needed at offset {at}, {len(self.data) - at} left")
        self.position = at + size
        return at

    def primitive(self, base: str) -> Any:
        unpacker = self.structs[base]
        self.position += _align(self.position - 4, unpacker.size)
        value = unpacker.unpack_from(self.data, self.take(unpacker.size))[0]
        if base == "bool" and self.data[self.position - 1] > 1:
            raise CdrError(f"a bool of {self.data[self.position - 1]} at offset {self.position - 1}")
        return value

    def count(self, least_bytes: int) -> int:
        """A length or count whose items take at least ``least_bytes`` each: no more than the bytes left hold."""
        self.position += _align(self.position - 4, 4)
        count: int = self.counts.unpack_from(self.data, self.take(4))[0]
        if count * least_bytes > len(self.data) - self.position:
            raise CdrError(f"a count of {count} at offset {self.position - 4}, more than the "
                           f"{len(self.data) - self.position} bytes left hold")
        return count

    def string(self) -> str:
        size = self.count(1)
        if size == 0:
            raise CdrError(f"a string without its NUL at offset {self.position - 4}")
        at = self.take(size)
        if self.data[at + size - 1] != 0:
            raise CdrError(f"a string not ending in NUL at offset {at}")
        try:
            return self.data[at:at + size - 1].decode()
        except UnicodeDecodeError as error:
            raise CdrError(f"a string at offset {at} is not UTF-8: {error}") from None

    def value(self, field: Field) -> Any:
        if field.kind == "single":
            return self.single(field.base)
        if field.kind == "array":
            count = field.capacity
        else:
            count = self.count(_least_bytes(field.base))
            if field.kind == "bounded" and count > field.capacity:
                raise CdrError(f"{field.name} holds at most {field.capacity} items, got {count}")
        return [self.single(field.base) for _ in range(count)]

    def single(self, base: str) -> Any:
        if base in ("string", "wstring"):
            return self.string()
        if base in _FORMATS:
            return self.primitive(base)
        return self.message(base)

    def message(self, type_name: str) -> dict[str, Any]:
        return {field.name: self.value(field) for field in fields_of(type_name)}


def _least_bytes(base: str) -> int:
    """The fewest bytes one item of ``base`` takes (a string: its length and NUL; a message: its fields')."""
    if base in ("string", "wstring"):
        return 5
    if base in _FORMATS:
        return _STRUCTS["<"][base].size
    least = 0
    for field in fields_of(base):
        if field.kind == "single":
            least += _least_bytes(field.base)
        elif field.kind == "array":
            least += field.capacity * _least_bytes(field.base)
        else:  # a sequence may be empty: its count alone
            least += 4
    return max(1, least)


def decode(data: bytes, type_name: str, max_bytes: int = MAX_CDR_BYTES) -> dict[str, Any]:
    """A CDR payload of ``type_name`` as a mapping of field names to values (nested types as mappings, sequences
    as lists); :class:`CdrError` for anything else. Bytes after the message (alignment padding) are ignored.

    Examples
    --------
    >>> decode(bytes.fromhex("0001 0000 ffffff7f"), "tf2_msgs/msg/TFMessage")
    Traceback (most recent call last):
    ...
    vmci_stream.wire.ros2_cdr.CdrError: a count of 2147483647 at offset 4, more than the 0 bytes left hold
    """
    if len(data) > max_bytes:
        raise CdrError(f"{len(data)} bytes, more than the {max_bytes} a {type_name} is read from")
    if len(data) < 4:
        raise CdrError(f"{len(data)} bytes, shorter than the encapsulation header")
    if data[0] != 0 or data[1] not in (0, 1):
        raise CdrError(f"encapsulation {data[:2].hex()} is not classic CDR (0000 or 0001)")
    return _Reader(data, "<" if data[1] else ">").message(type_name)
