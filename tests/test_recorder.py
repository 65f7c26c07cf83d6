"""``vmci record`` as a user runs it, over real loopback Zenoh into real MCAP files: its ready line, the counts it
prints, its exit statuses, the bound on a recorder that stalls, and its recording split into parts (each message in
exactly one, each part whole, the memory one part's index)."""

from __future__ import annotations

import asyncio
import gc
import subprocess
import sys
import threading
import time
import tracemalloc
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from mcap.records import ChunkIndex

from foxglove_reading import assert_foxglove_reads
from service_helpers import running, until
from vmci_services.programs.record import MESSAGES_LOST, NOTHING_RECORDED, Recorder, finish
from vmci_services.programs.serve import SegmenterService
from vmci_services.transport import encodings
from vmci_services.transport.zenoh_config import (
    ANY_LOOPBACK_PORT, free_loopback_endpoint, session_config, wait_matched, wait_recorders,
)
from vmci_stream.io.recording import part_path, recording_parts
from vmci_stream.io.recording.reader import (
    DEFAULT_RECORDING, REPEATED_PREFIX, VIEW, Recording, iter_recording, message_counts, read_recording,
)
from vmci_stream.io.recording.replay import replay_plan
from vmci_stream.io.recording.writer import SplitRecordingWriter
from vmci_stream.service.config import ServiceConfig
from vmci_stream.wire.frames import MocapFrame, decode_frame, encode_frame, frame_to_json
from vmci_stream.wire.messages import EndOfStream, Labels, LabelSegmentModel, decode_message, encode_message
from vmci_stream.wire.published import KIND_OF_MODEL, RecordedMessage

VMCI = [sys.executable, "-m", "vmci_services.cli"]
READY = "INFO vmci.record: ready: recording "
REPEATS = 20
FRAMES = 300


@pytest.fixture
def open_session() -> Iterator[Callable[..., zenoh.Session]]:
    opened: list[zenoh.Session] = []

    def open_(listen: list[str] | None = None, connect: list[str] | None = None) -> zenoh.Session:
        session = zenoh.open(session_config(listen or [ANY_LOOPBACK_PORT], connect or [], timestamping=True))
        opened.append(session)
        return session

    yield open_
    for session in opened:
        session.close()


def wire_form(message: RecordedMessage) -> bytes:
    """A message as JSON, to compare: frames of occluded markers hold NaN, which equals nothing."""
    return frame_to_json(message) if isinstance(message, MocapFrame) else encode_message(message)


def kinds_of(recording: Recording) -> Counter[str]:
    """What a file holds by kind, counted from its messages as :func:`message_counts` counts them from its summary."""
    kinds = Counter((REPEATED_PREFIX if item.repeated else "") + KIND_OF_MODEL[type(item.message)]
                    for item in recording.messages)
    kinds[VIEW] = recording.views
    return kinds


async def start_recorder(*arguments: str) -> tuple[asyncio.subprocess.Process, str]:
    """``vmci record ARGUMENTS`` as a process, once it has logged that it is ready (and that line)."""
    process = await asyncio.create_subprocess_exec(*VMCI, "record", *arguments, stdout=asyncio.subprocess.PIPE,
                                                   stderr=asyncio.subprocess.PIPE)
    assert process.stderr is not None
    seen: list[str] = []
    async with asyncio.timeout(60):
        while READY not in (line := (await process.stderr.readline()).decode()):
            assert line, f"vmci record exited before it was ready: {''.join(seen)}"
            seen.append(line)
    return process, line


