"""``vmci record -o OUT.mcap``: write what flows on the vmci keys of some rigs into an MCAP recording.

Frames, labels, end-of-stream markers, segment events, metrics and reports
are stored on their keys' topics as JSON with schemas in the form Foxglove reads.
The file is written chunk by chunk and flushed at least every
``--flush-interval`` seconds, so a crash loses at most that much.

Parts: a recorder stays attached all day, and an MCAP writer keeps the file's
summary (a chunk index per chunk, at least one chunk per flush interval, and
the channels and statistics) in memory until the file is closed. So the
recording is split: ``-o takes.mcap`` writes ``takes.mcap``, then
``takes-0002.mcap``, ``takes-0003.mcap`` ..., a new part once the current one holds
``--split-bytes`` of messages (before compression; default 256 MiB) or spans
``--split-seconds`` (default 10 min), whichever comes first. The recorder
then holds the summary of one part at a time, of at most 1024 chunks ended by
size (256 MiB in chunks of 256 KiB) and 600 ended by a flush (one a second),
and the channels of the rigs seen in that part. Each part is a complete
MCAP file, each message is in exactly one part, and a part after the first
begins with the latest labels of every rig whose stream goes on, marked as
repeated (:mod:`vmci_stream.io.recording`). ``--split-bytes 0 --split-seconds 0``
writes ``OUT.mcap`` itself, one file however long. The recorder refuses to start
where parts of an earlier recording of that name are (exit 2): it would mix them.

Ready: once its subscriptions are declared the recorder declares a liveliness
token (``vmci/@recorder/<zid>``) and logs ``ready: recording ...``. Zenoh 1.x
tells no subscriber that its declaration has reached a peer (only the
publisher's side learns it), so a publisher that must lose nothing waits for
the token, which travels after the subscriptions on the same links
(``vmci replay --recorders N``, ``vmci demo --recorders N``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import zenoh

from vmci_services.transport.queues import Inbox
from vmci_services.transport.session_errors import SessionOpenError
from vmci_services.transport.signals import cancel_on_signals
from vmci_services.transport.zenoh_config import (
    add_zenoh_arguments,
    config_from_args,
    connect_endpoints,
    linked,
    open_session,
)
from vmci_stream.io import foxglove_channels
from vmci_stream.io.foxglove_channels import FoxgloveChannels
from vmci_stream.io.recording import numbered_parts
from vmci_stream.io.recording.reader import REPEATED_PREFIX, VIEW, message_counts
from vmci_stream.io.recording.writer import RecordingWriter, SplitRecordingWriter
from vmci_stream.wire.keys import CHANNELS, KEY_PREFIX, recorder_token
from vmci_stream.wire.messages import EndOfStream
from vmci_stream.wire.published import USUAL_CHANNEL, RecordedMessage, decode_published
from vmci_stream.wire.rejections import PayloadError

log = logging.getLogger("vmci.record")

NOTHING_RECORDED = 3
"""Exit status when no message came before the end (``--duration`` elapsed, a signal): the empty file is removed."""
MESSAGES_LOST = 4
"""Exit status when the recorder fell behind and dropped payloads from its queue: the file is kept, incomplete."""

QUEUE_BYTES = 64 << 20
"""Most payload bytes waiting between Zenoh's threads and the file (beside at most ``capacity`` payloads): a
stalled disk or event loop holds about ten minutes of one 500 Hz rig's frames, then the oldest are dropped and
counted. Zenoh's threads never wait for the recorder, so a stalled recorder holds up no publisher."""

ENDING_CHANNELS = ("frames", "segments")
"""The channels that carry ends of stream: the source's after its frames, the segmenter's after its events."""
SPLIT_BYTES = 256 << 20
"""Default ``--split-bytes``: with 256 KiB chunks, at most 1024 chunk indexes in memory for the size."""
SPLIT_SECONDS = 600.0
"""Default ``--split-seconds``: with a flush a second, at most 600 chunk indexes in memory for the time."""

_COUNT_ORDER = (*(name for kind in USUAL_CHANNEL for name in (kind, REPEATED_PREFIX + kind)), VIEW, "other")


