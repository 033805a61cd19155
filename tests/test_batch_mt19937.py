"""The compiled simulator's Mersenne Twister (sim/batch/compiled.py) draws CPython's numbers: the
sensor noise of a batched run is `random.Random(seed)`'s, word for word, across refills."""

from __future__ import annotations

import random

import numpy as np
import pytest

from mwov_hil.sim.batch import compiled

DRAWS = 3 * 624 + 5  # four refills: a fresh state refills at its first draw, then every 624


def _state(seed: int) -> np.ndarray:
    mt = np.zeros(627, dtype=np.int64)
    mt[:625] = random.Random(seed).getstate()[1]
    return mt


def _draws(fn, seed: int) -> list[int]:
    mt = _state(seed)
    return [int(fn(mt)) for _ in range(DRAWS)]


@pytest.mark.parametrize("seed", [0, 1, 12345, 2**32 + 7])
def test_genrand_is_cpythons_across_refills(seed: int) -> None:
    ref = random.Random(seed)
    want = [ref.getrandbits(32) for _ in range(DRAWS)]
    assert _draws(getattr(compiled._genrand, "py_func", compiled._genrand), seed) == want
    if hasattr(compiled._genrand, "py_func"):  # the compiled function, where numba is installed
        assert _draws(compiled._genrand, seed) == want


def test_random_is_cpythons() -> None:
    ref = random.Random(99)
    mt = _state(99)
    fn = compiled._random
    assert [fn(mt) for _ in range(2000)] == [ref.random() for _ in range(2000)]