async def test_a_replay_started_once_the_recorder_is_ready_is_recorded_whole_every_time(
    tmp_path: Path, open_session: Callable[..., zenoh.Session]
) -> None:
    """The user's set-up: ``vmci serve`` listens, recorder and replayer connect to it and find each other by gossip.
    The replayer's frames publisher matches the segmenter at once, while its link to the recorder is still
    opening: without ``--recorders 1`` this test lost the labels, or the whole replay, in its first run."""
    endpoint = free_loopback_endpoint()
    service = SegmenterService(open_session([endpoint]), ServiceConfig())
    source = read_recording(DEFAULT_RECORDING)
    async with running(service):
        for run in range(REPEATS):
            rig = f"run{run}"
            plan = replay_plan(source, rig=rig, frame_limit=FRAMES)
            output = tmp_path / f"{rig}.mcap"
            # Every other run as one file: by default the recording is split into parts, here only one.
            one_file = run % 2 == 1
            recorder, ready = await start_recorder("-o", str(output), "--connect", endpoint, "--rig", rig,
                                                   "--channel", "labels", "--channel", "frames", "--ends", "1",
                                                   *(["--split-bytes", "0", "--split-seconds", "0"] if one_file else []))
            written = output if one_file else part_path(output, 1)
            parts = "" if one_file else " (a new part every 256 MiB of messages or 600 s)"
            assert f"ready: recording vmci/{rig}/{{labels,frames}} into {written}{parts}; linked to " in ready
            replayer = await asyncio.create_subprocess_exec(
                *VMCI, "replay", str(DEFAULT_RECORDING), "--rig", rig, "--frames", str(FRAMES), "--max",
                "--connect", endpoint, "--recorders", "1", stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.PIPE)
            async with asyncio.timeout(60):
                replayed, replay_err = await replayer.communicate()
                out, err = await recorder.communicate()
            assert replayer.returncode == 0, replay_err.decode()
            assert recorder.returncode == 0, err.decode()

            published = [*plan.labels, *(decode_frame(item.payload) if item.is_frame else decode_message(item.payload)
                                         for item in plan.items)]
            assert recording_parts(output) == [written] == [output]
            recorded = read_recording(written)
            assert not recorded.truncated and recorded.skipped == 0
            assert [wire_form(item.message) for item in recorded.messages] == list(map(wire_form, published)), run
            assert isinstance(published[-1], EndOfStream) and len(recorded.frames()) == FRAMES
            counts = message_counts(written)
            assert +counts == +kinds_of(recorded)
            listed = ", ".join(f"{counts[kind]} {kind}" for kind in ("frame", "end_of_stream", "labels", VIEW)
                               if counts[kind])
            assert out.decode() == f"{written}: {counts.total()} messages ({listed})\n"


def test_recording_nothing_is_an_error_with_its_own_exit_status(tmp_path: Path) -> None:
    output = tmp_path / "nothing.mcap"
    nobody = subprocess.run([*VMCI, "record", "-o", str(output), "--connect", "tcp/127.0.0.1:9"],
                            capture_output=True, text=True, timeout=60, check=False)
    assert nobody.returncode == 1 and nobody.stdout == "" and not output.exists()
    assert nobody.stderr == "vmci record: nothing to connect to: no peer or router at tcp/127.0.0.1:9\n"

    endpoint = free_loopback_endpoint()
    with zenoh.open(session_config([endpoint], [])):  # a peer to connect to, which publishes nothing
        silent = subprocess.run([*VMCI, "record", "-o", str(output), "--connect", endpoint, "--duration", "0.5"],
                                capture_output=True, text=True, timeout=60, check=False)
    assert silent.returncode == NOTHING_RECORDED and silent.stdout == "" and recording_parts(output) == []
    assert silent.stderr.splitlines()[-1] == (
        "vmci record: nothing received on vmci/*/{frames,labels,segments,forecasts,metrics,report,status} before the end "
        f"(its --duration of 0.5 s elapsed); {part_path(output, 1)} removed")
    assert READY in silent.stderr

    usage = subprocess.run([*VMCI, "record", "-o", str(output), "--channel", "metrics", "--ends", "1"],
                           capture_output=True, text=True, timeout=60, check=False)
    assert usage.returncode == 2 and "--ends needs the frames or the segments channel" in usage.stderr


