"""From Zenoh's threads to the asyncio loop without blocking Zenoh: the segmenter's frame queue, and the
inbox of the low-rate keys."""

from __future__ import annotations

import asyncio
import threading
import time
from collections import Counter, deque
from collections.abc import Callable

import zenoh

from vmci_stream.wire.frames import MAX_PAYLOAD_BYTES

POLL_S = 0.001
"""How long the loop sleeps, in polling mode, when it found the queue empty: frames wait at most about this
long (the event loop's timers have millisecond resolution)."""
IDLE_WAKE_S = 0.25
"""Longest sleep in doorbell mode without a frame: what an idle service wakes for, and the most a frame
waits when Zenoh rang for it before the loop slept and queued it after the loop looked (the next message's
ring comes sooner at any live rate). At 0.02 s the timer woke the loop twice between the messages of a rig
sending 20 a second, and a wake-up costs far more than the work it finds."""
BUSY_FRAMES_PER_S = 1500.0
"""Above this many payloads per second (three 500 Hz rigs sending each frame alone; 60 rigs sending 25 frames
per message) the doorbell's Python callback per payload costs more than polling (``vmci bench --footprint``:
at eight 500 Hz rigs of single frames it took more CPU than the 1 ms poll), so the queue polls. It rings
again below half of it. The cost is per payload, however many frames it holds."""
_RATE_WINDOW_S = 0.5
MAX_DROPPED_KEYS = 1024
"""Keys an :class:`Inbox` counts its drops under, at most; the drops of any further key are counted under
``OTHER_KEYS``: keys come from the network, and a flood of fresh rig names would grow the counts without end."""
OTHER_KEYS = "(other keys)"
_RING_BEFORE_FRAME_POLLS = 5


