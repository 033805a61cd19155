"""The compiled |W| (control/wnorm.py) is the Python one bit for bit, on random states and on states made of
values whose CPython square (libm's pow) differs from their rounded product; the HIL loop's cycle row uses it
(tests/test_control_compiled.py compares the compiled controller's w_norm with the scalar class's at every
cycle of a run). (The final square root hides a last-bit difference in a square nearly always: 3,000 random
states gave the same |W| from products, so these checks are of the order and the operations, not of pow.)"""

from __future__ import annotations

import numpy as np
import pytest

from mwov_hil.control.batch import nnasmc_ripple
from mwov_hil.control.batch.jit import HAVE_NUMBA

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed: the Python w_norm is used")


def _squares_that_differ(k: int, seed: int = 3) -> list[float]:
    """Values whose CPython square (libm's pow) is not their product rounded (about one in a thousand)."""
    rng = np.random.default_rng(seed)
    out: list[float] = []
    while len(out) < k:
        for v in rng.normal(size=20_000).tolist():
            if v ** 2 != v * v:
                out.append(v)
    return out[:k]


def test_the_compiled_ripple_w_norm_is_the_python_one_where_a_product_would_not_be():
    from mwov_hil.control.wnorm import COMPILED, ripple_w_norm

    assert COMPILED[nnasmc_ripple._w_norm] is ripple_w_norm
    n = 24
    p = np.zeros(64)
    p[17] = n
    for j, v in enumerate(_squares_that_differ(400)):
        st = np.zeros(nnasmc_ripple._WQ + 4 * n)
        st[nnasmc_ripple._WQ + j % (4 * n)] = v  # one knot weight (wsum 0: the deviation is the weight)
        py = nnasmc_ripple._w_norm(p, st)
        assert ripple_w_norm(p, st) == py
    vals = _squares_that_differ(4 * n + 4, seed=5)
    st = np.zeros(nnasmc_ripple._WQ + 4 * n)
    st[30:34], st[nnasmc_ripple._WQ:] = vals[:4], vals[4:]  # every square one whose product differs
    assert ripple_w_norm(p, st) == nnasmc_ripple._w_norm(p, st)
    rng = np.random.default_rng(7)
    for _ in range(2000):  # and any state: wsum, knots, scales
        st = rng.normal(size=nnasmc_ripple._WQ + 4 * n) * rng.choice([1e-6, 1e-3, 1.0, 50.0])
        assert ripple_w_norm(p, st) == nnasmc_ripple._w_norm(p, st)
