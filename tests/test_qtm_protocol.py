"""The QTM RT protocol layer: framing, packets, parameters; cross-checked against qtm-rt's own parsers."""

from __future__ import annotations

import itertools
import math
import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from qtm_rt.packet import QRTEvent, QRTPacket, QRTPacketType
from qtm_rt.receiver import Receiver

from vmci_stream.qtm.framing import HEADER, Packet, PacketDecoder, PacketType, QtmProtocolError, encode_packet
from vmci_stream.qtm.packets import (
    COMPONENT_HEADER,
    DATA_HEADER,
    MARKERS_3D_HEADER,
    Frame3D,
    QtmEvent,
    build_command,
    build_data_3d,
    build_error,
    build_event,
    build_no_more_data,
    build_xml,
    parse_data_3d,
    parse_event,
    parse_text,
)
from vmci_stream.qtm.parameters import Parameters, build_parameters_xml, parse_parameters

POSITIONS = np.array([[1.5, -2.25, 300.0], [np.nan, np.nan, np.nan], [-1e3, 0.0, 7.125]], dtype=np.float32)


def decode_all(data: bytes, chunks: list[int] | None = None) -> list[Packet]:
    decoder = PacketDecoder()
    packets: list[Packet] = []
    cuts = [0, *sorted(chunks or []), len(data)]
    for start, end in itertools.pairwise(cuts):
        decoder.feed(data[start:end])
        packets.extend(decoder.packets())
    decoder.close()
    return packets


STREAM = b"".join([
    build_command("QTM RT Interface connected"),
    build_xml("<QTM_Parameters_Ver_1.25/>"),
    build_event(QtmEvent.RT_FROM_FILE_STARTED),
    build_data_3d(Frame3D(123_456_789, 42, POSITIONS)),
    build_no_more_data(),
    build_error("Parse error"),
])


@given(st.lists(st.integers(min_value=0, max_value=len(STREAM)), max_size=12))
def test_packets_come_out_whole_however_the_stream_is_cut(cuts: list[int]) -> None:
    packets = decode_all(STREAM, cuts)
    assert [packet.type for packet in packets] == [
        PacketType.COMMAND, PacketType.XML, PacketType.EVENT, PacketType.DATA, PacketType.NO_MORE_DATA,
        PacketType.ERROR,
    ]
    assert parse_text(packets[0].payload) == "QTM RT Interface connected"
    assert packets[4].payload == b""


def test_header_is_little_endian_size_including_header_then_type() -> None:
    assert build_command("version 1.25") == struct.pack("<II", 8 + 13, 1) + b"version 1.25\0"
    assert build_event(QtmEvent.CAPTURE_STOPPED) == struct.pack("<II", 9, 6) + b"\x04"


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (HEADER.pack(0, 1), "declares size 0, below the 8-byte header"),
        (HEADER.pack(7, 1) + b"x", "declares size 7, below the 8-byte header"),
        (HEADER.pack(1 << 31, 3), f"declares size {1 << 31}, above the limit"),
        (HEADER.pack(8, 42), "unknown type 42"),
        (build_no_more_data() + HEADER.pack(3, 1), "packet at byte 8 declares size 3"),
    ],
)
def test_malformed_headers_are_rejected_with_where_and_why(data: bytes, message: str) -> None:
    decoder = PacketDecoder()
    decoder.feed(data)
    with pytest.raises(QtmProtocolError, match=message):
        list(decoder.packets())
    with pytest.raises(QtmProtocolError, match=message):
        decoder.feed(build_no_more_data())


def test_valid_packets_before_a_malformed_header_are_delivered() -> None:
    decoder = PacketDecoder()
    decoder.feed(build_no_more_data() + build_error("boom") + HEADER.pack(0, 0))
    delivered = []
    with pytest.raises(QtmProtocolError, match="packet at byte 21 declares size 0"):
        for packet in decoder.packets():
            delivered.append(packet.type)
    assert delivered == [PacketType.NO_MORE_DATA, PacketType.ERROR]


def test_decoder_limit_is_configurable() -> None:
    decoder = PacketDecoder(max_packet_size=64)
    decoder.feed(build_xml("x" * 100))
    with pytest.raises(QtmProtocolError, match="above the limit of 64 bytes"):
        list(decoder.packets())