class FrameQueue:
    """Frames of many rigs from Zenoh to the event loop, with no Python code on Zenoh's threads under load.

    Each subscription delivers into a Zenoh ring channel of ``capacity``
    samples: Zenoh's threads push into it without taking the GIL and never
    wait for the consumer; when it is full the oldest sample is dropped (the
    consumer counts the drops from the holes in each rig's frame numbers).
    The ring reserves its ``capacity`` slots at once (256 bytes each, in Zenoh
    1.10: 1 MiB at the default 4096), and the pages show in the RSS as the
    ring first goes round: a service's RSS climbs by up to that much over its
    first ``capacity`` payloads, then stays (bounded; not a leak per take). At
    32768 that was 8 MiB, still climbing after 200 takes of a lab day; the
    segmenter empties the ring every turn into its rigs' own queues, so it
    needs only what arrives during one turn.
    A Python callback per sample, as :class:`Inbox` uses, costs a GIL hand-over
    per frame and, under load, a convoy of them around every numpy call of the
    segmenter: at 40 rigs of 500 Hz it took a third of the process.

    How the loop waits for frames depends on the load (:meth:`next_batch`).
    At a few rigs a *doorbell* (a second subscription with a callback that
    does nothing unless the loop sleeps) wakes the loop when a frame comes,
    so one 500 Hz rig costs one wake-up per frame instead of a poll every
    millisecond. Above ``BUSY_FRAMES_PER_S`` the doorbell is undeclared and
    the loop polls every ``POLL_S``: then a turn takes many frames, and no
    Python code runs on Zenoh's threads.

    Each sample's arrival time is its reception timestamp (the session must
    be opened with ``timestamping``; one stamped upstream keeps the upstream
    time), in ``perf_counter_ns``; without one, the moment it is taken.
    """

    def __init__(self, session: zenoh.Session, key_expressions: list[str], capacity: int, *,
                 busy_frames_per_s: float = BUSY_FRAMES_PER_S, idle_wake_s: float = IDLE_WAKE_S,
                 on_too_large: Callable[[str], None] = lambda key: None) -> None:
        self._session = session
        self._on_too_large = on_too_large
        self._key_expressions = key_expressions
        self._subscribers = [session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
                             for key in key_expressions]
        self.unstamped = 0
        """Samples that came without a timestamp (their latency misses the time spent queued)."""
        self.busy_frames_per_s = busy_frames_per_s
        self.idle_wake_s = idle_wake_s
        self._loop = asyncio.get_running_loop()
        self._bell = asyncio.Event()
        self._sleeping = False
        self._doorbells: list[zenoh.Subscriber] = []
        self._window_start = time.monotonic()
        self._window_frames = 0
        self._ring_doorbell()

    @property
    def polling(self) -> bool:
        """True while the load is high enough that the loop polls instead of waiting for the doorbell."""
        return not self._doorbells

    def take(self, limit: int) -> list[tuple[str, bytes, int]]:
        """Up to ``limit`` queued samples (key, payload, arrival ``perf_counter_ns``), oldest first per
        subscription; empty when none is queued. A payload over ``MAX_PAYLOAD_BYTES`` is dropped uncopied
        (``on_too_large`` gets its key) and counts toward neither ``limit`` nor the load."""
        taken: list[tuple[str, bytes, int]] = []
        clock_offset = time.perf_counter_ns() - time.time_ns()
        for subscriber in self._subscribers:
            while len(taken) < limit:
                sample = subscriber.try_recv()
                if sample is None:
                    break
                if len(sample.payload) > MAX_PAYLOAD_BYTES:
                    self._on_too_large(str(sample.key_expr))
                    continue
                stamp = sample.timestamp
                if stamp is None:
                    self.unstamped += 1
                    arrival = time.perf_counter_ns()
                else:  # since 1970, wall clock; a stamp from upstream may be forged, but none lies in the future
                    arrival = min(stamp.get_time_as_ntp64().as_nanos() + clock_offset, time.perf_counter_ns())
                taken.append((str(sample.key_expr), sample.payload.to_bytes(), arrival))
        self._window_frames += len(taken)
        return taken

    async def next_batch(self, limit: int, wait_s: float | None = None) -> list[tuple[str, bytes, int]]:
        """Up to ``limit`` samples, as :meth:`take`; when none is queued, wait for one first (doorbell at low
        load, a ``POLL_S`` poll at high load), at most ``wait_s`` (default ``idle_wake_s``), then return what
        is there (maybe none)."""
        taken = self.take(limit)
        self._track_load()
        if taken:
            return taken
        if self.polling:
            await asyncio.sleep(POLL_S)
            return self.take(limit)
        self._bell.clear()
        self._sleeping = True
        taken = self.take(limit)  # a frame that came before the doorbell could see the loop asleep
        if not taken:
            try:
                async with asyncio.timeout(self.idle_wake_s if wait_s is None else wait_s):
                    await self._bell.wait()
            except TimeoutError:
                pass
            taken = self.take(limit)
            # Zenoh may ring the doorbell before it has put the same sample into the ring channel: poll a few
            # milliseconds for it rather than sleep until the next frame or idle_wake_s.
            for _ in range(_RING_BEFORE_FRAME_POLLS):
                if taken or not self._bell.is_set():
                    break
                await asyncio.sleep(POLL_S)
                taken = self.take(limit)
        self._sleeping = False
        return taken

    def _on_doorbell(self, _sample: zenoh.Sample) -> None:
        # On a Zenoh thread. Reading and clearing the flag are each atomic under the GIL; a second ring racing
        # this one at worst sets the event twice.
        if self._sleeping:
            self._sleeping = False
            try:
                self._loop.call_soon_threadsafe(self._bell.set)
            except RuntimeError:  # the loop closed while Zenoh was still delivering
                pass

    def _track_load(self) -> None:
        now = time.monotonic()
        elapsed = now - self._window_start
        if elapsed < _RATE_WINDOW_S:
            return
        rate = self._window_frames / elapsed
        self._window_start, self._window_frames = now, 0
        if self._doorbells and rate > self.busy_frames_per_s:
            self._silence_doorbell()
        elif not self._doorbells and rate < self.busy_frames_per_s / 2:
            self._ring_doorbell()

    def _ring_doorbell(self) -> None:
        self._doorbells = [self._session.declare_subscriber(key, self._on_doorbell) for key in self._key_expressions]

    def _silence_doorbell(self) -> None:
        for doorbell in self._doorbells:
            doorbell.undeclare()
        self._doorbells = []

    def undeclare(self) -> None:
        self._silence_doorbell()
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers = []


