"""The back-pointer window of the online Viterbi recursion: per sample, where the MAP's last segment started.

Entry ``k`` holds what the recursion found once samples ``0..k-1`` were seen: ``log P_k^MAP``
(the best segmentation with a change point at k), the start of that segmentation's last
segment, its speed model and that model's posterior share. Following starts back from any
sample gives a chain of change points. The window is a ring of fixed length: the decision
rule keeps everything that is still undecided inside it (docs/design.md §3, online and fixed memory).
"""

from __future__ import annotations

import heapq

import numpy as np

NEG_INF = -np.inf


class BackPointerWindow:
    """Ring of the recursion's per-sample results, ``window`` samples deep.

    Examples
    --------
    >>> window = BackPointerWindow(8)
    >>> window.record(3, log_map=0.0, segment_start=0, model=0, posterior=1.0)
    >>> window.record(6, log_map=0.0, segment_start=3, model=1, posterior=1.0)
    >>> window.chain(6, stop=0)
    [3]
    """

    def __init__(self, window: int) -> None:
        self.window = window
        # Lists, not arrays: every access is to one entry (a record, a step along a chain), and indexing a list
        # costs a fraction of an array's element access and its conversion to a Python number.
        self.segment_start = [0] * window
        self.model = [0] * window
        self.log_map = [NEG_INF] * window
        self.posterior = [0.0] * window
        self.time_s = [0.0] * window

    @property
    def state_bytes(self) -> int:
        return 8 * sum(len(a) for a in (self.segment_start, self.model, self.log_map, self.posterior, self.time_s))

    def record(self, k: int, *, log_map: float, segment_start: int, model: int, posterior: float) -> None:
        i = k % self.window
        self.log_map[i] = log_map
        self.segment_start[i] = segment_start
        self.model[i] = model
        self.posterior[i] = posterior

    def start_of(self, k: int) -> int:
        """Start of the last segment of the MAP segmentation of the samples before k (k's parent)."""
        return self.segment_start[k % self.window]

    def chain(self, index: int, stop: int) -> list[int]:
        """Change points on the chain from ``index`` down to ``stop`` (exclusive), ascending."""
        parent, window = self.segment_start, self.window
        chain = []
        c = parent[index % window]
        while c > stop:
            chain.append(c)
            c = parent[c % window]
        chain.reverse()
        return chain

    def land(self, starts: list[int], above: int) -> list[int]:
        """For each segment start, the newest change point at or below ``above`` on its chain
        (the start itself when it is not above)."""
        parent, window = self.segment_start, self.window
        # A handful of starts, each a step or two: plain Python beats numpy's per-call cost.
        landed = []
        for c in starts:
            while c > above:
                c = parent[c % window]
            landed.append(c)
        return landed

    def landing(self, starts: np.ndarray, above: int) -> np.ndarray:
        """:meth:`land` for an array of starts, as an array (to index the hypotheses' slots with)."""
        return np.array(self.land(starts.tolist(), above), dtype=np.int64)

    def common_ancestor(self, members: set[int], floor: int) -> int:
        """The newest change point every member's chain passes through, or ``floor`` when that is older.

        In a tree whose parents are older, keep replacing the newest node by its parent until one is left.
        """
        newest_first = [-node for node in members]
        heapq.heapify(newest_first)
        while len(newest_first) > 1:
            newest = -heapq.heappop(newest_first)
            parent = self.start_of(newest)
            if parent <= floor:
                return floor
            if parent not in members:
                members.add(parent)
                heapq.heappush(newest_first, -parent)
        return -newest_first[0]
