"""Packet framing of the QTM RT protocol: ``u32 size`` (header included), ``u32 type``, payload.

The decoder is incremental (feed it whatever the socket delivered) and
strict: a size below the header's, above the limit, or an unknown type is a
:class:`QtmProtocolError` at once, because a peer that sent one has lost
framing and nothing after it can be trusted. (``qtm-rt``'s own receiver spins
forever on a zero size and buffers without bound on a huge one.) The limit
can be set per packet type (:meth:`PacketDecoder.limit`): a client that knows
how large a 3D frame of its markers is refuses a larger one on its header,
before buffering any of it.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from enum import IntEnum

HEADER = struct.Struct("<II")
DEFAULT_MAX_PACKET_SIZE = 16 * 1024 * 1024
"""Far above any 3D frame or parameters document QTM sends, far below what would exhaust memory."""


class QtmProtocolError(ValueError):
    """The peer broke the QTM RT protocol; the message says how."""


class PacketType(IntEnum):
    ERROR = 0
    COMMAND = 1
    XML = 2
    DATA = 3
    NO_MORE_DATA = 4
    C3D_FILE = 5
    EVENT = 6
    DISCOVER = 7
    QTM_FILE = 8


_PACKET_TYPES = frozenset(PacketType)

@dataclass(frozen=True, slots=True)
class Packet:
    type: PacketType
    payload: bytes


def encode_packet(packet_type: PacketType, payload: bytes = b"") -> bytes:
    return HEADER.pack(HEADER.size + len(payload), packet_type) + payload


class PacketDecoder:
    """Cuts a QTM RT byte stream into :class:`Packet` s.

    ``feed`` bytes as they arrive, then drain complete packets with
    ``packets()``. After a framing error the decoder stays failed: every later
    call raises the same error. ``max_packet_size`` bounds every packet type
    that :meth:`limit` has not bounded on its own.
    """

    def __init__(self, max_packet_size: int = DEFAULT_MAX_PACKET_SIZE) -> None:
        if max_packet_size < HEADER.size:
            raise ValueError(f"max_packet_size must be at least {HEADER.size}, got {max_packet_size}")
        self._max_packet_size = max_packet_size
        self._limits: dict[PacketType, tuple[int, str]] = {}
        """Per packet type: the largest size accepted, and what that size is for (said in the error)."""
        self._buffer = bytearray()
        self._error: QtmProtocolError | None = None
        self._offset = 0
        """Stream offset of the buffer's first byte, so errors can say where the stream broke."""

    @property
    def buffered(self) -> int:
        """Bytes received that do not yet make a complete packet."""
        return len(self._buffer)

    def limit(self, packet_type: PacketType, max_size: int, what: str) -> None:
        """Refuse ``packet_type`` packets above ``max_size`` bytes (header included), ``what`` saying why in the
        error, e.g. "a 3D frame of 2 markers"; checked on each packet's header, before its payload is buffered."""
        if max_size < HEADER.size:
            raise ValueError(f"max_size must be at least {HEADER.size}, got {max_size}")
        self._limits[packet_type] = (max_size, what)

    def feed(self, data: bytes) -> None:
        self._raise_if_failed()
        self._buffer += data

    def packets(self) -> Iterator[Packet]:
        """Yield every complete packet buffered; raise :class:`QtmProtocolError` on a malformed header."""
        self._raise_if_failed()
        buffer = self._buffer
        position = 0
        try:
            while len(buffer) - position >= HEADER.size:
                size, type_code = HEADER.unpack_from(buffer, position)
                self._check_header(size, type_code, self._offset + position)
                if len(buffer) - position < size:
                    break
                payload = bytes(buffer[position + HEADER.size : position + size])
                position += size
                yield Packet(PacketType(type_code), payload)
        finally:
            del buffer[:position]
            self._offset += position

    def close(self) -> None:
        """Declare the end of the stream: raise if it ended inside a packet."""
        self._raise_if_failed()
        if not self._buffer:
            return
        if len(self._buffer) < HEADER.size:
            raise self._fail(
                f"stream ended inside a packet header at byte {self._offset}: "
                f"{len(self._buffer)} of {HEADER.size} header bytes received"
            )
        size, _ = HEADER.unpack_from(self._buffer, 0)
        raise self._fail(
            f"stream ended inside a packet at byte {self._offset}: {len(self._buffer)} of {size} bytes received"
        )

    def _check_header(self, size: int, type_code: int, at: int) -> None:
        if size < HEADER.size:
            raise self._fail(f"packet at byte {at} declares size {size}, below the {HEADER.size}-byte header")
        if type_code not in _PACKET_TYPES:
            raise self._fail(f"packet at byte {at} has unknown type {type_code}")
        limit, what = self._limits.get(PacketType(type_code), (self._max_packet_size, ""))
        if size > limit:
            raise self._fail(
                f"packet at byte {at} declares size {size}, above the limit of {limit} bytes"
                + (f" for {what}" if what else "")
            )

    def _fail(self, message: str) -> QtmProtocolError:
        self._error = QtmProtocolError(message)
        return self._error

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            raise self._error
