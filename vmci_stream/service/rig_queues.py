"""The payloads waiting for the segmenter service, one queue per rig, served round-robin within one byte budget.

One shared queue lets one busy sender starve every other rig: its payloads
fill the queue ahead of theirs, and each waits behind all of them. Here each
rig taken on (:meth:`RigQueues.admit`) waits in its own queue; the payloads
of keys not taken on wait in one more queue that they share, so a flood of
new names costs the running rigs nothing either. A round
(:meth:`RigQueues.next_round`) takes the oldest payload of every queue that
has one: a rig waits at most one payload of each other rig per round,
whatever they send.

All queues together hold at most ``budget_bytes``, each payload counted
with its Python overhead (so that a flood of one-byte payloads is bounded
too). When a payload would exceed it, the oldest payloads of the queue
holding the most are dropped: a rig holding no more than its fair share
(the budget over the queues in use) never loses a payload to another's
flood, and one rig alone, such as a recording replayed as fast as possible,
may use the whole budget.
"""

from __future__ import annotations

from collections import deque

Payload = tuple[str, bytes, int]
"""(frames key, payload, arrival ``perf_counter_ns``)."""

PAYLOAD_OVERHEAD_BYTES = 160
"""What a queued payload costs beyond its bytes: its bytes object, its tuple, its arrival int and its deque slot
(CPython 3.11, 64-bit)."""


def payload_cost(payload: bytes) -> int:
    """The bytes one queued payload holds."""
    return len(payload) + PAYLOAD_OVERHEAD_BYTES


class _Waiting:
    """One queue, with the bytes it holds and the payloads dropped from it."""

    __slots__ = ("items", "queued_bytes", "dropped")

    def __init__(self) -> None:
        self.items: deque[Payload] = deque()
        self.queued_bytes = 0
        self.dropped = 0

    def take(self) -> Payload:
        item = self.items.popleft()
        self.queued_bytes -= payload_cost(item[1])
        return item


class RigQueues:
    """Per-rig queues of payloads, and one shared by the keys not taken on, served round-robin within
    ``budget_bytes``.

    Examples
    --------
    >>> queues = RigQueues(budget_bytes=3 * payload_cost(b"0"))
    >>> queues.admit("vmci/busy/frames")
    >>> for n in range(3):
    ...     queues.put("vmci/busy/frames", b"%d" % n, n)
    >>> queues.put("vmci/calm/frames", b"c", 9)
    >>> [payload for _, payload, _ in queues.next_round()]
    [b'1', b'c']
    >>> queues.dropped("vmci/busy/frames"), queues.backlog("vmci/busy/frames")
    (1, 1)
    """

    def __init__(self, budget_bytes: int) -> None:
        if budget_bytes < 1:
            raise ValueError(f"budget_bytes must be at least 1, got {budget_bytes}")
        self.budget_bytes = budget_bytes
        self.queued_bytes = 0
        self._rigs: dict[str, _Waiting] = {}
        self._newcomers = _Waiting()
        self._ready: dict[_Waiting, None] = {}
        """The queues holding a payload, in the order they became ready (an ordered set)."""

    def put(self, key: str, payload: bytes, arrival_ns: int) -> None:
        """Queue a payload of ``key``: in its rig's queue if the key was taken on, else among the newcomers;
        then drop the oldest of the fullest queue until all fit in the budget."""
        waiting = self._rigs.get(key, self._newcomers)
        waiting.items.append((key, payload, arrival_ns))
        cost = payload_cost(payload)
        waiting.queued_bytes += cost
        self.queued_bytes += cost
        self._ready[waiting] = None
        while self.queued_bytes > self.budget_bytes:
            # The putter, when it holds at least its share; else whoever holds the most (only then a scan).
            fullest = waiting if waiting.queued_bytes * len(self._ready) >= self.queued_bytes else max(
                self._ready, key=lambda queue: queue.queued_bytes)
            self.queued_bytes -= payload_cost(fullest.take()[1])
            fullest.dropped += 1
            if not fullest.items:
                del self._ready[fullest]

    def admit(self, key: str) -> None:
        """Give ``key`` a queue of its own from now on; its payloads waiting among the newcomers move to it, in
        order, ahead of any later one."""
        if key in self._rigs:
            return
        own = self._rigs[key] = _Waiting()
        newcomers = self._newcomers
        if any(item[0] == key for item in newcomers.items):
            others: deque[Payload] = deque()
            for item in newcomers.items:
                if item[0] == key:
                    own.items.append(item)
                    moved = payload_cost(item[1])
                    own.queued_bytes += moved
                    newcomers.queued_bytes -= moved
                else:
                    others.append(item)
            newcomers.items = others
            if not others:
                self._ready.pop(newcomers, None)
            self._ready[own] = None

    def forget(self, key: str) -> None:
        """Drop ``key``'s queue (its rig is gone): what it sends next waits among the newcomers again."""
        waiting = self._rigs.pop(key, None)
        if waiting is not None:
            self._ready.pop(waiting, None)
            self.queued_bytes -= waiting.queued_bytes

    def next_round(self) -> list[Payload]:
        """The oldest payload of every queue that holds one (the newcomers' queue counts as one rig)."""
        taken: list[Payload] = []
        for waiting in list(self._ready):
            item = waiting.take()
            self.queued_bytes -= payload_cost(item[1])
            taken.append(item)
            if not waiting.items:
                del self._ready[waiting]
        return taken

    def backlog(self, key: str) -> int:
        """Payloads waiting in ``key``'s own queue."""
        waiting = self._rigs.get(key)
        return 0 if waiting is None else len(waiting.items)

    def dropped(self, key: str) -> int:
        """Payloads dropped from ``key``'s own queue since it was taken on."""
        waiting = self._rigs.get(key)
        return 0 if waiting is None else waiting.dropped

    @property
    def newcomers_dropped(self) -> int:
        """Payloads of keys not taken on, dropped from their shared queue."""
        return self._newcomers.dropped

    @property
    def waiting(self) -> bool:
        """Whether any payload waits."""
        return bool(self._ready)
