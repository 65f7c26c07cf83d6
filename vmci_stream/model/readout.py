"""From decided change points to the events a user sees: final, tentative and retracted.

The decision rule says which inferred change points are final; the read-out says where and
how they are reported: at the slowest sample near the inferred boundary (boundary
refinement), with the closed segment's start, its winning speed model and that model's
posterior share, and with the reference's length-1 merge when segments may be one sample
long. It also announces the MAP's newest change point early as tentative, and later
confirms (by a final event near it) or retracts it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vmci_stream.events import ChangePoint
from vmci_stream.model.backpointers import BackPointerWindow

RECENT_FINALS = 16
"""Final events kept to confirm announcements by (bounded: the few since the oldest unresolved one)."""


class ChangePointReadout:
    """Event read-out of one stream.

    Parameters
    ----------
    backpointers
        The recursion's window (times, starts, models, posteriors of each sample).
    speed_ring
        The newest ``len(speed_ring)`` hand speeds, indexed by sample modulo its length (read, not owned).
    min_segment_samples
        1 turns on the reference's length-1 merge; also how near a final change point must be to
        confirm a tentative one.
    refine_samples
        Report each change point at the slowest sample within this many samples (0: as inferred).
    bells
        Number of bell models: a segment whose model index is not below it is a rest segment (centre 0).
    tentative, tentative_hold
        Announce the MAP's newest change point once it stayed put ``tentative_hold`` samples.
    """

    def __init__(
        self,
        backpointers: BackPointerWindow,
        speed_ring: np.ndarray,
        *,
        min_segment_samples: int,
        refine_samples: int,
        bells: int,
        tentative: bool,
        tentative_hold: int,
    ) -> None:
        self._bp = backpointers
        self._speeds = speed_ring
        self.min_len = min_segment_samples
        self.refine_samples = refine_samples
        self.bells = bells
        self.tentative = tentative
        self.tentative_hold = tentative_hold
        # A final change point waiting for the length-1 merge; the stream start (0) is held
        # too, so that a first segment of length 1 moves the start rather than adding a boundary.
        self._held: int | None = 0 if self.min_len == 1 else None
        self.start = 0
        self._anchor = (0, 0)  # the newest reported final change point's inferred cluster [low, high] ...
        self._reported_final = 0  # ... and where it was reported (after refinement)
        # Tentative change points neither confirmed nor retracted yet: where inferred, and the event announcing
        # it, whose reported sample a retraction repeats (refined again later, it could land elsewhere).
        self._announced: list[tuple[int, ChangePoint]] = []
        # The newest final events' reported samples: what confirms an announcement. Announcements are resolved
        # once the decided horizon passes them, so only the last few finals can be near one.
        # A ring allocated whole: the state is all there from the first sample (far-off samples until filled).
        self._recent_finals = np.full(RECENT_FINALS, -(1 << 40), dtype=np.int64)
        self._finals_written = 0
        self._candidate = 0
        self._candidate_steps = 0

    @property
    def state_bytes(self) -> int:
        return 8 * (len(self._announced) * 12 + 10) + self._recent_finals.nbytes

    def finals(self, change_points: list[int], *, now: int, forced: bool, reach: int = 0) -> list[ChangePoint]:
        """Events for change points that became final, oldest first; ``reach``: the decision treated every
        change point within that many samples of the newest one as the same boundary."""
        emitted: list[ChangePoint] = []
        for c in change_points:
            if self.min_len > 1:
                emitted.append(self._change_point(c, "final", forced, now, reach))
                continue
            # Length-1 merge (reference read-out): [.., c-1, c, ..] keeps only c.
            if self._held == self.start and c == self.start + 1:
                self.start = c
            elif self._held is not None and self._held != c - 1 and self._held != self.start:
                emitted.append(self._change_point(self._held, "final", forced, now, reach))
            self._held = c
        return emitted

    def release_held(self, end: int) -> list[ChangePoint]:
        held, self._held = self._held, None
        if held is None or held == end - 1 or held == self.start:
            return []
        return [self._change_point(held, "final", False, end, 0)]

    def announce(self, now: int, floor: int) -> list[ChangePoint]:
        """Tentative events: retract what the decided horizon passed unconfirmed, announce a stable newcomer."""
        emitted = self.resolve(floor, now=now)
        newest = self._bp.start_of(now)
        reach = self.min_len
        if abs(newest - self._candidate) <= reach:
            self._candidate_steps += 1
        else:
            self._candidate, self._candidate_steps = newest, 1
        if (self._candidate_steps == self.tentative_hold and newest > floor
                and not any(abs(newest - a) <= reach for a, _ in self._announced)):
            announced = self._change_point(newest, "tentative", False, now, 0)
            emitted.append(announced)
            self._announced.append((newest, announced))
        return emitted

    def resolve(self, floor: int, *, now: int, everything: bool = False) -> list[ChangePoint]:
        """Retract each tentative change point the decided horizon has passed without a final one near it."""
        reach = self.min_len
        settled = [(a, event) for a, event in self._announced if everything or a + reach <= floor]
        if not settled:
            return []
        self._announced = [entry for entry in self._announced if entry not in settled]
        # Confirmed or not as a user sees it: by the reported samples of the final events, both refined.
        emitted_at_s = float(self._bp.time_s[(now - 1) % self._bp.window])
        return [dataclasses.replace(event, status="retracted", emitted_at_s=emitted_at_s) for _, event in settled
                if not bool((np.abs(self._recent_finals - event.sample_index) <= reach).any())]

    def _refined(self, c: int, floor: int, now: int) -> int:
        """The slowest sample within ``refine_samples`` of c that is after ``floor`` and still buffered."""
        k = self.refine_samples
        if k == 0 or c == 0:
            return c
        low = max(c - k, floor + 1, now - len(self._speeds))
        high = min(c + k, now - 1)
        if high < low:
            return c
        window = np.arange(low, high + 1)
        return int(window[np.argmin(self._speeds[window % len(self._speeds)])])

    def _change_point(self, c: int, status: str, forced: bool, now: int, reach: int) -> ChangePoint:
        bp = self._bp
        start = bp.start_of(c)
        # A segment that starts at the newest final change point starts where that one was reported.
        if self._anchor[0] <= start <= self._anchor[1]:
            reported_start = self._reported_final
        else:
            reported_start = self._refined(start, self._reported_final, now)
        reported = self._refined(c, reported_start, now)
        if status == "final":
            self._anchor, self._reported_final = (c - reach, c + reach), reported
            self._recent_finals[self._finals_written % RECENT_FINALS] = reported
            self._finals_written += 1
        model = int(bp.model[c % bp.window])
        return ChangePoint(
            status=status,  # type: ignore[arg-type]
            sample_index=reported,
            time_s=float(bp.time_s[reported % bp.window]),
            segment_start_index=reported_start,
            segment_start_s=float(bp.time_s[reported_start % bp.window]),
            centre=model + 1 if model < self.bells else 0,
            posterior=float(bp.posterior[c % bp.window]),
            emitted_at_s=float(bp.time_s[(now - 1) % bp.window]),
            forced=forced,
        )
