"""numpy's default random generator, for the one number a step's resampling draws.

The stratified resampling of :class:`~vmci_stream.model.hypotheses.HypothesisSet` draws one uniform per
step. Importing ``numpy.random`` for it costs every process that segments 6.7 MB of RSS (``vmci serve``
idles at about 47 MB). :class:`Pcg64` is ``numpy.random.default_rng(seed)`` (PCG64, XSL-RR output,
seeded through ``SeedSequence``) in plain Python integers: its :meth:`~Pcg64.random` returns the same
doubles, bit for bit, so segmentations are unchanged (the tests compare the two over many seeds).
"""

from __future__ import annotations

_MASK32 = (1 << 32) - 1
_MASK64 = (1 << 64) - 1
_MASK128 = (1 << 128) - 1
# SeedSequence's hash constants (numpy/random/bit_generator.pyx).
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_MULT_L, _MIX_MULT_R = 0xCA01F9DD, 0x4973F715
_XSHIFT = 16
_POOL_SIZE = 4
_MULTIPLIER = 0x2360ED051FC65DA44385DF649FCCF645
"""PCG's default 128-bit multiplier."""


def seed_sequence_words(seed: int, words: int) -> list[int]:
    """``numpy.random.SeedSequence(seed).generate_state(words)``: 32-bit words from a non-negative seed."""
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    entropy = [seed & _MASK32]
    seed >>= 32
    while seed:
        entropy.append(seed & _MASK32)
        seed >>= 32
    hash_const = _INIT_A

    def hashmix(value: int) -> int:
        nonlocal hash_const
        value ^= hash_const
        hash_const = (hash_const * _MULT_A) & _MASK32
        value = (value * hash_const) & _MASK32
        return value ^ (value >> _XSHIFT)

    def mix(x: int, y: int) -> int:
        result = (_MIX_MULT_L * x - _MIX_MULT_R * y) & _MASK32
        return result ^ (result >> _XSHIFT)

    pool = [hashmix(entropy[i] if i < len(entropy) else 0) for i in range(_POOL_SIZE)]
    for source in range(_POOL_SIZE):
        for target in range(_POOL_SIZE):
            if source != target:
                pool[target] = mix(pool[target], hashmix(pool[source]))
    for word in entropy[_POOL_SIZE:]:
        for target in range(_POOL_SIZE):
            pool[target] = mix(pool[target], hashmix(word))
    hash_const = _INIT_B
    state = []
    for i in range(words):
        value = pool[i % _POOL_SIZE] ^ hash_const
        hash_const = (hash_const * _MULT_B) & _MASK32
        value = (value * hash_const) & _MASK32
        state.append(value ^ (value >> _XSHIFT))
    return state


class Pcg64:
    """``numpy.random.default_rng(seed)`` for :meth:`random` alone: two integers of state.

    Examples
    --------
    >>> import numpy as np
    >>> Pcg64(7).random() == np.random.default_rng(7).random()
    True
    """

    def __init__(self, seed: int) -> None:
        words = seed_sequence_words(seed, 8)
        # generate_state(4, uint64): little-endian pairs of words; the seed is the first two, the stream the rest.
        high, low, inc_high, inc_low = (words[2 * k] | words[2 * k + 1] << 32 for k in range(4))
        self._increment = (((inc_high << 64 | inc_low) << 1) | 1) & _MASK128
        self._state = 0
        self._step()
        self._state = (self._state + (high << 64 | low)) & _MASK128
        self._step()

    def _step(self) -> None:
        self._state = (self._state * _MULTIPLIER + self._increment) & _MASK128

    def next_uint64(self) -> int:
        """The next 64 random bits (XSL-RR output of the advanced state)."""
        self._step()
        state = self._state
        value = ((state >> 64) ^ state) & _MASK64
        rotation = state >> 122
        return ((value >> rotation) | (value << (-rotation & 63))) & _MASK64

    def random(self) -> float:
        """A double uniform in [0, 1), as numpy's ``Generator.random()`` draws it: the top 53 bits."""
        return (self.next_uint64() >> 11) * (1.0 / 9007199254740992.0)
