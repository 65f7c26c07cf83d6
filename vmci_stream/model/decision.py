"""When an inferred change point becomes final: the decision rule of online vMCI (docs/design.md §3, online and fixed memory).

Two rules share the same bookkeeping:

- *agreement* (``lag=None``, the reference's read-out): a change point is final when every
  alive hypothesis' chain passes through it (their lowest common ancestor). One hypothesis
  of negligible weight holds every decision back, for seconds.
- *bounded lag*: the MAP's oldest undecided change point ``c`` becomes final as soon as
  hypotheses holding at least ``1 - epsilon`` of the weight have a change point within
  ``reach`` samples of it (hypotheses that disagree only on where exactly the boundary lies
  agree that it is there). Once it is ``lag`` samples old it is decided either way: final
  if that weight is at least one half, rejected otherwise. Rejection is a decision too:
  the stretch older than ``lag`` is settled, and no change point is ever announced in it later.
  Every final change point is therefore emitted at most ``lag`` samples after its inferred
  position, by construction.

Either way the filter then conditions on the decision: hypotheses that contradict it are
dropped, so a final event is never contradicted later. When no change point was final for
``max_segment_samples`` samples the MAP chain's oldest undecided one is forced.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from vmci_stream.model.backpointers import BackPointerWindow
from vmci_stream.model.hypotheses import HypothesisSet, StepScores


@dataclass(frozen=True, slots=True)
class Decision:
    """Change points that became final together."""

    change_points: list[int]
    forced: bool = False
    reach: int = 0
    """Change points up to this many samples after the newest one belong to the same boundary."""


class StepDecisions(NamedTuple):
    """What one step decided, for the read-out.

    Attributes
    ----------
    decisions
        The change points that became final, oldest first, in the groups they were decided in.
    floor
        The decided horizon: every change point at or before this sample is final or rejected, and none is
        ever announced there later.
    """

    decisions: list[Decision]
    floor: int


class DecisionRule:
    """Decides, after each step, which change points are final, and conditions the hypotheses on it.

    Parameters
    ----------
    max_segment_samples
        ``L_max``: the longest stretch without a final change point before one is forced.
    lag
        ``None``: the agreement rule. Otherwise the bounded-lag rule's deadline, in samples.
    epsilon
        The bounded-lag rule decides early once ``1 - epsilon`` of the weight agrees.
    reach
        Change points within this many samples of each other are the same boundary.
    """

    def __init__(self, *, max_segment_samples: int, lag: int | None, epsilon: float, reach: int) -> None:
        self.max_len = max_segment_samples
        self.lag = lag
        self.epsilon = epsilon
        self.reach = reach
        self._floor = 0  # every change point at or before this sample is decided
        self.last_boundary = 0  # the newest final change point, as inferred

    def decide(self, t: int, hypotheses: HypothesisSet, backpointers: BackPointerWindow,
               scores: StepScores) -> StepDecisions:
        """Decisions after sample ``t - 1`` (``t`` samples seen), from the step's ``scores`` of ``hypotheses``."""
        decisions: list[Decision] = []
        # Every chain passes through the oldest alive start or an older change point: when that start is
        # decided already, so is their common ancestor (skip the search).
        if not hypotheses.n_slots or hypotheses.slot_start[0] > self._floor:
            members = set(hypotheses.slot_start[: hypotheses.n_slots].tolist())
            members.add(t)
            common = backpointers.common_ancestor(members, self._floor)
        else:
            common = self._floor
        if common > self._floor:
            chain = backpointers.chain(common, stop=self._floor) + [common]
            decisions.append(Decision(chain))
            self._floor = self.last_boundary = common
        if self.lag is not None:
            committed, scores = self._commit(t, self.lag, hypotheses, backpointers, scores)
            decisions += committed
            scores = self._settle_older_than_lag(t, self.lag, hypotheses, backpointers, scores)
        if t - self.last_boundary >= self.max_len:
            decisions += self._force(t, hypotheses, backpointers, scores)
        return StepDecisions(decisions, self._floor)

    def remaining(self, t: int, backpointers: BackPointerWindow) -> StepDecisions:
        """End of stream: the MAP traceback from the last sample decides every change point still open."""
        chain = backpointers.chain(t, stop=self._floor)
        self._floor = t
        return StepDecisions([Decision(chain)], self._floor)

    def _commit(self, t: int, lag: int, hypotheses: HypothesisSet, backpointers: BackPointerWindow,
                scores: StepScores) -> tuple[list[Decision], StepScores]:
        decisions: list[Decision] = []
        newest = t - 1
        while True:
            chain = backpointers.chain(t, stop=self._floor)
            if not chain:
                return decisions, scores
            c = chain[0]
            weight = scores.viterbi
            finite = np.isfinite(weight)
            if not finite.any():
                return decisions, scores
            weight = np.where(finite, np.exp(weight - weight[finite].max()), 0.0)
            landed = backpointers.landing(hypotheses.slot_start[: hypotheses.n_slots], c + self.reach)
            near = (landed >= max(c - self.reach, self._floor + 1))[hypotheses.slots_of()]
            share = weight[near].sum() / weight.sum()
            due = newest - c >= lag
            if not (share >= 1.0 - self.epsilon or (due and share >= 0.5)):
                return decisions, scores
            scores = hypotheses.keep(near, scores)
            decisions.append(Decision([c], reach=self.reach))
            self.last_boundary = c
            self._floor = min(c + self.reach, newest)

    def _settle_older_than_lag(self, t: int, lag: int, hypotheses: HypothesisSet, backpointers: BackPointerWindow,
                               scores: StepScores) -> StepScores:
        """Whatever is older than the lag and not final is no change point: drop hypotheses that say otherwise."""
        horizon = t - 1 - lag
        floor = self._floor
        if horizon <= floor:
            return scores
        # A typical step drops one slot (the one that just passed the horizon undecided), if any.
        landed = backpointers.land(hypotheses.slot_start[: hypotheses.n_slots].tolist(), horizon)
        unsettled = [slot for slot, change_point in enumerate(landed) if change_point > floor]
        if unsettled:
            scores = hypotheses.drop_slots(unsettled, scores)
        self._floor = horizon
        return scores

    def _force(self, t: int, hypotheses: HypothesisSet, backpointers: BackPointerWindow,
               scores: StepScores) -> list[Decision]:
        """Nothing was final within L_max: make the MAP chain's oldest undecided change point final."""
        chain = backpointers.chain(t, stop=self._floor)
        if not chain:  # the MAP segment itself starts at the last decision: nothing to force
            return []
        forced = chain[0]
        landed = backpointers.landing(hypotheses.slot_start[: hypotheses.n_slots], forced)
        # The last pruning of the step: nothing reads the scores after it.
        hypotheses.keep((landed == forced)[hypotheses.slots_of()], scores)
        self._floor = self.last_boundary = forced
        return [Decision([forced], forced=True)]