@pytest.mark.parametrize(
    ("data", "buffered", "message"),
    [
        (build_data_3d(Frame3D(0, 1, POSITIONS))[:20], 20, "stream ended inside a packet at byte 0: 20 of 76 bytes"),
        (build_no_more_data() + b"\x10\x00", 2, "stream ended inside a packet header at byte 8: 2 of 8"),
    ],
)
def test_a_stream_ending_inside_a_packet_is_reported(data: bytes, buffered: int, message: str) -> None:
    decoder = PacketDecoder()
    decoder.feed(data)
    assert [packet.type for packet in decoder.packets()] == ([PacketType.NO_MORE_DATA] if buffered == 2 else [])
    assert decoder.buffered == buffered
    with pytest.raises(QtmProtocolError, match=message):
        decoder.close()


def test_text_payloads_need_their_nul_and_utf8() -> None:
    assert parse_text("Hand top ✋\0".encode()) == "Hand top ✋"
    with pytest.raises(QtmProtocolError, match="not NUL-terminated"):
        parse_text(b"Version set to 1.25")
    with pytest.raises(QtmProtocolError, match="not UTF-8"):
        parse_text(b"\xff\xfe\0")


def test_events_are_one_known_byte() -> None:
    assert parse_event(b"\x08") is QtmEvent.RT_FROM_FILE_STARTED
    with pytest.raises(QtmProtocolError, match="must be 1 byte, got 0"):
        parse_event(b"")
    with pytest.raises(QtmProtocolError, match="unknown event code 99"):
        parse_event(b"\x63")


def test_qtm_event_codes_are_qtm_rt_s() -> None:
    assert {event.name.replace("_", "").lower(): event.value for event in QtmEvent} == {
        event.name.removeprefix("Event").lower(): event.value for event in QRTEvent if event is not QRTEvent.EventNone
    }


def test_3d_frames_round_trip_with_nan_for_occluded_markers() -> None:
    packet = decode_all(build_data_3d(Frame3D(-5, 2**32 - 1, POSITIONS, drop_rate=3, out_of_sync_rate=1)))[0]
    frame = parse_data_3d(packet.payload)
    assert (frame.timestamp_us, frame.frame_number, frame.drop_rate, frame.out_of_sync_rate) == (-5, 2**32 - 1, 3, 1)
    np.testing.assert_array_equal(frame.positions, POSITIONS)


def test_qtm_rt_reads_our_packets_as_we_wrote_them() -> None:
    received: dict[str, list[object]] = {"command": [], "xml": [], "event": [], "data": [], "error": [], "none": []}
    Receiver({
        QRTPacketType.PacketCommand: received["command"].append,
        QRTPacketType.PacketXML: received["xml"].append,
        QRTPacketType.PacketEvent: received["event"].append,
        QRTPacketType.PacketData: received["data"].append,
        QRTPacketType.PacketError: received["error"].append,
        QRTPacketType.PacketNoMoreData: received["none"].append,
    }).data_received(STREAM)
    assert received["command"] == [b"QTM RT Interface connected"]
    assert received["xml"] == [b"<QTM_Parameters_Ver_1.25/>"]
    assert received["event"] == [QRTEvent.EventRTfromFileStarted]
    assert received["error"] == [b"Parse error"]
    assert len(received["none"]) == 1
    (data,) = received["data"]
    assert isinstance(data, QRTPacket)
    assert (data.timestamp, data.framenumber) == (123_456_789, 42)
    component, markers = data.get_3d_markers()
    assert component.marker_count == 3
    for got, want in zip(markers, POSITIONS):
        assert all(a == b or (math.isnan(a) and math.isnan(b)) for a, b in zip(got, want))


def _data_payload(components: list[tuple[int, bytes]], frame_number: int = 7) -> bytes:
    body = b"".join(COMPONENT_HEADER.pack(COMPONENT_HEADER.size + len(data), kind) + data for kind, data in components)
    return DATA_HEADER.pack(1000, frame_number, len(components)) + body