async def test_a_stalled_recorder_keeps_a_bounded_queue_counts_what_it_drops_and_holds_up_no_publisher(
    tmp_path: Path, open_session: Callable[..., zenoh.Session], capsys: pytest.CaptureFixture[str]
) -> None:
    endpoint = free_loopback_endpoint()
    source = open_session([endpoint])
    publisher = source.declare_publisher("vmci/stalled/segments", congestion_control=zenoh.CongestionControl.BLOCK,
                                         encoding=encodings.JSON)
    witnessed = threading.Semaphore(0)
    witness = open_session(connect=[endpoint]).declare_subscriber("vmci/stalled/segments",
                                                                  lambda sample: witnessed.release())
    assert await wait_matched([publisher], 10)  # the witness's subscription is here
    output = tmp_path / "stalled.mcap"
    # In parts of 1 KiB: what it kept spans several, and its exit status and last line say so for all of them.
    writer = SplitRecordingWriter(output, split_bytes=1024)
    bound = 4096
    recorder = Recorder(open_session(connect=[endpoint]), writer, ["stalled"], channels=("segments",),
                        capacity_bytes=bound)
    payloads = [encode_message(EndOfStream(rig="stalled", demo=f"demo{i}", frames=i)) for i in range(1000)]
    async with running(recorder):
        assert await wait_recorders(source, 1, 10) == 1
        inbox = recorder.inbox
        assert inbox is not None
        # Until the end of this block nothing else runs on the event loop, the recorder's loop included: a
        # recorder whose loop or disk stalls. Zenoh's threads go on delivering into its queue.
        for payload in payloads:
            publisher.put(payload)
        deadline = time.monotonic() + 60
        for _ in payloads:  # every one reaches the other subscriber while the recorder is stalled
            assert witnessed.acquire(timeout=max(0.0, deadline - time.monotonic())), "the witness is held up"
        while len(inbox) + sum(inbox.dropped.values()) < len(payloads):
            assert time.monotonic() < deadline, "the stalled recorder's queue stopped taking samples in"
            time.sleep(0.01)
        kept = len(inbox)
        assert inbox.queued_bytes <= bound and 0 < kept < len(payloads)
        assert inbox.dropped == {"vmci/stalled/segments": len(payloads) - kept}
        await until(lambda: writer.messages_written == kept, what="the recorder writing what it kept")
    writer.close()
    witness.undeclare()
    # The oldest were dropped: the parts hold the newest, in order.
    parts = recording_parts(output)
    assert writer.paths == parts and len(parts) >= 2
    assert [item.message for item in iter_recording(parts)] == [decode_message(payload) for payload in payloads[-kept:]]
    assert finish(recorder, "stopped by the test") == MESSAGES_LOST
    out, err = capsys.readouterr()
    names = ", ".join(map(str, parts))
    assert out == (f"{names}: {kept} messages in {len(parts)} files ({kept} end_of_stream), {len(payloads) - kept} "
                   f"payload(s) dropped {{'vmci/stalled/segments': {len(payloads) - kept}}}\n")
    assert (f"dropped {len(payloads) - kept} payload(s) from its queue (stopped by the test); {names} are incomplete"
            in err)


def split_frame(i: int, rig: str = "split") -> MocapFrame:
    return MocapFrame(rig=rig, frame_number=i, time_ns=i * 10_000_000, rate_hz=100.0,
                      markers={"Hand top": (float(i), 2.5 * i, -1.0), "Wrist": (0.5 * i, 1.0, 2.0)})


SPLIT_LABELS = Labels(rig="split", demo="first", rate_hz=100.0, first_frame=0,
                      segments=[LabelSegmentModel(start_frame=0, end_frame=299, label="reach")])


def repeated_labels(reading: Recording) -> list[RecordedMessage]:
    return [item.message for item in reading.messages if item.repeated]


