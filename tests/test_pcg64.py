"""The particle filter's generator is numpy's default_rng, bit for bit, without importing numpy.random."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vmci_stream.model.pcg64 import Pcg64, seed_sequence_words


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.integers(0, 2**32 + 10), st.integers(0, 2**200)))
def test_the_same_seed_state_and_doubles_as_numpys_default_rng(seed: int) -> None:
    assert seed_sequence_words(seed, 8) == np.random.SeedSequence(seed).generate_state(8).tolist()
    ours = Pcg64(seed)
    assert [ours.random() for _ in range(300)] == np.random.default_rng(seed).random(300).tolist()


def test_a_pickled_generator_goes_on_with_the_same_numbers() -> None:
    generator = Pcg64(3)
    generator.random()
    copy = pickle.loads(pickle.dumps(generator))
    assert [copy.random() for _ in range(10)] == [generator.random() for _ in range(10)]


@pytest.mark.parametrize("seed", [-1, 1.5, True, "0", None])
def test_a_seed_that_is_not_a_non_negative_integer_is_refused(seed: object) -> None:
    with pytest.raises(ValueError, match="non-negative integer"):
        Pcg64(seed)  # type: ignore[arg-type]
