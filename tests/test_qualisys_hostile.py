"""A hostile QTM against the bridge: every attack is logged, drops the connection and is followed by a new one;
none is a traceback, an exit, a hang or memory spent on what is then refused.

The QTMs here are small asyncio servers on 127.0.0.1 speaking the QTM framing with the library's builders;
the bridge publishes onto real Zenoh sessions on loopback (``pair``). Waits are on conditions, with timeouts.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator, Iterable
from contextlib import asynccontextmanager

import numpy as np
import pytest
import zenoh

from test_qualisys_bridge import GREETING, Received, pair, running, settings, vmci  # noqa: F401 (pair: a fixture)
from service_helpers import until
from vmci_services.programs.qualisys import LOG, LogLimit, QualisysBridge, select_markers
from vmci_stream.qtm.framing import HEADER, PacketDecoder, PacketType, QtmProtocolError
from vmci_stream.qtm.packets import (
    COMPONENT_3D,
    COMPONENT_HEADER,
    DATA_HEADER,
    MARKER_3D,
    MARKERS_3D_HEADER,
    Frame3D,
    QtmEvent,
    build_command,
    build_data_3d,
    build_event,
    build_xml,
    data_3d_packet_size,
    parse_data_3d,
)
from vmci_stream.qtm.parameters import MAX_DOCUMENT_BYTES, MAX_LABELS, build_parameters_xml, parse_parameters
from vmci_stream.wire.messages import EndOfStream

LABELS = ("Hand top", "Thumb")
MILLION = 1_000_000


def frame(number: int, timestamp_us: int | None = None, markers: int = len(LABELS)) -> bytes:
    positions = np.arange(3 * markers, dtype=np.float32).reshape(markers, 3)
    return build_data_3d(Frame3D(number * 10_000 if timestamp_us is None else timestamp_us, number, positions))


def compact_parameters(labels: Iterable[str]) -> str:
    """As few bytes per label as a document can have: the most labels a packet of a given size can list."""
    names = "".join(f"<Label><Name>{name}</Name></Label>" for name in labels)
    return (f"<QTM_Parameters_Ver_1.25><General><Frequency>100</Frequency></General><The_3D>{names}</The_3D>"
            "</QTM_Parameters_Ver_1.25>")


class HostileQtm:
    """A QTM that follows the protocol until ``streamframes``, then sends ``after_stream`` and stays connected;
    it answers ``qtmversion`` when ``answers`` (a paused QTM) and never otherwise (a hung one)."""

    def __init__(self, after_stream: bytes = b"", *, labels: Iterable[str] = LABELS, parameters: str | None = None,
                 answers: bool = True) -> None:
        self.after_stream, self.answers = after_stream, answers
        self.document = build_parameters_xml("1.25", frequency_hz=100, labels=tuple(labels)) \
            if parameters is None else parameters
        self.connections = 0
        self.probes = 0
        """``qtmversion`` commands received."""

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        writer.write(GREETING)
        try:
            while header := await reader.readexactly(HEADER.size):
                size, _ = HEADER.unpack(header)
                command = (await reader.readexactly(size - HEADER.size)).rstrip(b"\0").decode()
                if command.startswith("version"):
                    writer.write(build_command("Version set to 1.25"))
                elif command.startswith("getparameters"):
                    writer.write(build_xml(self.document))
                elif command == "getstate":
                    writer.write(build_event(QtmEvent.CONNECTED))
                elif command.startswith("streamframes"):
                    writer.write(self.after_stream)
                elif command == "qtmversion":
                    self.probes += 1
                    if self.answers:
                        writer.write(build_command("QTM Version is 2.21"))
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            writer.close()


@asynccontextmanager
async def hosting(qtm: HostileQtm) -> AsyncIterator[int]:
    server = await asyncio.start_server(qtm.handle, "127.0.0.1", 0)
    try:
        yield server.sockets[0].getsockname()[1]
    finally:
        server.close()


async def assert_refused_and_reconnected(
    pair: tuple[zenoh.Session, zenoh.Session], qtm: HostileQtm, message: str, **overrides: object,
) -> Received:
    """The bridge against ``qtm``: an error status saying ``message``, counted as a protocol error, a new
    connection after it, and the bridge still running; what the subscriber received."""
    bridge_side, subscriber_side = pair
    received = Received(subscriber_side, "rig1")
    await received.reached(bridge_side)
    async with hosting(qtm) as port:
        bridge = QualisysBridge(settings(port, **overrides), bridge_side)
        async with running(bridge) as task:
            await until(lambda: sum(message in s.detail for s in received.events("error")) >= 2, 60,
                        what=f"two errors saying {message!r}")
            await until(lambda: qtm.connections >= 3, 60, what="a connection after the second error")
            assert not task.done()
    assert bridge.counters.protocol_errors >= 2
    return received


# --- What QTM sends that a frame cannot carry.

@pytest.mark.parametrize("timestamp_us", [2**62, -(2**62)])
async def test_a_timestamp_a_frame_cannot_hold_drops_the_connection(
    pair: tuple[zenoh.Session, zenoh.Session], timestamp_us: int,
) -> None:
    qtm = HostileQtm(frame(1) + frame(2, timestamp_us=timestamp_us))
    received = await assert_refused_and_reconnected(pair, qtm, f"frame 2 has timestamp {timestamp_us} us, beyond")
    assert {frame.frame_number for frame in received.frames} == {1}


async def test_a_marker_neither_seen_nor_occluded_drops_the_connection(
    pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """Receivers refuse a frame with an infinite or partly-NaN marker, and with it every frame of its message."""
    bad = build_data_3d(Frame3D(20_000, 2, np.array([[0, 0, 0], [np.inf, 1, 2]], np.float32)))
    half = build_data_3d(Frame3D(20_000, 2, np.array([[np.nan, 0, 0], [0, 1, 2]], np.float32)))
    await assert_refused_and_reconnected(pair, HostileQtm(frame(1) + bad), "marker 'Thumb' is at [inf, 1.0, 2.0]")
    await assert_refused_and_reconnected(pair, HostileQtm(frame(1) + half), "marker 'Hand top' is at [nan, 0.0, 0.0]")


MANY_LABELS = tuple(f"m{index}" for index in range(300))
LONG_LABEL = "x" * 300


@pytest.mark.parametrize(
    ("labels", "message"),
    [
        (MANY_LABELS, "labels 300 markers to publish, more than the 255 a frame carries: name at most 255 with "
                      "--markers"),
        ((*LABELS, LONG_LABEL), "labels a marker to publish with a name of 300 bytes ('xxxx"),
    ],
    ids=["300-labels", "300-byte-label"],
)
async def test_more_markers_than_a_frame_carries_are_refused_with_what_to_do(
    pair: tuple[zenoh.Session, zenoh.Session], labels: tuple[str, ...], message: str,
) -> None:
    received = await assert_refused_and_reconnected(pair, HostileQtm(frame(1, markers=len(labels)), labels=labels),
                                                    message)
    assert not received.frames


@pytest.mark.parametrize("labels", [MANY_LABELS, (*LABELS, LONG_LABEL)], ids=["300-labels", "300-byte-label"])
async def test_only_the_markers_published_must_fit_a_frame(
    pair: tuple[zenoh.Session, zenoh.Session], labels: tuple[str, ...],
) -> None:
    bridge_side, subscriber_side = pair
    chosen = labels[-2:-1]  # not the long label
    qtm = HostileQtm(b"".join(frame(number, markers=len(labels)) for number in range(1, 11)), labels=labels)
    received = Received(subscriber_side, "rig1")
    await received.reached(bridge_side)
    async with hosting(qtm) as port, running(QualisysBridge(settings(port, markers=chosen), bridge_side)):
        await until(lambda: len(received.frames) == 10, 30)
    assert {tuple(frame.markers) for frame in received.frames} == {chosen}
    assert not received.events("error")


# --- Parameters documents: size, label count, and the lookups of the markers to publish.

async def test_400k_labels_are_refused_on_the_packet_header(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    """400 000 labels (12.8 MB, under the framing's 16 MB) ran the bridge at 100 % CPU, ignoring SIGINT."""
    document = compact_parameters(f"m{index}" for index in range(400_000))
    assert MAX_DOCUMENT_BYTES < len(document) < 16 << 20
    await assert_refused_and_reconnected(pair, HostileQtm(parameters=document),
                                         "above the limit of 4194313 bytes for a parameters document")


async def test_40k_labels_are_refused_as_too_many(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    """40 000 labels, all to publish, blocked the event loop for 17 s and then failed the bridge."""
    document = compact_parameters(f"m{index}" for index in range(40_000))
    assert len(document) < MAX_DOCUMENT_BYTES
    await assert_refused_and_reconnected(pair, HostileQtm(parameters=document),
                                         f"parameters <The_3D> lists more than {MAX_LABELS} labels")


def test_a_document_over_the_limit_is_refused_before_it_is_parsed() -> None:
    # Not XML at all: an error about its size shows the parse never ran.
    with pytest.raises(QtmProtocolError, match=f"of {MAX_DOCUMENT_BYTES + 1} bytes is over the limit"):
        parse_parameters(b"<" * (MAX_DOCUMENT_BYTES + 1))
    assert len(parse_parameters(compact_parameters(f"m{i}" for i in range(MAX_LABELS))).labels or ()) == MAX_LABELS


class CountedLabel(str):
    """A label that counts its comparisons: a lookup by scanning compares with every label before the match."""

    comparisons = 0

    def __eq__(self, other: object) -> bool:
        CountedLabel.comparisons += 1
        return str.__eq__(self, other)

    __hash__ = str.__hash__


@pytest.mark.parametrize("label_count", [1_000, MAX_LABELS])
def test_looking_up_the_markers_to_publish_costs_no_pass_over_the_labels_each(label_count: int) -> None:
    labels = tuple(CountedLabel(f"m{index}") for index in range(label_count))
    markers = [f"m{index}" for index in range(label_count - 255, label_count)]  # the last: the farthest to scan
    CountedLabel.comparisons = 0
    names, indices = select_markers(labels, markers, "QTM")
    assert names == tuple(markers) and indices.tolist() == list(range(label_count - 255, label_count))
    # A dict: a comparison or two per marker, however many labels (a scan: 255 x 9 872 for 10 000 labels).
    assert CountedLabel.comparisons <= 2 * len(markers)


# --- Packets whose declared sizes are checked before anything is buffered or built.

def test_a_data_packet_larger_than_a_frame_of_the_labels_is_refused_on_its_header() -> None:
    decoder = PacketDecoder()
    decoder.limit(PacketType.DATA, data_3d_packet_size(2), "a 3D frame of the 2 labelled markers")
    claimed = data_3d_packet_size(MILLION)
    decoder.feed(HEADER.pack(claimed, PacketType.DATA) + DATA_HEADER.pack(0, 1, 1))
    with pytest.raises(QtmProtocolError, match=f"declares size {claimed}, above the limit of 64 bytes for a 3D frame"):
        list(decoder.packets())
    assert decoder.buffered == HEADER.size + DATA_HEADER.size  # what had come, and no more is taken
    with pytest.raises(QtmProtocolError):
        decoder.feed(b"\0" * 1024)


async def test_a_packet_claiming_a_million_markers_is_refused_before_it_is_received(
    pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """Its header alone, then silence: refused at once, not buffered up to its 12 MB (or held until it came)."""
    header = HEADER.pack(data_3d_packet_size(MILLION), PacketType.DATA) + DATA_HEADER.pack(0, 2, 1)
    await assert_refused_and_reconnected(pair, HostileQtm(frame(1) + header), "for a 3D frame of the 2 labelled")


def test_a_3d_component_claiming_a_million_markers_builds_no_array(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_array(*args: object, **kwargs: object) -> np.ndarray:
        raise AssertionError("an array was built")

    monkeypatch.setattr("vmci_stream.qtm.packets.np.frombuffer", no_array)
    markers = MARKERS_3D_HEADER.pack(MILLION, 0, 0) + MARKER_3D.pack(0, 0, 0)
    payload = DATA_HEADER.pack(0, 7, 1) + COMPONENT_HEADER.pack(COMPONENT_HEADER.size + len(markers), 1) + markers
    with pytest.raises(QtmProtocolError, match=f"declares {MILLION} markers \\(12000008 bytes\\) but holds 20"):
        parse_data_3d(payload)


def component_3d(markers: int) -> bytes:
    body = MARKERS_3D_HEADER.pack(markers, 0, 0) + MARKER_3D.pack(0, 0, 0) * markers
    return COMPONENT_HEADER.pack(COMPONENT_HEADER.size + len(body), COMPONENT_3D) + body


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (DATA_HEADER.pack(0, 7, 2**32 - 1) + component_3d(1),
         "frame 7: data payload ends before component 4 of 4294967295 \\(its 28 bytes hold at most 3"),
        (DATA_HEADER.pack(0, 7, 2) + component_3d(1) + COMPONENT_HEADER.pack(0, COMPONENT_3D),
         "frame 7: component 2 \\(type 1\\) declares size 0"),
    ],
    ids=["component-count", "size-0-after-3d"],
)
def test_every_component_a_packet_declares_is_checked_after_the_3d_one_too(payload: bytes, message: str) -> None:
    with pytest.raises(QtmProtocolError, match=message):
        parse_data_3d(payload)


async def test_a_component_of_size_0_is_refused_before_qtm_rt_walks_it(
    pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """qtm-rt's QRTPacket walks every component a packet declares: one of size 0 holds it in place, 2^32 times
    when the packet declares as many."""
    body = DATA_HEADER.pack(20_000, 2, 2**32 - 1) + component_3d(1) + COMPONENT_HEADER.pack(0, COMPONENT_3D)
    spinning = HEADER.pack(HEADER.size + len(body), PacketType.DATA) + body
    await assert_refused_and_reconnected(pair, HostileQtm(frame(1) + spinning),
                                         "frame 2: data payload ends before component 5 of 4294967295")


# --- A QTM gone silent with its socket open, and one only paused.

async def test_a_qtm_silent_after_50_frames_is_dropped_and_reconnected(
    pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    bridge_side, subscriber_side = pair
    qtm = HostileQtm(b"".join(frame(number) for number in range(1, 51)), answers=False)
    received = Received(subscriber_side, "rig1")
    await received.reached(bridge_side)
    async with hosting(qtm) as port:
        bridge = QualisysBridge(settings(port, data_timeout_s=0.2, command_timeout_s=0.5), bridge_side)
        async with running(bridge) as task:
            await until(lambda: qtm.connections >= 2, 30, what="a second connection")
            await until(lambda: "did not answer 'qtmversion' within 0.5 s" in "".join(
                s.detail for s in received.events("error")), 30)
            assert not task.done()
    # A dropped connection is not an end of stream; the frames after the new one are the same numbers again.
    assert not received.ends and received.frames[:50] and [f.frame_number for f in received.frames[:50]] == list(
        range(1, 51))
    assert received.arrivals.index("disconnected") > received.arrivals.index(50)


async def test_a_paused_qtm_that_answers_stays_connected(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    bridge_side, subscriber_side = pair
    qtm = HostileQtm(b"".join(frame(number) for number in range(1, 51)), answers=True)
    received = Received(subscriber_side, "rig1")
    await received.reached(bridge_side)
    async with hosting(qtm) as port:
        bridge = QualisysBridge(settings(port, data_timeout_s=0.1), bridge_side)
        async with running(bridge):
            await until(lambda: qtm.probes >= 3, 30, what="three probes answered")
    assert qtm.connections == 1 and not received.events("error")
    assert len(received.frames) == 50


async def test_the_data_timeout_must_be_positive() -> None:
    process = await vmci("qualisys", "--host", "127.0.0.1", "--data-timeout", "0")
    _, stderr = await asyncio.wait_for(process.communicate(), 30)
    assert process.returncode == 2 and "--data-timeout must be positive, got 0" in stderr.decode()


# --- A flood of events: bounded logging, and an end of stream only for a stream that had frames.

async def test_a_flood_of_events_logs_a_little_and_ends_only_real_streams(
    pair: tuple[zenoh.Session, zenoh.Session], caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO)
    start, stop = build_event(QtmEvent.CAPTURE_STARTED), build_event(QtmEvent.CAPTURE_STOPPED)
    flood = (start + stop) * 10_000 + start + frame(1) + frame(2) + frame(3) + stop + stop * 10_000 + frame(10)
    bridge_side, subscriber_side = pair
    received = Received(subscriber_side, "rig1")
    await received.reached(bridge_side)
    async with hosting(HostileQtm(flood)) as port:
        bridge = QualisysBridge(settings(port), bridge_side)
        async with running(bridge):
            # Frame 10 comes after the whole flood: the bridge publishes in the order things came.
            await until(lambda: 10 in received.arrivals, 60, what="frame 10, after the flood")
    # 20 000 events queued before the frames crowd none out: the queue's bound is on frames.
    assert received.ends == [EndOfStream(rig="rig1", frames=3)] and bridge.counters.dropped == 0
    assert [s.detail for s in received.events("stream_started")] == ["CAPTURE_STARTED", "frames arrived"]
    lines = [record for record in caplog.records if record.name in ("vmci.qualisys", "qtm_rt")]
    # 40 000 events were a line each from qtm-rt and the bridge; now 20 a kind each 10 s, and the count of the rest.
    assert len(lines) < 1_000, len(lines)
    assert any(record.msg is LogLimit.SUMMARY and record.args and record.args[1] == "QTM event: %s"  # type: ignore[index]
               for record in lines)


def test_log_limit_lets_through_lines_of_a_kind_per_interval_and_counts_the_rest(
    caplog: pytest.LogCaptureFixture,
) -> None:
    now = [0.0]
    limit = LogLimit(lines=3, interval_s=10.0, clock=lambda: now[0])
    logger = logging.getLogger("test.flood")
    logger.addFilter(limit)
    LOG.addFilter(limit)
    caplog.set_level(logging.INFO)
    try:
        for index in range(100):
            logger.info("event %d", index)
        logger.warning("something else")
        limit.summarise()
        now[0] = 10.0
        logger.info("event %d", 100)
    finally:
        logger.removeFilter(limit)
        LOG.removeFilter(limit)
    assert [record.getMessage() for record in caplog.records] == [
        "event 0", "event 1", "event 2", "something else",
        "held back 97 log lines like 'event %d' from test.flood (at most 3 of a kind per 10 s)",
        "event 100",
    ]