class Recorder:
    """Subscribes to ``vmci/<rig>/<channel>`` for every rig pattern and channel; writes arrivals in order."""

    def __init__(self, session: zenoh.Session, writer: RecordingWriter | SplitRecordingWriter, rigs: list[str],
                 flush_interval_s: float = 1.0, capacity: int = 1 << 16, capacity_bytes: int = QUEUE_BYTES,
                 channels: tuple[str, ...] = CHANNELS, view: FoxgloveChannels | None = None) -> None:
        self.session = session
        self.writer = writer
        self.view = view
        """Foxglove's well-known channels, written beside the JSON ones (the foxglove extra)."""
        self.rigs = rigs
        self.channels = channels
        self.flush_interval_s = flush_interval_s
        self.capacity = capacity
        self.capacity_bytes = capacity_bytes
        self.skipped: Counter[str] = Counter()
        self.ends: Counter[str] = Counter()
        """End-of-stream markers seen, by channel (``frames``: a replay ended; ``segments``: its events are out)."""
        self.inbox: Inbox | None = None
        self.ready = asyncio.Event()
        """Set once the subscriptions and, after them, the recorder's liveliness token are declared."""

    @property
    def key_expressions(self) -> list[str]:
        return [f"{KEY_PREFIX}/{rig}/{channel}" for rig in self.rigs for channel in self.channels]

    def describe(self) -> str:
        """The key expressions in short: ``vmci/*/{frames,labels}``."""
        channels = self.channels[0] if len(self.channels) == 1 else "{" + ",".join(self.channels) + "}"
        return ", ".join(f"{KEY_PREFIX}/{rig}/{channels}" for rig in self.rigs)

    @property
    def dropped(self) -> Counter[str]:
        """Payloads dropped from the full queue, by key."""
        return Counter() if self.inbox is None else self.inbox.dropped

    async def run(self) -> None:
        """Record until cancelled; the caller closes the writer."""
        loop = asyncio.get_running_loop()
        self.inbox = inbox = Inbox(loop, self.capacity, self.capacity_bytes)
        subscribers = [self.session.declare_subscriber(key, inbox.handler()) for key in self.key_expressions]
        # After the subscriptions: a session's declarations travel over each link in order, so a peer that has
        # the token has the subscriptions too (what vmci replay --recorders waits for).
        token = self.session.liveliness().declare_token(recorder_token(str(self.session.zid())))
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
            token.undeclare()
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


async def _record_until_done(recorder: Recorder, duration_s: float | None, ends: int | None,
                             on_ready: Callable[[], None]) -> str:
    """Record until ``duration_s`` has elapsed, ``ends`` streams have ended or a signal came; returns which."""
    task = asyncio.create_task(recorder.run())
    cancel_on_signals(task)
    ready = asyncio.create_task(recorder.ready.wait())
    await asyncio.wait([ready, task], return_when=asyncio.FIRST_COMPLETED)
    if not ready.done():
        ready.cancel()
        if task.cancelled():
            return "stopped by a signal before it was ready"
        task.result()  # it failed before it was ready: its own error says why
    on_ready()
    stopped = "stopped by a signal"
    ending = [channel for channel in ENDING_CHANNELS if channel in recorder.channels]

    async def watch() -> None:
        nonlocal stopped
        loop = asyncio.get_running_loop()
        deadline = None if duration_s is None else loop.time() + duration_s
        while True:
            if deadline is not None and loop.time() >= deadline:
                stopped = f"its --duration of {duration_s:g} s elapsed"
                break
            if ends is not None and all(recorder.ends[channel] >= ends for channel in ending):
                stopped = f"{ends} stream(s) ended on {' and '.join(ending)}"
                break
            await asyncio.sleep(0.05)
        task.cancel()

    watcher = asyncio.create_task(watch())
    with contextlib.suppress(asyncio.CancelledError):
        await task
    watcher.cancel()
    return stopped


def finish(recorder: Recorder, stopped: str) -> int:
    """Say what the closed file or parts hold (each named), counted together as an MCAP reader counts them, and
    return the exit status: 0, :data:`NOTHING_RECORDED` (the empty file is removed) or :data:`MESSAGES_LOST`."""
    paths = recorder.writer.paths
    names = ", ".join(map(str, paths))
    skipped = sum(recorder.skipped.values())
    skipped_text = f", {skipped} payload(s) skipped {dict(recorder.skipped)}" if skipped else ""
    if not recorder.writer.messages_written:
        # A file with no message is no recording: removed, so that nothing mistakes it for one (with nothing
        # written no part but the first was made).
        for path in paths:
            path.unlink(missing_ok=True)
        print(f"vmci record: nothing received on {recorder.describe()} before the end ({stopped}{skipped_text}); "
              f"{names} removed", file=sys.stderr)
        return NOTHING_RECORDED
    counts: Counter[str] = Counter()
    for path in paths:
        counts += message_counts(path)
    kinds = ", ".join(f"{counts[kind]} {kind}" for kind in _COUNT_ORDER if counts[kind])
    files = f" in {len(paths)} files" if len(paths) > 1 else ""
    dropped = sum(recorder.dropped.values())
    dropped_text = f", {dropped} payload(s) dropped {dict(recorder.dropped)}" if dropped else ""
    print(f"{names}: {counts.total()} messages{files} ({kinds}){skipped_text}{dropped_text}", flush=True)
    if dropped:
        print(f"vmci record: the recorder fell behind and dropped {dropped} payload(s) from its queue ({stopped}); "
              f"{names} {'is' if len(paths) == 1 else 'are'} incomplete", file=sys.stderr)
        return MESSAGES_LOST
    return 0


