"""``vmci record -o OUT.mcap``: write what flows on the vmci keys of some rigs into an MCAP recording.

Frames, labels, end-of-stream markers, segment events, metrics and reports
are stored on their keys' topics as JSON with schemas in the form Foxglove reads.
The file is written chunk by chunk and flushed at least every
``--flush-interval`` seconds, so a crash loses at most that much.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import time
from collections import Counter
from pathlib import Path

import zenoh

from vmci_services.transport.queues import Inbox
from vmci_services.transport.zenoh_config import add_zenoh_arguments, config_from_args, open_session
from vmci_stream.io import foxglove_channels
from vmci_stream.io.foxglove_channels import FoxgloveChannels
from vmci_stream.io.recording.writer import RecordingWriter
from vmci_stream.wire.published import RecordedMessage, decode_published
from vmci_stream.wire.keys import CHANNELS, KEY_PREFIX
from vmci_stream.wire.messages import EndOfStream
from vmci_stream.wire.rejections import PayloadError

log = logging.getLogger("vmci.record")


class Recorder:
    """Subscribes to ``vmci/<rig>/<channel>`` for every rig pattern and channel; writes arrivals in order."""

    def __init__(self, session: zenoh.Session, writer: RecordingWriter, rigs: list[str],
                 flush_interval_s: float = 1.0, capacity: int = 1 << 16,
                 channels: tuple[str, ...] = CHANNELS, view: FoxgloveChannels | None = None) -> None:
        self.session = session
        self.writer = writer
        self.view = view
        """Foxglove's well-known channels, written beside the JSON ones (the foxglove extra)."""
        self.rigs = rigs
        self.channels = channels
        self.flush_interval_s = flush_interval_s
        self.capacity = capacity
        self.skipped: Counter[str] = Counter()
        self.ends: Counter[str] = Counter()
        """End-of-stream markers seen, by channel (``frames``: a replay ended; ``segments``: its events are out)."""
        self.inbox: Inbox | None = None
        self.ready = asyncio.Event()

    async def run(self) -> None:
        """Record until cancelled; the caller closes the writer."""
        loop = asyncio.get_running_loop()
        self.inbox = inbox = Inbox(loop, self.capacity)
        subscribers = [self.session.declare_subscriber(f"{KEY_PREFIX}/{rig}/{channel}", inbox.callback)
                       for rig in self.rigs for channel in self.channels]
        # Arrival stamps are perf_counter_ns (monotonic); MCAP log times are wall-clock ns.
        wall_offset = time.time_ns() - time.perf_counter_ns()
        last_flush = loop.time()
        self.ready.set()
        try:
            while True:
                for key, payload, arrival in await inbox.take(1024, timeout_s=self.flush_interval_s):
                    for message, log_time_ns in self._decode(key, payload, arrival + wall_offset):
                        self._write(message, log_time_ns, key)
                        if isinstance(message, EndOfStream):
                            self.ends[key.rsplit("/", 1)[-1]] += 1
                if loop.time() - last_flush >= self.flush_interval_s:
                    self.writer.flush()
                    last_flush = loop.time()
        finally:
            for subscriber in subscribers:
                subscriber.undeclare()
            for key, payload, arrival in inbox.drain():
                for message, log_time_ns in self._decode(key, payload, arrival + wall_offset):
                    self._write(message, log_time_ns, key)

    def _write(self, message: RecordedMessage, log_time_ns: int, key: str) -> None:
        self.writer.write(message, log_time_ns, topic=key)
        if self.view is not None:
            self.view.add(message, log_time_ns)

    def _decode(self, key: str, payload: bytes, log_time_ns: int) -> list[tuple[RecordedMessage, int]]:
        """The messages of a payload with their log times: each frame of a multi-frame payload its own
        message, all logged when the payload arrived (the log times stay in the order they were written)."""
        try:
            return [(message, log_time_ns) for message in decode_published(key, payload)]
        except PayloadError as error:
            if not self.skipped[error.kind]:
                log.warning("%s: not recorded (%s); further ones of this kind are only counted", key, error)
            self.skipped[error.kind] += 1
            return []


async def _record_until_done(recorder: Recorder, duration_s: float | None, ends: int | None) -> None:
    task = asyncio.create_task(recorder.run())
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, task.cancel)
    await recorder.ready.wait()

    async def watch() -> None:
        deadline = None if duration_s is None else loop.time() + duration_s
        while (deadline is None or loop.time() < deadline) and (ends is None or recorder.ends["segments"] < ends):
            await asyncio.sleep(0.05)
        task.cancel()

    watcher = asyncio.create_task(watch())
    with contextlib.suppress(asyncio.CancelledError):
        await task
    watcher.cancel()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", type=Path, required=True, help="MCAP file to write")
    parser.add_argument("--rig", action="append", metavar="RIG",
                        help="rig name or key-expression chunk, repeatable (default: every rig, '*')")
    parser.add_argument("--channel", action="append", choices=CHANNELS,
                        help="channel to record, repeatable (default: all); e.g. segments and metrics only, "
                             "without the high-rate frames")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: at Ctrl-C)")
    parser.add_argument("--ends", type=int, metavar="N",
                        help="stop once N streams have ended on the segments keys (their last events are in)")
    parser.add_argument("--flush-interval", type=float, default=1.0, metavar="S",
                        help="longest time a message waits in memory before it is on disk (default 1 s)")
    parser.add_argument("--json-only", action="store_true",
                        help="only the JSON channels, not Foxglove's 3D markers, hand speed and log (those are "
                             "written when the foxglove extra is installed)")
    parser.add_argument("--chunk-bytes", type=int, default=256 * 1024, help="MCAP chunk size (default 256 KiB)")
    add_zenoh_arguments(parser, "connects")


def main(args: argparse.Namespace) -> int:
    session = open_session(config_from_args(args))
    writer = RecordingWriter(args.output, chunk_bytes=args.chunk_bytes)
    view = None if args.json_only or not foxglove_channels.available() else FoxgloveChannels(writer)
    recorder = Recorder(session, writer, args.rig or ["*"], args.flush_interval,
                        channels=tuple(args.channel or CHANNELS), view=view)
    try:
        asyncio.run(_record_until_done(recorder, args.duration, args.ends))
    finally:
        writer.close()
        session.close()
    assert recorder.inbox is not None
    dropped = sum(recorder.inbox.dropped.values())
    print(f"{args.output}: {writer.messages_written} messages"
          f"{f', {dropped} dropped (recorder too slow)' if dropped else ''}"
          f"{f', skipped {dict(recorder.skipped)}' if recorder.skipped else ''}")
    return 0
