"""How far a rig's stream time may run ahead of the wall clock.

Every 1/20 s of stream time is a step of the engine, whatever the wall clock
says. A sender whose frames claim a minute of stream time a millisecond
apart costs a minute of segmenting per millisecond, and every other rig
waits behind it. A live source runs at the wall clock's pace: its lead
stays near zero, and a burst of frames its network or its bridge held back
stays within a few seconds. So the lead is bounded, and frames beyond it
are refused (``ahead_of_wall_clock``) before they reach the engine.

The lead lives as long as the rig, across its streams: starting stream after
stream, each with a fresh clock, gains no time. A recording replayed faster
than real time (``vmci replay --max``) runs ahead on purpose: its rig has to
be named in the service's configuration (``unpaced_rigs``), which a sender
cannot change.
"""

from __future__ import annotations


class WallClockPace:
    """The lead of one rig's stream time over the wall clock, with frames beyond ``max_lead_s`` refused.

    The lead grows by each accepted frame's stream time after the previous one (one source period for the first
    of a stream) and shrinks by the wall time between their arrivals, never below zero: a source that lagged
    banks nothing. Arrival times are clamped to now, and to no earlier than the previous one (and, for the
    first frame, than ``max_lead_s`` ago), so that a forged arrival stamp cannot make wall time pass faster.

    Examples
    --------
    >>> pace = WallClockPace(max_lead_s=1.0)
    >>> second = 1_000_000_000
    >>> [pace.admits(n * second // 2, arrival_ns=0, now_ns=0, period_ns=second // 2) for n in range(4)]
    [True, True, False, False]
    >>> pace.admits(3 * second // 2, arrival_ns=second, now_ns=second, period_ns=second // 2)
    True
    """

    __slots__ = ("max_lead_ns", "lead_ns", "_time_ns", "_arrival_ns")

    def __init__(self, max_lead_s: float) -> None:
        if not max_lead_s > 0:
            raise ValueError(f"max_lead_s must be greater than 0, got {max_lead_s}")
        self.max_lead_ns = round(max_lead_s * 1e9)
        self.lead_ns = 0
        self._time_ns: int | None = None
        """Stream time of the latest accepted frame of the current stream; None at a stream's start."""
        self._arrival_ns: int | None = None
        """Arrival (as clamped) of the latest accepted frame, of any stream."""

    def admits(self, time_ns: int, *, arrival_ns: int, now_ns: int, period_ns: int) -> bool:
        """Whether a frame at stream time ``time_ns`` (after the previous accepted one), arriving at
        ``arrival_ns`` (``now_ns`` the same clock's now), stays within the lead; if it does, it is counted."""
        previous = self._arrival_ns
        floor = now_ns - self.max_lead_ns if previous is None else previous
        arrival = min(max(arrival_ns, floor), now_ns)
        advance = period_ns if self._time_ns is None else time_ns - self._time_ns
        lead = max(0, self.lead_ns + advance - (0 if previous is None else arrival - previous))
        if lead > self.max_lead_ns:
            return False
        self.lead_ns, self._time_ns, self._arrival_ns = lead, time_ns, arrival
        return True

    def new_stream(self) -> None:
        """The next frame starts a stream, on a clock of its own: the lead and the wall clock carry over."""
        self._time_ns = None
