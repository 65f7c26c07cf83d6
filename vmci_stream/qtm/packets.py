"""Payloads of the QTM RT packet types: text (command, error), XML, event, no more data, and 3D data.

Builders return whole packets (header included), ready to write; parsers take
a payload (what :class:`~vmci_stream.qtm.framing.PacketDecoder` yields, or
``qtm-rt``'s ``QRTPacket.data``) and raise :class:`QtmProtocolError` naming
what is wrong.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from vmci_stream.qtm.framing import HEADER, PacketType, QtmProtocolError, encode_packet

DATA_HEADER = struct.Struct("<qII")
"""timestamp (microseconds), frame number, component count."""
COMPONENT_HEADER = struct.Struct("<II")
"""component size (this header included), component type."""
MARKERS_3D_HEADER = struct.Struct("<IHH")
"""marker count, 2D drop rate, 2D out-of-sync rate."""
MARKER_3D = struct.Struct("<3f")

COMPONENT_3D = 1
"""Component type of labelled 3D markers without residuals (``components 3d``)."""


class QtmEvent(IntEnum):
    """QTM's event codes (the one-byte payload of an event packet)."""

    CONNECTED = 1
    CONNECTION_CLOSED = 2
    CAPTURE_STARTED = 3
    CAPTURE_STOPPED = 4
    CAPTURE_FETCHING_FINISHED = 5
    CALIBRATION_STARTED = 6
    CALIBRATION_STOPPED = 7
    RT_FROM_FILE_STARTED = 8
    RT_FROM_FILE_STOPPED = 9
    WAITING_FOR_TRIGGER = 10
    CAMERA_SETTINGS_CHANGED = 11
    QTM_SHUTTING_DOWN = 12
    CAPTURE_SAVED = 13
    REPROCESSING_STARTED = 14
    REPROCESSING_STOPPED = 15
    TRIGGER = 16


_EVENTS = frozenset(QtmEvent)


@dataclass(frozen=True, slots=True)
class Frame3D:
    """One data packet's 3D component: labelled marker positions in mm, NaN where occluded."""

    timestamp_us: int
    frame_number: int
    positions: np.ndarray
    """(marker count, 3) float32, in the order of the 3D parameters' labels."""
    drop_rate: int = 0
    out_of_sync_rate: int = 0


def build_command(text: str) -> bytes:
    return _text_packet(PacketType.COMMAND, text)


def build_error(text: str) -> bytes:
    return _text_packet(PacketType.ERROR, text)


def build_xml(text: str) -> bytes:
    return _text_packet(PacketType.XML, text)


def parse_text(payload: bytes) -> str:
    """The string of a command, error or XML payload: UTF-8, terminated by one NUL."""
    if not payload.endswith(b"\0"):
        raise QtmProtocolError(f"text payload of {len(payload)} bytes is not NUL-terminated: {payload[:40]!r}")
    try:
        return payload[:-1].decode("utf-8")
    except UnicodeDecodeError as error:
        raise QtmProtocolError(f"text payload is not UTF-8: {error}") from None


def build_event(event: QtmEvent) -> bytes:
    return encode_packet(PacketType.EVENT, bytes([event]))


def parse_event(payload: bytes) -> QtmEvent:
    if len(payload) != 1:
        raise QtmProtocolError(f"event payload must be 1 byte, got {len(payload)}")
    if payload[0] not in _EVENTS:
        raise QtmProtocolError(f"unknown event code {payload[0]}")
    return QtmEvent(payload[0])


def build_no_more_data() -> bytes:
    return encode_packet(PacketType.NO_MORE_DATA)


