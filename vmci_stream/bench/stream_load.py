"""Synthetic multi-rig load for the stream benchmark, and the arithmetic of its results.

Every rig replays the hand, elbow and shoulder markers of the embedded
500 Hz recording, each from its own starting frame, so that the rigs'
segmenters do not all decide on the same frame. Times are the frame index
over the rate; the recording wraps around for long runs.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import chain
from pathlib import Path

from vmci_stream.io.recording.reader import DEFAULT_RECORDING, read_recording
from vmci_stream.service.percentiles import percentiles
from vmci_stream.wire.frames import encode_frame_values
from vmci_stream.wire.messages import Percentiles

# Starting frames of consecutive rigs are this many frames apart (a prime, so phases do not line up).
_PHASE_STEP = 7919


class LoadSource:
    def __init__(self, rate_hz: float, recording: Path = DEFAULT_RECORDING) -> None:
        frames = read_recording(recording).frames()
        self.rate_hz = rate_hz
        self.names = tuple(frames[0].markers)
        self._coordinates = [list(chain.from_iterable(f.markers.values())) for f in frames]
        self._period_ns = round(1e9 / rate_hz)

    def position_mm(self, marker: str, i: int) -> tuple[float, float, float]:
        """``marker``'s coordinates in frame ``i`` of the first rig (the one :meth:`payload` sends as ``rig_index`` 0)."""
        at = 3 * self.names.index(marker)
        x, y, z = self._coordinates[i % len(self._coordinates)][at : at + 3]
        return x, y, z

    def payload(self, rig: str, rig_index: int, i: int) -> bytes:
        """Frame ``i`` (0, 1, ...) of the ``rig_index``-th rig."""
        coordinates = self._coordinates[(i + rig_index * _PHASE_STEP) % len(self._coordinates)]
        return encode_frame_values(rig, i + 1, i * self._period_ns, self.rate_hz, self.names, coordinates)


def per_frame(total: float, frames: int) -> float | None:
    return total / frames if frames else None


def difference(total: float | None, part: float | None) -> float | None:
    return None if total is None or part is None else total - part


def merged_percentiles(groups: Sequence[Sequence[float]]) -> Percentiles:
    return percentiles(list(chain.from_iterable(groups)))


def next_rig_count(sustained: dict[int, bool], limit: int) -> int | None:
    """The next rig count to try: doubling until one fails, then bisecting; None when the answer is known."""
    good = max((n for n, ok in sustained.items() if ok), default=0)
    bad = min((n for n, ok in sustained.items() if not ok), default=None)
    if bad is None:
        if good >= limit:
            return None
        return min(limit, max(1, 2 * good))
    if bad - good <= max(1, good // 10):  # within 10 %: close enough for a capacity figure
        return None
    return (good + bad) // 2
