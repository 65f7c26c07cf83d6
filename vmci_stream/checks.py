"""Generic checks that every online segmenter of the project must pass (as river's ``checks`` do).

A segmenter is driven through a *step* function that feeds it one sample (a tuple of the
arguments of its ``update``/``push``) and returns what it emitted; ``finish()`` ends the
stream. Each check raises ``AssertionError`` naming what went wrong.

Examples
--------
>>> from vmci_stream.model.baselines import LocalMinimumDetector
>>> samples = [(float(v),) for v in [3, 2, 1, 2, 3, 2, 1, 2, 3]]
>>> check_segmenter(lambda: LocalMinimumDetector(1), lambda s, sample: s.update(*sample), samples)
"""

from __future__ import annotations

import pickle
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np

S = TypeVar("S")
Step = Callable[[Any, tuple], list]


def _run(segmenter: Any, step: Step, samples: Sequence[tuple]) -> list:
    out: list = []
    for sample in samples:
        out += step(segmenter, sample)
    return out + segmenter.finish()


def check_deterministic(make: Callable[[], S], step: Step, samples: Sequence[tuple]) -> None:
    """The same input (and seed) gives the same output."""
    first, second = _run(make(), step, samples), _run(make(), step, samples)
    assert first == second, "two runs over the same samples disagree"


def check_inputs_neither_changed_nor_kept(make: Callable[[], S], step: Step, samples: Sequence[tuple]) -> None:
    """The caller's arrays are not written to, and a caller may reuse one buffer for every sample."""
    before = [tuple(np.array(a, copy=True) if isinstance(a, np.ndarray) else a for a in s) for s in samples]
    expected = _run(make(), step, samples)
    for original, sample in zip(before, samples):
        for a, b in zip(original, sample):
            if isinstance(a, np.ndarray):
                assert np.array_equal(a, b, equal_nan=True), "the segmenter wrote to the caller's array"
    segmenter = make()
    buffers: dict[int, np.ndarray] = {}
    out: list = []
    for sample in samples:
        reused = list(sample)
        for i, value in enumerate(sample):
            if isinstance(value, np.ndarray):
                reused[i] = buffers.setdefault(i, np.empty_like(value))
                reused[i][...] = value
        out += step(segmenter, tuple(reused))
    out += segmenter.finish()
    assert out == expected, "reusing one input buffer per sample changed the output: the segmenter kept a reference"


def check_pickle_mid_stream(make: Callable[[], S], step: Step, samples: Sequence[tuple]) -> None:
    """A segmenter pickled and restored mid-stream continues with identical output."""
    half = len(samples) // 2
    original = make()
    for sample in samples[:half]:
        step(original, sample)
    restored = pickle.loads(pickle.dumps(original))
    assert _run(original, step, samples[half:]) == _run(restored, step, samples[half:]), (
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


def check_state_bytes_counts_everything(segmenter: Any) -> None:
    """``state_bytes`` is at least what its arrays and containers hold."""
    reachable = reachable_state_bytes(segmenter)
    assert segmenter.state_bytes >= reachable, (
        f"state_bytes {segmenter.state_bytes} is below the {reachable} bytes its arrays and containers hold"
    )


def check_segmenter(make: Callable[[], S], step: Step, samples: Sequence[tuple]) -> None:
    """Every generic check, on ``samples`` (state_bytes only where the segmenter reports it)."""
    check_deterministic(make, step, samples)
    check_inputs_neither_changed_nor_kept(make, step, samples)
    check_pickle_mid_stream(make, step, samples)
    segmenter = make()
    for sample in samples:
        step(segmenter, sample)
        if hasattr(segmenter, "state_bytes"):
            check_state_bytes_counts_everything(segmenter)
