"""``vmci record`` as a user runs it, over real loopback Zenoh into real MCAP files: its ready line, the counts it
prints, its exit statuses and the bound on a recorder that stalls."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from service_helpers import running, until
from vmci_services.programs.record import MESSAGES_LOST, NOTHING_RECORDED, Recorder, finish
from vmci_services.programs.serve import SegmenterService
from vmci_services.transport import encodings
from vmci_services.transport.zenoh_config import (
    ANY_LOOPBACK_PORT, free_loopback_endpoint, session_config, wait_matched, wait_recorders,
)
from vmci_stream.io.recording.reader import DEFAULT_RECORDING, VIEW, message_counts, read_recording
from vmci_stream.io.recording.replay import replay_plan
from vmci_stream.io.recording.writer import RecordingWriter
from vmci_stream.service.config import ServiceConfig
from vmci_stream.wire.frames import MocapFrame, decode_frame, frame_to_json
from vmci_stream.wire.messages import EndOfStream, decode_message, encode_message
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
            recorder, ready = await start_recorder("-o", str(output), "--connect", endpoint, "--rig", rig,
                                                   "--channel", "labels", "--channel", "frames", "--ends", "1")
            assert f"ready: recording vmci/{rig}/{{labels,frames}} into {output}; linked to " in ready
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
            recorded = read_recording(output)
            assert not recorded.truncated and recorded.skipped == 0
            assert [wire_form(item.message) for item in recorded.messages] == list(map(wire_form, published)), run
            assert isinstance(published[-1], EndOfStream) and len(recorded.frames()) == FRAMES
            kinds = Counter(KIND_OF_MODEL[type(item.message)] for item in recorded.messages)
            kinds[VIEW] = recorded.views
            counts = message_counts(output)
            assert +counts == +kinds
            listed = ", ".join(f"{counts[kind]} {kind}" for kind in ("frame", "end_of_stream", "labels", VIEW)
                               if counts[kind])
            assert out.decode() == f"{output}: {counts.total()} messages ({listed})\n"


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
    assert silent.returncode == NOTHING_RECORDED and silent.stdout == "" and not output.exists()
    assert silent.stderr.splitlines()[-1] == (
        "vmci record: nothing received on vmci/*/{frames,labels,segments,metrics,report,status} before the end "
        f"(its --duration of 0.5 s elapsed); {output} removed")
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
    writer = RecordingWriter(output)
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
    # The oldest were dropped: the file holds the newest, in order.
    assert [item.message for item in read_recording(output).messages] == [
        decode_message(payload) for payload in payloads[-kept:]]
    assert finish(recorder, output, "stopped by the test") == MESSAGES_LOST
    out, err = capsys.readouterr()
    assert out == (f"{output}: {kept} messages ({kept} end_of_stream), {len(payloads) - kept} payload(s) dropped "
                   f"{{'vmci/stalled/segments': {len(payloads) - kept}}}\n")
    assert (f"dropped {len(payloads) - kept} payload(s) from its queue (stopped by the test); {output} is incomplete"
            in err)