EPILOG = (f"Logs 'ready: recording ...' on stderr (at the default log level) once a publisher that starts "
          f"afterwards and waits for it (vmci replay --recorders 1) loses nothing. Exit status: 0 recorded; "
          f"1 the Zenoh session failed, or nothing to connect to (unless it only listens: --listen without "
          f"--connect); 2 bad usage, or parts of an earlier recording with these names exist; {NOTHING_RECORDED} nothing received before the end (the empty file is removed); "
          f"{MESSAGES_LOST} the recorder fell behind and dropped payloads (the file is kept, incomplete). Split into "
          f"parts by default (OUT.mcap, then OUT-0002.mcap ...: --split-bytes, --split-seconds); the last line "
          f"names every part and counts their messages together.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    parser.add_argument("-o", "--output", type=Path, required=True, help="MCAP file to write")
    parser.add_argument("--rig", action="append", metavar="RIG",
                        help="rig name or key-expression chunk, repeatable (default: every rig, '*')")
    parser.add_argument("--channel", action="append", choices=CHANNELS,
                        help="channel to record, repeatable (default: all); e.g. segments and metrics only, "
                             "without the high-rate frames")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: at Ctrl-C)")
    parser.add_argument("--ends", type=int, metavar="N",
                        help="stop once N streams have ended on each recorded channel that carries ends of stream: "
                             "frames (the source's, after its last frame) and segments (the segmenter's, after its "
                             "last events)")
    parser.add_argument("--flush-interval", type=float, default=1.0, metavar="S",
                        help="longest time a message waits in memory before it is on disk (default 1 s)")
    parser.add_argument("--json-only", action="store_true",
                        help="only the JSON channels, not Foxglove's 3D markers, hand speed and log (those are "
                             "written when the foxglove extra is installed)")
    parser.add_argument("--chunk-bytes", type=int, default=256 * 1024, help="MCAP chunk size (default 256 KiB)")
    parser.add_argument("--split-bytes", type=int, default=SPLIT_BYTES, metavar="N",
                        help="start a new part (OUT-0002.mcap ...) once the current one holds N bytes of messages, "
                             "before compression (default 256 MiB; 0: no limit): the writer keeps a part's index (an "
                             "entry per chunk) in memory until it closes the part, and this bounds it to "
                             "N / --chunk-bytes chunks")
    parser.add_argument("--split-seconds", type=float, default=SPLIT_SECONDS, metavar="S",
                        help="start a new part once the current one spans S seconds (default 600; 0: no limit): a "
                             "chunk ends at least every --flush-interval, so this bounds a part's index to "
                             "S / --flush-interval chunks. With both 0, one file OUT however long")
    add_zenoh_arguments(parser, "connects")


def main(args: argparse.Namespace) -> int:
    channels = tuple(args.channel or CHANNELS)
    if args.ends is not None and not set(ENDING_CHANNELS) & set(channels):
        print("vmci record: --ends needs the frames or the segments channel (only they carry ends of stream)",
              file=sys.stderr)
        return 2
    if args.duration is not None and not args.duration > 0:
        print("vmci record: --duration must be positive", file=sys.stderr)
        return 2
    if args.split_bytes < 0 or args.split_seconds < 0:
        print("vmci record: --split-bytes and --split-seconds cannot be negative (0: no limit)", file=sys.stderr)
        return 2
    splitting = bool(args.split_bytes or args.split_seconds)
    earlier = numbered_parts(args.output) if splitting else []
    if earlier:
        print(f"vmci record: {earlier[0]} is a part of an earlier recording ({len(earlier)} part(s)); new parts "
              f"would mix with them: move them or choose another -o", file=sys.stderr)
        return 2
    config = config_from_args(args)
    session = open_session(config)
    links = linked(session)
    # Given --listen and no --connect, it waits for publishers to connect to it; otherwise a peer must be there.
    if not links and not (args.listen is not None and args.connect is None):
        session.close()
        raise SessionOpenError(f"nothing to connect to: no peer or router at {connect_endpoints(config)}")
    writer = SplitRecordingWriter(args.output, split_bytes=args.split_bytes, split_seconds=args.split_seconds,
                                  chunk_bytes=args.chunk_bytes)
    view = None if args.json_only or not foxglove_channels.available() else FoxgloveChannels(writer)
    recorder = Recorder(session, writer, args.rig or ["*"], args.flush_interval, channels=channels, view=view)

    def announce() -> None:
        where = (f"linked to {links} peer(s) or router(s)" if links
                 else f"listening on {', '.join(args.listen)} for publishers")
        log.info("ready: recording %s into %s%s; %s (vmci replay --recorders 1 waits for this)",
                 recorder.describe(), writer.path, _parts_text(args.split_bytes, args.split_seconds), where)

    try:
        stopped = asyncio.run(_record_until_done(recorder, args.duration, args.ends, announce))
    finally:
        writer.close()
        session.close()
    return finish(recorder, stopped)


def _parts_text(split_bytes: int, split_seconds: float) -> str:
    """When the recording goes on in a new part, as the ready line says it."""
    size = f"{split_bytes >> 20} MiB" if split_bytes % 2**20 == 0 else f"{split_bytes} bytes"
    limits = [f"{size} of messages"] if split_bytes else []
    limits += [f"{split_seconds:g} s"] if split_seconds else []
    return f" (a new part every {' or '.join(limits)})" if limits else ""