def build_data_3d(frame: Frame3D) -> bytes:
    """A data packet holding one 3D component."""
    positions = np.ascontiguousarray(frame.positions, dtype="<f4")
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must be (markers, 3), got shape {positions.shape}")
    markers = positions.tobytes()
    component_size = COMPONENT_HEADER.size + MARKERS_3D_HEADER.size + len(markers)
    payload = b"".join(
        (
            DATA_HEADER.pack(frame.timestamp_us, frame.frame_number, 1),
            COMPONENT_HEADER.pack(component_size, COMPONENT_3D),
            MARKERS_3D_HEADER.pack(len(positions), frame.drop_rate, frame.out_of_sync_rate),
            markers,
        )
    )
    return encode_packet(PacketType.DATA, payload)


def data_3d_packet_size(marker_count: int) -> int:
    """The size, header included, of a data packet holding one 3D component of ``marker_count`` markers: what
    QTM sends for ``streamframes ... 3d``."""
    return HEADER.size + DATA_HEADER.size + COMPONENT_HEADER.size + MARKERS_3D_HEADER.size + marker_count * MARKER_3D.size


def parse_data_3d(payload: bytes) -> Frame3D:
    """The 3D component of a data packet; other components are skipped, a missing 3D one is an error.

    Every component's header is checked, after the 3D one too: ``qtm-rt``'s ``QRTPacket`` walks them all, and
    one that declares size 0 would hold it in place for up to 2^32 components. The counts and sizes a payload
    declares are checked against its length before anything is built from them.
    """
    if len(payload) < DATA_HEADER.size:
        raise QtmProtocolError(
            f"data payload of {len(payload)} bytes is shorter than its {DATA_HEADER.size}-byte header"
        )
    timestamp_us, frame_number, component_count = DATA_HEADER.unpack_from(payload, 0)
    position = DATA_HEADER.size
    room = (len(payload) - position) // COMPONENT_HEADER.size
    if component_count > room:
        raise QtmProtocolError(
            f"frame {frame_number}: data payload ends before component {room + 1} of {component_count} "
            f"(its {len(payload) - position} bytes hold at most {room} component headers)"
        )
    frame: Frame3D | None = None
    for index in range(component_count):
        if len(payload) - position < COMPONENT_HEADER.size:
            raise QtmProtocolError(
                f"frame {frame_number}: data payload ends before component {index + 1} of {component_count}"
            )
        size, component_type = COMPONENT_HEADER.unpack_from(payload, position)
        if size < COMPONENT_HEADER.size or position + size > len(payload):
            raise QtmProtocolError(
                f"frame {frame_number}: component {index + 1} (type {component_type}) declares size {size}, "
                f"but {len(payload) - position} bytes remain"
            )
        if component_type == COMPONENT_3D and frame is None:
            frame = _parse_markers_3d(payload, position + COMPONENT_HEADER.size, size - COMPONENT_HEADER.size,
                                      timestamp_us, frame_number)
        position += size
    if frame is None:
        raise QtmProtocolError(
            f"frame {frame_number}: data packet has no 3D component ({component_count} components)"
        )
    return frame


def _parse_markers_3d(payload: bytes, start: int, size: int, timestamp_us: int, frame_number: int) -> Frame3D:
    if size < MARKERS_3D_HEADER.size:
        raise QtmProtocolError(f"frame {frame_number}: 3D component of {size} bytes is shorter than its header")
    marker_count, drop_rate, out_of_sync_rate = MARKERS_3D_HEADER.unpack_from(payload, start)
    expected = MARKERS_3D_HEADER.size + marker_count * MARKER_3D.size
    if size != expected:
        raise QtmProtocolError(
            f"frame {frame_number}: 3D component declares {marker_count} markers ({expected} bytes) "
            f"but holds {size} bytes"
        )
    positions = np.frombuffer(
        payload, dtype="<f4", count=marker_count * 3, offset=start + MARKERS_3D_HEADER.size
    ).reshape(marker_count, 3)
    return Frame3D(timestamp_us, frame_number, positions, drop_rate, out_of_sync_rate)


def _text_packet(packet_type: PacketType, text: str) -> bytes:
    return encode_packet(packet_type, text.encode("utf-8") + b"\0")
