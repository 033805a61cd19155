"""Numpy versions of the few scalar operations whose numpy form is not bit-identical to Python's.

The batched simulator promises that member j equals the single-run simulation to 1e-9 in every
metric. We get there by doing the same IEEE operations in the same order, so members are in fact
bit-identical on this platform. Numpy's sqrt is IEEE's; its sin, cos, exp, expm1, log and arctan2 are
libm's on x86-64 without AVX-512, and differ from it with AVX-512, so the exact paths call libm.py's
(libm's bits on every machine; tests/test_batch_pymath.py). Two more functions differ:

- `math.hypot` is CPython's own correctly rounded `vector_norm` (Modules/mathmodule.c), not libm's
  hypot; `np.hypot` differs in ~0.5 % of cases by one ulp. `py_hypot` is the same algorithm: scaled
  squares as exact double-length products (Dekker's split gives the exact product error that
  CPython obtains with fma), a compensated sum and one differential correction.
- `math.tanh` is glibc's (fdlibm's s_tanh.c, built on expm1); numpy has its own tanh. `py_tanh`
  is fdlibm's formula on libm's expm1.

The sliding-mode `sgn` and the clamps are written out as Python's comparisons are, including the
sign of zero.
"""

from __future__ import annotations

import numpy as np

import mwov_hil.libm as libm

_SPLIT = 134217729.0  # Veltkamp constant 2**27 + 1


def _two_square(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x*x rounded, and its exact rounding error (Dekker's product; equal to fma(x, x, -x*x))."""
    z = x * x
    t = x * _SPLIT
    hi = t - (t - x)
    lo = x - hi
    return z, ((hi * hi - z) + 2.0 * hi * lo) + lo * lo


def py_hypot(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray:
    """Elementwise `math.hypot(a, b)` of CPython >= 3.10, bit for bit, for finite a and b."""
    a = np.abs(np.asarray(a, dtype=float))
    b = np.abs(np.asarray(b, dtype=float))
    mx = np.maximum(a, b)
    with np.errstate(all="ignore"):
        _, e = np.frexp(mx)
        scale = np.ldexp(1.0, -e)
        csum = np.ones_like(mx)
        f1 = np.zeros_like(mx)
        f2 = np.zeros_like(mx)
        for v in (a, b):
            hi, lo = _two_square(v * scale)
            s = csum + hi
            f2 = f2 + ((csum - s) + hi)  # dl_fast_sum's low part
            csum = s
            f1 = f1 + lo
        h = np.sqrt(csum - 1.0 + (f1 + f2))
        hi, lo = _two_square(h)
        s = csum - hi
        f2 = f2 + ((csum - s) - hi)
        csum = s
        f1 = f1 - lo
        x = csum - 1.0 + (f1 + f2)
        h = h + x / (2.0 * h)
        out = h / scale
    # max == 0 returns 0; an infinity returns inf (CPython's order: inf before nan)
    out = np.where(mx == 0.0, 0.0, out)
    return np.where(np.isinf(mx), np.inf, out)


def py_tanh(x: np.ndarray) -> np.ndarray:
    """Elementwise `math.tanh` (glibc/fdlibm s_tanh.c), bit for bit."""
    x = np.asarray(x, dtype=float)
    ax = np.abs(x)
    with np.errstate(all="ignore"):
        t = libm.expm1(np.where(ax >= 1.0, 2.0 * ax, -2.0 * ax))
        z = np.where(ax >= 1.0, 1.0 - 2.0 / (t + 2.0), -t / (t + 2.0))
        z = np.where(ax >= 22.0, 1.0 - 1e-300, z)
        z = np.where(x < 0, -z, z)
        z = np.where(ax < 2.0**-55, x * (1.0 + x), z)  # also returns +-0 and nan unchanged
    return np.where(np.isnan(x), x, z)


def py_sgn(s: np.ndarray) -> np.ndarray:
    """1.0 if s > 0 else (-1.0 if s < 0 else 0.0), eq (11)."""
    return np.where(s > 0, 1.0, np.where(s < 0, -1.0, 0.0))


def py_clamp(v: np.ndarray, lo: np.ndarray | float, hi: np.ndarray | float) -> np.ndarray:
    """hi if v > hi else (lo if v < lo else v): the clamps of the scalar code (nan passes through)."""
    return np.where(v > hi, hi, np.where(v < lo, lo, v))


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """model.kinematics.wrap_angle: atan2(sin a, cos a), to (-pi, pi]."""
    return libm.arctan2(libm.sin(a), libm.cos(a))