class Inbox:
    """Zenoh callbacks into asyncio without blocking Zenoh's threads, for the low-rate keys of the recorder
    and the evaluator (the segmenter's frames go through :class:`FrameQueue`).

    The callback (on a Zenoh thread) stamps the arrival time, copies the
    payload out of Zenoh's buffer and appends it to a bounded deque: at most
    ``capacity`` samples and, with ``capacity_bytes``, at most that many
    payload bytes (and one payload more, if a single one is larger). When a
    sample would not fit, the oldest are dropped and counted by key (``MAX_DROPPED_KEYS`` of them): under
    overload the newest data wins, the loss is visible, and Zenoh's receive
    thread never waits for the consumer, so a stalled consumer holds up no
    publisher and grows no memory beyond the bound. The event loop is woken
    (``call_soon_threadsafe``) only when the consumer is idle: under load one
    wake-up serves a whole batch, which is most of the bridge's cost per frame.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, capacity: int, capacity_bytes: int | None = None) -> None:
        self.capacity = capacity
        self.capacity_bytes = capacity_bytes
        self.dropped: Counter[str] = Counter()
        self._loop = loop
        self._items: deque[tuple[str, bytes, int]] = deque()
        self._bytes = 0
        self._lock = threading.Lock()
        self._ready = asyncio.Event()
        self._idle = False

    def handler(self) -> zenoh.handlers.Callback[zenoh.Sample]:
        """What to declare a subscription with: :meth:`callback` run on the Zenoh thread that received the sample.

        A plain Python callable would run on a Python thread of its own per subscription (zenoh-python's
        ``indirect`` callbacks), and the subscriptions' threads interleave as the GIL falls: a replay's labels,
        published before its frames, were taken in after the first 50 frames in 22 of 100 runs. On Zenoh's
        thread the samples of one link come in the order they were sent, whatever their key."""
        return zenoh.handlers.Callback(self.callback, indirect=False)

    def callback(self, sample: zenoh.Sample) -> None:
        item = (str(sample.key_expr), sample.payload.to_bytes(), time.perf_counter_ns())
        size = len(item[1])
        with self._lock:
            while self._items and (len(self._items) >= self.capacity or (
                    self.capacity_bytes is not None and self._bytes + size > self.capacity_bytes)):
                key, payload, _ = self._items.popleft()
                self._bytes -= len(payload)
                self.dropped[key if key in self.dropped or len(self.dropped) < MAX_DROPPED_KEYS else OTHER_KEYS] += 1
            self._items.append(item)
            self._bytes += size
            wake, self._idle = self._idle, False
        if wake:
            try:
                self._loop.call_soon_threadsafe(self._ready.set)
            except RuntimeError:  # the loop closed while Zenoh was still delivering: nobody is left to read it
                pass

    def __len__(self) -> int:
        return len(self._items)

    @property
    def queued_bytes(self) -> int:
        """Payload bytes waiting for the consumer."""
        return self._bytes

    async def take(self, limit: int, timeout_s: float | None = None) -> list[tuple[str, bytes, int]]:
        """Up to ``limit`` samples (key, payload, arrival perf_counter_ns), waiting for at least one
        (or ``timeout_s``, then none)."""
        while True:
            with self._lock:
                if self._items:
                    count = min(limit, len(self._items))
                    taken = [self._items.popleft() for _ in range(count)]
                    self._bytes -= sum(len(payload) for _, payload, _ in taken)
                    return taken
                self._idle = True
                self._ready.clear()
            # Not asyncio.wait_for: on Python 3.11 it swallows a cancellation that arrives as the wake-up
            # does, and a recorder or evaluator cancelled at that moment would run on for ever.
            try:
                async with asyncio.timeout(timeout_s):
                    await self._ready.wait()
            except TimeoutError:
                return []

    def drain(self) -> list[tuple[str, bytes, int]]:
        """Everything still queued, without waiting (at shutdown)."""
        with self._lock:
            items = list(self._items)
            self._items.clear()
            self._bytes = 0
        return items