def test_other_components_before_the_3d_one_are_skipped() -> None:
    markers_3d = MARKERS_3D_HEADER.pack(1, 0, 0) + struct.pack("<3f", 1, 2, 3)
    frame = parse_data_3d(_data_payload([(17, b"\x00" * 12), (1, markers_3d)]))
    np.testing.assert_array_equal(frame.positions, [[1, 2, 3]])


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b"\x00" * 10, "data payload of 10 bytes is shorter than its 16-byte header"),
        (DATA_HEADER.pack(0, 7, 2), "frame 7: data payload ends before component 1 of 2"),
        (DATA_HEADER.pack(0, 7, 1) + COMPONENT_HEADER.pack(400, 1) + b"\x00" * 8,
         "component 1 \\(type 1\\) declares size 400, but 16 bytes remain"),
        (DATA_HEADER.pack(0, 7, 1) + COMPONENT_HEADER.pack(4, 1), "declares size 4"),
        (_data_payload([(1, MARKERS_3D_HEADER.pack(5, 0, 0) + b"\x00" * 24)]),
         "frame 7: 3D component declares 5 markers \\(68 bytes\\) but holds 32 bytes"),
        (_data_payload([(1, b"\x00" * 4)]), "3D component of 4 bytes is shorter than its header"),
        (_data_payload([(17, b"\x00" * 12)]), "frame 7: data packet has no 3D component \\(1 components\\)"),
    ],
)
def test_malformed_3d_data_is_rejected_with_what_is_wrong(payload: bytes, message: str) -> None:
    with pytest.raises(QtmProtocolError, match=message):
        parse_data_3d(payload)


def test_parameters_round_trip_with_awkward_label_names() -> None:
    labels = ("Hand top", "A&B <left>", "Thumb ✋")
    document = build_parameters_xml("1.25", frequency_hz=59.94, labels=labels)
    assert parse_parameters(document) == Parameters(59.94, labels)
    assert parse_parameters(document.encode()) == Parameters(59.94, labels)
    assert parse_parameters(build_parameters_xml("1.25", labels=labels)) == Parameters(None, labels)
    assert parse_parameters(build_parameters_xml("1.20", frequency_hz=500)) == Parameters(500.0, None)


QTM_STYLE = """<QTM_Parameters_Ver_1.25>
  <The_3D>
    <AxisUpwards>+Z</AxisUpwards>
    <CalibrationTime>2024-01-01 12:00:00</CalibrationTime>
    <Labels>2</Labels>
    <Label><Name>Hand top</Name><RGBColor>255</RGBColor><Trajectory_Type>Measured</Trajectory_Type></Label>
    <Label><Name>Elbow</Name><RGBColor>255</RGBColor><Trajectory_Type>Measured</Trajectory_Type></Label>
    <Bones/>
  </The_3D>
</QTM_Parameters_Ver_1.25>"""


def test_parameters_as_qtm_lays_them_out() -> None:
    assert parse_parameters(QTM_STYLE) == Parameters(None, ("Hand top", "Elbow"))


@pytest.mark.parametrize(
    ("document", "message"),
    [
        ("<QTM_Parameters_Ver_1.25><The_3D>", "not well-formed XML"),
        ("<Parameters/>", "root is <Parameters>"),
        (QTM_STYLE.replace("<Labels>2", "<Labels>3"), "declares 3 labels but lists 2"),
        (QTM_STYLE.replace("Elbow", "Hand top"), "duplicate marker labels: \\['Hand top'\\]"),
        (QTM_STYLE.replace("<Name>Elbow</Name>", ""), "label 2 has no <Name>"),
        ("<QTM_Parameters_Ver_1.25><General/></QTM_Parameters_Ver_1.25>", "<General> section has no <Frequency>"),
        (build_parameters_xml("1.25", frequency_hz=0), "must be positive"),
        ("<QTM_Parameters_Ver_1.25><General><Frequency>fast</Frequency></General></QTM_Parameters_Ver_1.25>",
         "not a number: 'fast'"),
    ],
)
def test_malformed_parameters_are_rejected_with_what_is_wrong(document: str, message: str) -> None:
    with pytest.raises(QtmProtocolError, match=message):
        parse_parameters(document)


def test_encode_packet_is_what_the_decoder_reads() -> None:
    assert decode_all(encode_packet(PacketType.C3D_FILE, b"abc")) == [Packet(PacketType.C3D_FILE, b"abc")]
