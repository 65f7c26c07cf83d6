"""Generic checks that every online segmenter of the project must pass (as river's ``checks`` do).

Each check makes segmenters with ``make``, feeds them ``samples`` through the shared shape
(:class:`~vmci_stream.segmenters.OnlineSegmenter`: ``feed(sample)``, ``finish()``, ``state_bytes``) and
raises ``AssertionError`` naming what went wrong. A sample is one value or a tuple of values; the arrays
in it are the caller's.

Examples
--------
>>> from vmci_stream.model.baselines import LocalMinimumDetector
>>> check_segmenter(lambda: LocalMinimumDetector(1), [float(v) for v in [3, 2, 1, 2, 3, 2, 1, 2, 3]])
"""

from __future__ import annotations

import pickle
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np

from vmci_stream.segmenters import OnlineSegmenter, run_online

SampleT = TypeVar("SampleT")
Make = Callable[[], OnlineSegmenter[SampleT, Any]]


def check_deterministic(make: Make[SampleT], samples: Sequence[SampleT]) -> None:
    """The same input (and seed) gives the same output."""
    first, second = run_online(make(), samples), run_online(make(), samples)
    assert first == second, "two runs over the same samples disagree"


def _parts(sample: object) -> tuple[Any, ...]:
    return sample if isinstance(sample, tuple) else (sample,)


def check_inputs_neither_changed_nor_kept(make: Make[SampleT], samples: Sequence[SampleT]) -> None:
    """The caller's arrays are not written to, and a caller may reuse one buffer for every sample."""
    before = [tuple(np.array(a, copy=True) if isinstance(a, np.ndarray) else a for a in _parts(s)) for s in samples]
    expected = run_online(make(), samples)
    for original, sample in zip(before, samples):
        for a, b in zip(original, _parts(sample)):
            if isinstance(a, np.ndarray):
                assert np.array_equal(a, b, equal_nan=True), "the segmenter wrote to the caller's array"
    buffers: dict[int, np.ndarray] = {}

    def into_buffers(sample: SampleT) -> Any:
        """The sample with each of its arrays copied into the one buffer kept for its place."""
        reused = list(_parts(sample))
        for i, value in enumerate(reused):
            if isinstance(value, np.ndarray):
                reused[i] = buffers.setdefault(i, np.empty_like(value))
                reused[i][...] = value
        return tuple(reused) if isinstance(sample, tuple) else reused[0]

    out = run_online(make(), (into_buffers(sample) for sample in samples))
    assert out == expected, "reusing one input buffer per sample changed the output: the segmenter kept a reference"


def check_pickle_mid_stream(make: Make[SampleT], samples: Sequence[SampleT]) -> None:
    """A segmenter pickled and restored mid-stream continues with identical output."""
    half = len(samples) // 2
    original = make()
    for sample in samples[:half]:
        original.feed(sample)
    restored = pickle.loads(pickle.dumps(original))
    assert run_online(original, samples[half:]) == run_online(restored, samples[half:]), (
        "a pickled-and-restored segmenter continued differently"
    )


def reachable_state_bytes(obj: Any) -> int:
    """Bytes of every writable array and every list, tuple, set, dict or deque reachable from ``obj``'s
    attributes (read-only arrays are tables shared between streams and are not per-stream state)."""
    seen: set[int] = set()
    total = 0
    stack = [obj]
    while stack:
        item = stack.pop()
        if id(item) in seen:
            continue
        seen.add(id(item))
        if isinstance(item, np.ndarray):
            total += item.nbytes if item.flags.writeable and item.base is None else 0
        elif isinstance(item, (list, tuple, set, frozenset, deque)):
            total += 8 * len(item)
            stack.extend(item)
        elif isinstance(item, dict):
            total += 16 * len(item)
            stack.extend(item.values())
        elif hasattr(item, "__dict__") and not isinstance(item, type) and not isinstance(item, np.random.Generator):
            stack.extend(vars(item).values())
        elif hasattr(item, "__slots__") and not isinstance(item, type):
            stack.extend(getattr(item, name) for name in item.__slots__ if hasattr(item, name))
    return total


def check_state_bytes_counts_everything(segmenter: OnlineSegmenter[Any, Any]) -> None:
    """``state_bytes`` is at least what its arrays and containers hold."""
    reachable = reachable_state_bytes(segmenter)
    assert segmenter.state_bytes >= reachable, (
        f"state_bytes {segmenter.state_bytes} is below the {reachable} bytes its arrays and containers hold"
    )


def check_segmenter(make: Make[SampleT], samples: Sequence[SampleT]) -> None:
    """Every generic check, on ``samples``."""
    check_deterministic(make, samples)
    check_inputs_neither_changed_nor_kept(make, samples)
    check_pickle_mid_stream(make, samples)
    segmenter = make()
    for sample in samples:
        segmenter.feed(sample)
        check_state_bytes_counts_everything(segmenter)
