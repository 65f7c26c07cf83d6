"""What a receiver of ``vmci/<rig>/segments`` can tell from sequence numbers: lost, repeated events, restarts.

The segmenter numbers the events of a rig ``0, 1, 2, ...`` per run (one
service process); ``stream_started`` says which number a stream's first event
carries and ``end_of_stream`` the number after its last, so that a receiver
also notices events lost at the start or the end of a stream. A new
``run_id`` means the service restarted: its numbers begin again at 0, which is
a restart and not a loss. ``docs/reliability.md`` has the rules.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from vmci_stream.wire.messages import EndOfStream, SegmentEvent, StreamStarted

SegmentsMessage = StreamStarted | SegmentEvent | EndOfStream

MAX_GAPS_KEPT = 64
"""Gaps remembered with their position (the counts cover all of them): a long outage must not grow memory."""


@dataclass(frozen=True, slots=True)
class Gap:
    rig: str
    run_id: int
    first_missing: int
    """Sequence number of the first event that never arrived."""
    count: int


@dataclass
class _RigState:
    run_id: int | None = None
    expected: int | None = None
    """Sequence number of the next event; None while unknown (the receiver joined mid-run)."""


@dataclass
class EventSequence:
    """Follows the segments keys of any number of rigs, messages in arrival order (Zenoh keeps a publisher's order).

    ``observe`` returns how many events the message shows to be missing, so a receiver can log as they happen;
    the totals are in ``events``, ``missing``, ``repeated``, ``restarts`` and ``gaps``.
    """

    events: int = 0
    missing: int = 0
    repeated: int = 0
    """Events whose sequence number was seen before (a duplicate, or one that arrived out of order)."""
    restarts: int = 0
    """Times a rig's run changed after its first: the segmenter service restarted."""
    gaps: list[Gap] = field(default_factory=list)
    _rigs: dict[str, _RigState] = field(default_factory=dict)

    def observe(self, message: SegmentsMessage) -> int:
        state = self._rigs.setdefault(message.rig, _RigState())
        if message.run_id != state.run_id:
            if state.run_id is not None:
                self.restarts += 1
                # A new run numbers its events from 0: what it numbered before this message is lost to us.
                state.expected = 0
            state.run_id = message.run_id
        if isinstance(message, SegmentEvent):
            self.events += 1
            if state.expected is not None and message.sequence < state.expected:
                self.repeated += 1
                return 0
            lost = self._lost(message, state, message.sequence)
            state.expected = message.sequence + 1
            return lost
        # stream_started: the first event's number; end_of_stream: the number after the last.
        lost = self._lost(message, state, message.sequence)
        state.expected = max(message.sequence, state.expected or 0)
        return lost

    def _lost(self, message: SegmentsMessage, state: _RigState, sequence: int) -> int:
        if state.expected is None or sequence <= state.expected:
            return 0
        count = sequence - state.expected
        self.missing += count
        if len(self.gaps) < MAX_GAPS_KEPT:
            self.gaps.append(Gap(message.rig, message.run_id, state.expected, count))
        return count
