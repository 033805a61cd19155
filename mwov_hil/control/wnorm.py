"""|W| compiled, for the controllers whose scalar `w_norm` is a Python loop over their weights.

The HIL loop records |W| (records.py's `w_norm` column) in every cycle row. The phase-lattice NNASMC's
is a sum over 4 x n_knots weights in Python (batch/nnasmc_ripple.py `_w_norm`, in the scalar class's order):
12-30 us a cycle, more than its whole compiled control step. This is that sum compiled, with the same
operations in the same order, so the same bits:
- each square is libm's pow(d, 2.0), as CPython's `d ** 2` is, with the exponent passed at run time: numba
  would fold a constant `** 2` into d * d, which differs from pow(d, 2.0) in the last bit for about one
  value in a thousand (tests/test_wnorm_compiled.py checks values where they differ);
- each wheel's sum starts from 0.0 and adds left to right, as CPython 3.11's `sum` of floats does.
Without numba `COMPILED` is empty and the Python function stays in use.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from mwov_hil.control.batch import nnasmc_ripple
from mwov_hil.control.batch.jit import HAVE_NUMBA, jit

Arr = np.ndarray
_WQ = nnasmc_ripple._WQ  # where the knot weights start in the ripple kernel's state row


@jit
def _ripple_w_norm_k(p: Arr, st: Arr, two: float) -> float:
    n = int(p[17])
    tot = 0.0
    for i in range(4):
        m = st[26 + i] / n  # wsum_i / n_knots
        acc = 0.0
        o = _WQ + i * n
        for j in range(n):
            acc += math.pow(st[o + j] - m, two)
        tot += acc + math.pow(st[30 + i], two)  # + c_i ** 2
    return math.sqrt(tot)


def ripple_w_norm(p: Arr, st: Arr) -> float:
    """batch/nnasmc_ripple.py `_w_norm(p, st)`, compiled: the same value, bit for bit."""
    return float(_ripple_w_norm_k(p, st, 2.0))


#: a kernel's Python `w_norm` -> its compiled twin (empty without numba)
COMPILED: dict[Callable[[Arr, Arr], float], Callable[[Arr, Arr], float]] = (
    {nnasmc_ripple._w_norm: ripple_w_norm} if HAVE_NUMBA else {})
#: a kernel's Python `w_norm` -> the numba dispatcher behind its twin (for a look at numba's cache)
KERNELS: dict[Callable[[Arr, Arr], float], Any] = {nnasmc_ripple._w_norm: _ripple_w_norm_k} if HAVE_NUMBA else {}
