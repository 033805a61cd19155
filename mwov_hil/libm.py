"""Elementwise exp, expm1, log, sin, cos and arctan2 with libm's bits: Python's `math` and the compiled kernels'.

The exact paths (the scalar controllers' numpy parts, the numpy batch engine) must give the numbers of the
compiled kernels and of Python's `math`, which call the C library's libm. NumPy 2 has SIMD implementations of
its own for some of these, chosen at import by the CPU: on a CPU with AVX-512 its float64 exp differs from
libm's in the last bit for about 5 % of arguments (log, expm1 and arctan2 too; measured on an AMD EPYC with
AVX-512, numpy 2.4). On x86-64 without AVX-512 they are libm's. So each function here is numpy's own ufunc
where a probe at first use finds it equal to `math`'s on this machine (no cost), and otherwise a loop over
libm: compiled by numba where it is installed (the kernels' own calls; numba imported at the first such need),
else `math`'s function per element.
"""

from __future__ import annotations

import contextlib
import math
import os
from typing import Any, Callable, Iterator

import numpy as np

Arr = np.ndarray

# each a plain loop over libm, compiled by numba on first need (fastmath off: no vectorised substitute, the same
# call as math's); numba is imported then, not with this module, so a command that never needs a loop (a sweep on
# the compiled engines, whose kernels call libm themselves) does not pay its import here
def _exp_k(x: Arr, out: Arr) -> None:  # pragma: no cover - compiled
    for i in range(x.size):
        out[i] = math.exp(x[i])


def _expm1_k(x: Arr, out: Arr) -> None:  # pragma: no cover - compiled
    for i in range(x.size):
        out[i] = math.expm1(x[i])


def _log_k(x: Arr, out: Arr) -> None:  # pragma: no cover - compiled
    for i in range(x.size):
        out[i] = math.log(x[i]) if x[i] > 0.0 else (-math.inf if x[i] == 0.0 else math.nan)


def _sin_k(x: Arr, out: Arr) -> None:  # pragma: no cover - compiled
    for i in range(x.size):
        out[i] = math.sin(x[i])


def _cos_k(x: Arr, out: Arr) -> None:  # pragma: no cover - compiled
    for i in range(x.size):
        out[i] = math.cos(x[i])


def _atan2_k(y: Arr, x: Arr, out: Arr) -> None:  # pragma: no cover - compiled
    for i in range(x.size):
        out[i] = math.atan2(y[i], x[i])


_PLAIN: dict[str, Callable[..., None]] = {"exp": _exp_k, "expm1": _expm1_k, "log": _log_k, "sin": _sin_k,
                                          "cos": _cos_k, "arctan2": _atan2_k}

#: name -> numba dispatcher of its loop ({} without numba); None until first needed (loops())
_LOOPS: dict[str, Any] | None = None


def loops() -> dict[str, Any]:
    """The compiled loops by name, made at first call (numba imported then); {} where numba is not installed or
    MWOV_HIL_NO_NUMBA is set (as control/batch/jit.py). Each compiles or loads from numba's cache at its first call."""
    global _LOOPS
    if _LOOPS is None:
        try:
            if os.environ.get("MWOV_HIL_NO_NUMBA"):
                raise ImportError("disabled by MWOV_HIL_NO_NUMBA")
            import numba
        except ImportError:  # pragma: no cover - depends on the environment
            _LOOPS = {}
        else:
            _LOOPS = {name: numba.njit(cache=True)(fn) for name, fn in _PLAIN.items()}
    return _LOOPS


#: > 0 inside defer_loops()
_DEFER = 0


@contextlib.contextmanager
def defer_loops() -> Iterator[None]:
    """Within the block, a function whose compiled loop is not loaded yet takes math's function element by element
    (the same bits) instead of importing numba and loading the loop. For code that builds what it will not evaluate
    at speed here: a sweep file's check and the compiled engines build the scalar controller stacks, whose RBF
    layer readies libm's exp when built (control/rbf.py), only for their parameters; that load (numba's import and
    the loop's, ~0.8 s of a command's start) is then paid by whatever evaluates them, at its first call.
    Process-wide (not per thread): it only chooses which of two implementations with the same bits runs."""
    global _DEFER
    _DEFER += 1
    try:
        yield
    finally:
        _DEFER -= 1