async def test_a_recording_split_by_size_holds_every_message_in_exactly_one_whole_part(
    tmp_path: Path, open_session: Callable[..., zenoh.Session]
) -> None:
    """``vmci record --split-bytes``: a demonstration with its labels, then a second stream without labels, over
    Zenoh into parts of 32 KiB. Every message published after the recorder was ready is in exactly one part, in
    order; each part is a whole MCAP file that reads alone (our reader, its summary, Foxglove, what vmci replay
    would publish); the parts that begin while the demonstration goes on begin with its labels, marked repeated."""
    endpoint = free_loopback_endpoint()
    source = open_session([endpoint])
    output = tmp_path / "day.mcap"
    recorder, _ = await start_recorder("-o", str(output), "--connect", endpoint, "--rig", "split", "--channel",
                                       "labels", "--channel", "frames", "--ends", "2", "--split-bytes", "32768",
                                       "--split-seconds", "0", "--chunk-bytes", "4096")
    assert await wait_recorders(source, 1, 30) == 1
    first = [split_frame(i) for i in range(600)]
    second = [split_frame(i) for i in range(400)]  # a source that starts again, without labels
    ends = [EndOfStream(rig="split", demo="first", frames=len(first)), EndOfStream(rig="split", frames=len(second))]
    published: list[RecordedMessage] = [SPLIT_LABELS, *first, ends[0], *second, ends[1]]
    block = zenoh.CongestionControl.BLOCK
    frames = source.declare_publisher("vmci/split/frames", congestion_control=block)
    source.put("vmci/split/labels", encode_message(SPLIT_LABELS), encoding=encodings.JSON, congestion_control=block)
    for message in published[1:]:
        if isinstance(message, MocapFrame):
            frames.put(encode_frame(message), encoding=encodings.FRAME)
        else:
            frames.put(encode_message(message), encoding=encodings.JSON)
    async with asyncio.timeout(60):
        out, err = await recorder.communicate()
    assert recorder.returncode == 0, err.decode()

    parts = recording_parts(output)
    assert len(parts) >= 4 and parts[0] == output and parts[1].name == "day-0002.mcap"
    readings = [read_recording(part) for part in parts]
    own = [item for reading in readings for item in reading.messages if not item.repeated]
    assert [wire_form(item.message) for item in own] == list(map(wire_form, published))
    streamed = list(iter_recording(parts))
    assert streamed == [item for reading in readings for item in reading.messages]
    ended = next(number for number, reading in enumerate(readings)
                 if any(item.message == ends[0] for item in reading.messages))
    assert 0 < ended < len(parts) - 1, "the test must have parts during the demonstration and after it"
    for number, (part, reading) in enumerate(zip(parts, readings)):
        assert not reading.truncated and reading.skipped == 0 and reading.frames()
        assert +message_counts(part) == +kinds_of(reading)  # its own summary, as an MCAP reader counts it
        assert_foxglove_reads(part)
        continued = 0 < number <= ended  # began while the first demonstration went on
        assert repeated_labels(reading) == ([SPLIT_LABELS] if continued else [])
        assert reading.messages[0].repeated == continued
        assert replay_plan(reading).labels == ([SPLIT_LABELS] if number <= ended else [])

    total = sum((message_counts(part) for part in parts), Counter())
    assert total["repeated_labels"] == ended and total["labels"] == 1
    listed = ", ".join(f"{total[kind]} {kind}" for kind in ("frame", "end_of_stream", "labels", "repeated_labels", VIEW)
                       if total[kind])
    assert out.decode() == f"{', '.join(map(str, parts))}: {total.total()} messages in {len(parts)} files ({listed})\n"


def test_a_recording_split_by_time_starts_a_part_at_each_span(tmp_path: Path) -> None:
    """``split_seconds`` by the messages' log times: a message goes to a new part once it is logged a span or more
    after the part's first, so each part spans less than that; the labels of a stream that goes on are repeated
    at the start of each new part, until the stream's end."""
    output = tmp_path / "timed.mcap"
    step_ns = 10_000_000
    written: list[RecordedMessage] = [SPLIT_LABELS]
    with SplitRecordingWriter(output, split_seconds=1.0, chunk_bytes=4096) as writer:
        writer.write(SPLIT_LABELS, 0)
        for i in range(550):  # 5.5 s of log time
            written.append(split_frame(i))
            writer.write(written[-1], i * step_ns)
            if i == 304:  # the stream ends 3.04 s in: the parts from 4 s on repeat no labels
                written.append(EndOfStream(rig="split", demo="first", frames=305))
                writer.write(written[-1], i * step_ns)
    parts = recording_parts(output)
    assert writer.paths == parts and len(parts) == 6 and writer.messages_written == len(written)
    readings = [read_recording(part) for part in parts]
    for number, reading in enumerate(readings):
        times = [item.log_time_ns for item in reading.messages]
        assert times[0] == number * 10**9 and times[-1] < (number + 1) * 10**9
        assert repeated_labels(reading) == ([SPLIT_LABELS] if 1 <= number <= 3 else [])
    assert [item.message for item in iter_recording(parts) if not item.repeated] == written


