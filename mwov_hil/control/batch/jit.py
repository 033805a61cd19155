"""Compiled per-member kernels (numba), optional: the batched simulator's fast path.

`jit` is numba's `njit(cache=True)` when numba is installed and the identity otherwise, so kernel
modules import (and their functions run, slowly, as plain Python) without it. Kernels use only
`math` and float64 arrays; numba calls the same libm as CPython's `math` and does not fuse a*b+c
into an fma unless asked (fastmath is off), so a kernel written in the scalar class's order gives
its results bit for bit (tests/test_batch_equivalence.py checks it).

`error_model="numpy"`: a division by zero gives inf/nan instead of raising, as numpy does; the
runs where that can happen have diverged by then.

A controller's kernel (see Kernel) works on one member: `p` its parameters, `s` its state (both
flat float64 arrays made by `pack`), 4-vectors in, torques out.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

#: this module's source as imported (part of the compiled engines' identity)
JIT_DIGEST = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()

#: a * b + c with one rounding: compiled (llvm.fma) with numba, exact rational arithmetic without
fma: Callable[[float, float, float], float]

try:  # pragma: no cover - depends on the environment
    if os.environ.get("MWOV_HIL_NO_NUMBA"):
        raise ImportError("disabled by MWOV_HIL_NO_NUMBA")
    import numba

    HAVE_NUMBA = True
    NUMBA_VERSION = numba.__version__

    from numba.core import caching as _caching

    _save_overload = _caching.Cache.save_overload

    def _save_overload_or_not(self: Any, sig: Any, data: Any) -> None:
        """numba's cache write, where a full or read-only disk (ENOSPC, EFBIG, EROFS) costs only the
        cache: the kernel was compiled and added before the save, and runs uncached. Unpatched, the
        first `sim` after an install on a full disk died of it with an internal error."""
        try:
            _save_overload(self, sig, data)
        except OSError:
            pass

    _cache_cls: Any = _caching.Cache  # (typed as Any: numba's class does not declare the method assignable)
    _cache_cls.save_overload = _save_overload_or_not

    def jit(fn: Callable) -> Callable:
        # inline="always": every kernel helper is inlined into its caller at numba's IR level. A call
        # to a compiled function with array arguments costs an atomic incref/decref per array
        # (numba's NRT), which is most of a small helper's cost (MT19937's genrand: 15.4 ns called,
        # 4.9 ns inlined); the engines' per member-step CPU fell 18-22 %. Inlining keeps every
        # operation and its order, so the results are the same bits (tests/test_batch_equivalence.py).
        return numba.njit(cache=True, error_model="numpy", inline="always")(fn)

    from numba import types
    from numba.extending import intrinsic

    @intrinsic
    def _fma(typingctx: Any, a: Any, b: Any, c: Any) -> Any:
        sig = types.float64(types.float64, types.float64, types.float64)

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            return builder.fma(args[0], args[1], args[2])

        return sig, codegen

    _fma_call: Any = _fma  # the intrinsic takes (a, b, c) when called from compiled code

    @numba.njit(cache=True)
    def _fma_compiled(a: float, b: float, c: float) -> float:
        """a * b + c with one rounding (llvm.fma)."""
        return _fma_call(a, b, c)

    fma = _fma_compiled

except ImportError:  # pragma: no cover
    HAVE_NUMBA = False
    NUMBA_VERSION = ""

    def jit(fn: Callable) -> Callable:
        return fn

    def _fma_python(a: float, b: float, c: float) -> float:
        """a * b + c with one rounding (exact rational arithmetic, rounded once)."""
        return float(Fraction(a) * Fraction(b) + Fraction(c))

    fma = _fma_python


def cache_dir() -> Path:
    """Where the generated engines live: $MWOV_HIL_KERNEL_DIR, else $XDG_CACHE_HOME/mwov-hil/kernels
    (~/.cache by default)."""
    d = os.environ.get("MWOV_HIL_KERNEL_DIR")
    if d:
        return Path(d)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "mwov-hil" / "kernels"


def load_generated(name: str, text: str) -> Any:
    """Import generated source `text` as module `name` from the kernel cache (written once, atomically:
    concurrent processes write the same text), so numba's on-disk cache can find it again by name.
    :raises OSError: no writable cache directory."""
    import importlib.util
    import sys

    d = cache_dir()
    path = d / f"{name}.py"
    d.mkdir(parents=True, exist_ok=True)
    if not path.exists():
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # numba's cache records the module by name and imports it on load
    spec.loader.exec_module(mod)
    return mod


def code_bytes(fn: Callable) -> bytes:
    """`fn`'s compiled code, without the path of the file it came from (marshal keeps co_filename, in nested
    code objects too): two checkouts of the same code name their generated kernels alike, so one compile
    serves both and the kernel cache does not grow by a set of kernels per checkout."""
    import marshal
    import types

    def strip(c: types.CodeType) -> types.CodeType:
        consts = tuple(strip(k) if isinstance(k, types.CodeType) else k for k in c.co_consts)
        return c.replace(co_filename="", co_consts=consts)

    return marshal.dumps(strip(getattr(fn, "py_func", fn).__code__))


class KernelUnavailable(ValueError):
    """A kernel cannot reproduce the scalar arithmetic here (the batch then runs on numpy)."""


def _fma_exact(a: float, b: float, c: float) -> float:
    return float(Fraction(a) * Fraction(b) + Fraction(c))


def product_mode(x: np.ndarray, k: np.ndarray, out: np.ndarray) -> float:
    """How numpy's kernel computed out = x @ k (the scalar controllers' matmul/vecdot, which
    may be BLAS): 0.0 = left-to-right sums of rounded products from 0.0, 1.0 = a chain of fused
    multiply-adds from 0.0. Raises KernelUnavailable when neither reproduces every element."""
    plain = fused = True
    for i in range(x.shape[0]):
        for j in range(k.shape[1]):
            a = b = 0.0
            for r in range(x.shape[1]):
                a = a + x[i, r] * k[r, j]
                b = _fma_exact(x[i, r], k[r, j], b)
            plain &= a == out[i, j]
            fused &= b == out[i, j]
    if plain:
        return 0.0
    if fused:
        return 1.0
    raise KernelUnavailable("numpy's matrix product here is neither plain nor fused left-to-right sums")


_PROBES: dict[Any, float] = {}


def matmul_mode(k: np.ndarray, rows: int) -> float:
    """probe_matmul, remembered per matrix."""
    key = ("mm", k.shape, k.tobytes(), rows)
    if key not in _PROBES:
        _PROBES[key] = probe_matmul(k, rows)
    return _PROBES[key]


def vecdot_mode(n: int) -> float:
    """probe_vecdot, remembered per length."""
    key = ("vd", n)
    if key not in _PROBES:
        _PROBES[key] = probe_vecdot(n)
    return _PROBES[key]


def probe_matmul(k: np.ndarray, rows: int, trials: int = 8) -> float:
    """product_mode of `np.matmul((rows, n), k)` as the scalar RBF layer calls it, on random rows."""
    rng = np.random.default_rng(20261216)
    modes = set()
    for _ in range(trials):
        x = rng.normal(size=(rows, k.shape[0])) * 3.0
        out = np.empty((rows, k.shape[1]))
        np.matmul(x, k, out=out)
        modes.add(product_mode(x, k, out))
    if len(modes) != 1:
        raise KernelUnavailable("numpy's matrix product mixes summation orders")
    return modes.pop()


def probe_vecdot(n: int, trials: int = 8) -> float:
    """product_mode of `np.vecdot((4, n), (4, n))` (W^T h per wheel) on random rows."""
    rng = np.random.default_rng(20261217)
    modes = set()
    for _ in range(trials):
        a, b = rng.normal(size=(4, n)), rng.normal(size=(4, n))
        out = np.vecdot(a, b)
        m = {product_mode(a[i:i + 1], b[i:i + 1].T, out[i:i + 1, None]) for i in range(4)}
        modes |= m
    if len(modes) != 1:
        raise KernelUnavailable("numpy's vecdot mixes summation orders")
    return modes.pop()


def probe_matvec(rows: int, n: int, trials: int = 8) -> float:
    """product_mode of `np.matmul((rows, n), (n,))` (the joint NN layout's W h)."""
    rng = np.random.default_rng(20261218)
    modes = set()
    for _ in range(trials):
        a, v = rng.normal(size=(rows, n)), rng.normal(size=n)
        out = np.matmul(a, v)
        modes.add(product_mode(a, v[:, None], out[:, None]))
    if len(modes) != 1:
        raise KernelUnavailable("numpy's matrix-vector product mixes summation orders")
    return modes.pop()


SCRATCH = 128  # floats of scratch per member (the fast kernels use the upper half)


@dataclass(frozen=True)
class Kernel:
    """The compiled form of one controller kind.

    pack(members) -> (P, S0): per-member parameters (N, np) and initial state (N, ns), float64.
    step(p, s, q, qdot, q_d, qd_dot, qd_ddot, u, sf, tmp) -> nn_active: one control period of one
        member; writes the torques (before the limit) into u[0:4] and s / f_hat into sf[0:4] /
        sf[4:8]; returns the scalar class's `nn_active` (False without a network). `tmp` is
        SCRATCH floats of scratch space (no allocation in the 1 kHz loop).
    reset(p, s): what the scalar `reset()` does (the stack calls it after a non-finite output).
    w_norm(p, s) -> float: optional, plain Python: the scalar `w_norm` property from a state row
        (for the single run's log only; None means 0.0, a controller without a network).
    step_fast, pack_fast: optional, for `--math fast` (fastmath.py): step's signature and meaning,
        the same quantities by cheaper algebra, within rounding instead of bit for bit, on the
        parameters pack_fast makes (pack's, and what step_fast adds after them); None: step, pack.
    """

    pack: Callable[[Sequence[Any]], tuple[np.ndarray, np.ndarray]]
    step: Callable[..., bool]
    reset: Callable[[np.ndarray, np.ndarray], None]
    w_norm: Callable[[np.ndarray, np.ndarray], float] | None = None
    step_fast: Callable[..., bool] | None = None
    pack_fast: Callable[[Sequence[Any]], tuple[np.ndarray, np.ndarray]] | None = None


def rows(members: Sequence[Any], fn: Callable[[Any], list[float]]) -> np.ndarray:
    """Stack fn(member) (a flat list of floats) into an (N, k) float64 array."""
    return np.ascontiguousarray(np.array([fn(m) for m in members], dtype=np.float64))


@jit
def zero_state(p: np.ndarray, st: np.ndarray) -> None:
    """Kernel.reset for controllers whose scalar reset() zeroes every state (the state row starts at 0)."""
    for i in range(st.shape[0]):
        st[i] = 0.0


@jit
def matvec4(m: np.ndarray, o: int, a: np.ndarray, out: np.ndarray) -> None:
    """out = M a with M the 16 floats p[o:o+16] row-major, in control.base.matvec4's order."""
    for i in range(4):
        r = o + 4 * i
        out[i] = m[r] * a[0] + m[r + 1] * a[1] + m[r + 2] * a[2] + m[r + 3] * a[3]


@jit
def two_square(x: float) -> tuple[float, float]:
    """x*x and its exact rounding error (Dekker), as fma(x, x, -x*x)."""
    z = x * x
    t = x * 134217729.0
    hi = t - (t - x)
    lo = x - hi
    return z, ((hi * hi - z) + 2.0 * hi * lo) + lo * lo


@jit
def py_hypot(a: float, b: float) -> float:
    """CPython's math.hypot(a, b) (vector_norm), bit for bit, for finite a, b (pymath.py)."""
    a = abs(a)
    b = abs(b)
    mx = a if a > b else b
    if math.isinf(mx):
        return mx
    if mx == 0.0:
        return 0.0
    e = math.frexp(mx)[1]
    scale = math.ldexp(1.0, -e)
    csum, f1, f2 = 1.0, 0.0, 0.0
    hi, lo = two_square(a * scale)
    s = csum + hi
    f2 += (csum - s) + hi
    csum = s
    f1 += lo
    hi, lo = two_square(b * scale)
    s = csum + hi
    f2 += (csum - s) + hi
    csum = s
    f1 += lo
    h = math.sqrt(csum - 1.0 + (f1 + f2))
    hi, lo = two_square(h)
    s = csum - hi
    f2 += (csum - s) - hi
    csum = s
    f1 -= lo
    x = csum - 1.0 + (f1 + f2)
    h += x / (2.0 * h)
    return h / scale