def _math_log(v: float) -> float:
    """math.log, with numpy's answers where math raises (0 -> -inf, < 0 -> nan), as the compiled loop gives."""
    return math.log(v) if v > 0.0 else (-math.inf if v == 0.0 else math.nan)


_MATH: dict[str, Callable[..., float]] = {"exp": math.exp, "expm1": math.expm1, "log": _math_log, "sin": math.sin,
                                          "cos": math.cos, "arctan2": math.atan2}
_NUMPY: dict[str, Any] = {"exp": np.exp, "expm1": np.expm1, "log": np.log, "sin": np.sin, "cos": np.cos,
                          "arctan2": np.arctan2}


def _probe(name: str) -> tuple[Arr, ...]:
    """Arguments where a SIMD implementation and libm's would part: wide ranges, tiny and near-unit values."""
    rng = np.random.default_rng(20261224)
    x = np.concatenate([rng.uniform(-40.0, 40.0, 2000), rng.normal(0.0, 1e-3, 1000), rng.uniform(-1.5, 1.5, 1000)])
    if name == "log":
        return (np.abs(x) + 1e-9,)
    if name == "arctan2":
        return (rng.uniform(-2.0, 2.0, x.size), x)
    return (x,)


#: name -> is numpy's ufunc libm's here (decided once, at first use)
_NUMPY_IS_LIBM: dict[str, bool] = {}


def numpy_is_libm(name: str) -> bool:
    """Does numpy's float64 `name` give libm's bits on this machine (the probe of this module's docstring)?"""
    if name not in _NUMPY_IS_LIBM:
        args = _probe(name)
        want = np.array([_MATH[name](*v) for v in zip(*(a.tolist() for a in args))])
        with np.errstate(all="ignore"):
            _NUMPY_IS_LIBM[name] = bool(np.array_equal(_NUMPY[name](*args), want))
    return _NUMPY_IS_LIBM[name]


def _apply(name: str, args: tuple[Any, ...], out: Arr | None) -> Arr:
    if numpy_is_libm(name):
        return _NUMPY[name](*args) if out is None else _NUMPY[name](*args, out=out)
    arrs = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in args))
    flat = [np.ascontiguousarray(a).reshape(-1) for a in arrs]
    shape = arrs[0].shape
    direct = out is not None and out.shape == shape and out.dtype == np.float64 and out.flags.c_contiguous
    res = out.reshape(-1) if direct else np.empty(flat[0].size)  # type: ignore[union-attr]
    made = _LOOPS if _LOOPS is not None else ({} if _DEFER else loops())
    loop = made.get(name)
    if loop is not None and _DEFER and not loop.signatures:  # (not compiled or loaded yet: not in defer_loops)
        loop = None
    if loop is not None:
        loop(*flat, res)
    else:  # (no numba, or deferred: math's own function, element by element)
        res[:] = [_MATH[name](*v) for v in zip(*(a.tolist() for a in flat))]
    if direct:
        return out  # type: ignore[return-value]
    if out is not None:
        out[...] = res.reshape(shape)
        return out
    return res.reshape(shape)


def exp(x: Arr, out: Arr | None = None) -> Arr:
    """Elementwise libm exp (math.exp)."""
    return _apply("exp", (x,), out)


def expm1(x: Arr, out: Arr | None = None) -> Arr:
    """Elementwise libm expm1 (math.expm1)."""
    return _apply("expm1", (x,), out)


def log(x: Arr, out: Arr | None = None) -> Arr:
    """Elementwise libm log (math.log; 0 -> -inf and < 0 -> nan, as numpy's)."""
    return _apply("log", (x,), out)


def sin(x: Arr, out: Arr | None = None) -> Arr:
    """Elementwise libm sin (math.sin)."""
    return _apply("sin", (x,), out)


def cos(x: Arr, out: Arr | None = None) -> Arr:
    """Elementwise libm cos (math.cos)."""
    return _apply("cos", (x,), out)


def arctan2(y: Arr, x: Arr, out: Arr | None = None) -> Arr:
    """Elementwise libm atan2 (math.atan2)."""
    return _apply("arctan2", (y, x), out)


def warm() -> None:
    """Decide (and, where libm's loop is needed, compile or load) every function now: not in a 1 ms cycle."""
    one = np.ones(1)
    for name in _NUMPY:
        _apply(name, (one,) * (2 if name == "arctan2" else 1), None)