def test_a_split_recording_keeps_one_parts_index_in_memory(tmp_path: Path) -> None:
    """What the MCAP writer keeps until a file is closed, a chunk index per chunk, is one part's: parts of 4 chunks
    hold at most 4 at any time, where one file holds one per chunk of the whole recording. Nothing else grows part
    after part: over 50 parts (some 4000 messages) the traced memory grows by less than one chunk's bytes, which an
    object kept per message (tens of bytes) or a hundred bytes kept per part would exceed."""
    chunk_bytes, chunks_per_part = 4096, 4
    split_bytes = chunks_per_part * chunk_bytes

    def held_chunk_indexes() -> int:
        return sum(type(thing) is ChunkIndex for thing in gc.get_objects())

    big = {f"marker{k}": (1.0 * k, 2.0, 3.0) for k in range(24)}  # about 1 kB of JSON: few writes a chunk
    frames = [MocapFrame(rig="long", frame_number=i, time_ns=i, rate_hz=100.0, markers=big) for i in range(160)]
    before = held_chunk_indexes()
    most = 0
    with SplitRecordingWriter(tmp_path / "split.mcap", split_bytes=split_bytes, chunk_bytes=chunk_bytes) as split:
        for i, frame in enumerate(frames):
            split.write(frame, i)
            most = max(most, held_chunk_indexes() - before)
    assert split.parts >= 8 and 0 < most <= chunks_per_part
    with SplitRecordingWriter(tmp_path / "one.mcap", chunk_bytes=chunk_bytes) as one:  # not split: one file
        for i, frame in enumerate(frames):
            one.write(frame, i)
        assert held_chunk_indexes() - before >= split.parts * (chunks_per_part - 1)

    small = [split_frame(i, rig="long") for i in range(200)]
    tracemalloc.start()
    try:
        with SplitRecordingWriter(tmp_path / "traced.mcap", split_bytes=split_bytes, chunk_bytes=chunk_bytes) as traced:
            traced_at: dict[int, int] = {}
            written = 0
            while traced.parts <= 60:
                traced.write(small[written % len(small)], written)
                written += 1
                if traced.parts in (10, 60) and traced.parts not in traced_at:
                    gc.collect()
                    traced_at[traced.parts] = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert traced_at[60] - traced_at[10] < chunk_bytes, traced_at


def test_a_recorder_refuses_to_mix_its_parts_with_an_earlier_recordings(tmp_path: Path) -> None:
    output = tmp_path / "takes.mcap"
    part_path(output, 3).write_bytes(b"yesterday's")
    refused = subprocess.run([*VMCI, "record", "-o", str(output), "--connect", "tcp/127.0.0.1:9"],
                             capture_output=True, text=True, timeout=60, check=False)
    assert refused.returncode == 2 and refused.stdout == "" and recording_parts(output) == [part_path(output, 3)]
    assert refused.stderr == (f"vmci record: {part_path(output, 3)} is a part of an earlier recording (1 part(s)); "
                              "new parts would mix with them: move them or choose another -o\n")
    negative = subprocess.run([*VMCI, "record", "-o", str(output), "--split-seconds", "-1"],
                              capture_output=True, text=True, timeout=60, check=False)
    assert negative.returncode == 2 and "cannot be negative" in negative.stderr
    # Parts are numbered by their number, not sorted as text, past 9999.
    for number in (10000, 9999, 2, 1):
        part_path(output, number).write_bytes(b"")
    assert part_path(output, 10000).name == "takes-10000.mcap" and part_path(output, 1) == output
    assert recording_parts(output) == [part_path(output, n) for n in (1, 2, 3, 9999, 10000)]
