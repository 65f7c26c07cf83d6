"""The back-pointer window of the online Viterbi recursion: per sample, where the MAP's last segment started.

Entry ``k`` holds what the recursion found once samples ``0..k-1`` were seen: ``log P_k^MAP``
(the best segmentation with a change point at k), the start of that segmentation's last
segment, its speed model and that model's posterior share. Following starts back from any
sample gives a chain of change points. The window is a ring of fixed length: the decision
rule keeps everything that is still undecided inside it (design §3).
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
        self.segment_start = np.zeros(window, dtype=np.int64)
        self.model = np.zeros(window, dtype=np.int64)
        self.log_map = np.full(window, NEG_INF)
        self.posterior = np.zeros(window)
        self.time_s = np.zeros(window)

    @property
    def state_bytes(self) -> int:
        return int(sum(a.nbytes for a in (self.segment_start, self.model, self.log_map, self.posterior, self.time_s)))

    def record(self, k: int, *, log_map: float, segment_start: int, model: int, posterior: float) -> None:
        i = k % self.window
        self.log_map[i] = log_map
        self.segment_start[i] = segment_start
        self.model[i] = model
        self.posterior[i] = posterior

    def start_of(self, k: int) -> int:
        """Start of the last segment of the MAP segmentation of the samples before k (k's parent)."""
        return int(self.segment_start[k % self.window])

    def chain(self, index: int, stop: int) -> list[int]:
        """Change points on the chain from ``index`` down to ``stop`` (exclusive), ascending."""
        chain = []
        c = self.start_of(index)
        while c > stop:
            chain.append(c)
            c = self.start_of(c)
        chain.reverse()
        return chain

    def landing(self, starts: np.ndarray, above: int) -> np.ndarray:
        """For each segment start, the newest change point at or below ``above`` on its chain
        (the start itself when it is not above)."""
        landed = np.array(starts, dtype=np.int64)
        # All chains step back together; each pass moves every chain still above by one change point.
        while (pending := landed > above).any():
            landed[pending] = self.segment_start[landed[pending] % self.window]
        return landed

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
