"""The arithmetic of `--math fast`: the same quantities as the exact kernels by cheaper algebra.

Nothing here is an approximation beyond rounding (each helper is within a few ulp of the libm call
it replaces), but the roundings differ from the scalar code's, so `--math fast` is held to a stated
tolerance (every sweep metric within 1e-6 relative of `--math exact`; tests/test_sweep_fast.py)
instead of bit for bit:

- rotation recurrences: sin/cos of the plant's heading in every RK4 stage, which moves by a small
  angle d per use, come from the last sin/cos by one rotation, cos(a + d) = cos a cos d - sin a sin d,
  with cos d and sin d from their Taylor series (exact to rounding for |d| <= 0.1; larger steps call
  libm), re-seeded from libm every RESYNC uses. The heading moves only the true pose, which no
  sensor reads;
- the angle wrap atan2(sin a, cos a) is a itself for |a| < pi (no call), in the metrics;
- what stays libm: everything whose rounding the loop integrates upstream of a quantiser. The
  control stack (odometry, reference, outer loop): the wheel reference integrates its output and
  the NN's weights integrate the sliding variable, so an ulp there grew to 2.4e-10 Nm in the
  torques after 3 s and, in 1 of 1,000 runs, moved a torque across the wire's half-LSB. The
  disturbance: the plant integrates it into the wheel states the encoders quantise (a speed
  reading of one 30 s run in 1,000 rounded the other way). Kept exact, the readings are exact's
  bits and the torques stay within about 1e-13 Nm of exact's for the whole run;
- exp without libm (fexp_into): Cody-Waite reduction by ln 2, a degree-13 polynomial in Estrin's
  scheme, 2^k from a table. Plain arithmetic over an array of arguments with no call, so the
  wheels' exponentials overlap in the pipeline (and LLVM may vectorise the loop) where libm's exp
  is one call per value.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mwov_hil.control.batch.jit import HAVE_NUMBA, jit

#: uses of a recurrence between two re-seeds from libm
RESYNC = 256
#: the largest step a rotation recurrence takes from its Taylor series
ROT_MAX = 0.1

_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01  # fdlibm's split of ln 2: k * _LN2_HI is exact for |k| < 2^20
_LN2_LO = 1.90821492927058770002e-10
_EXP_LO, _EXP_HI = -708.0, 709.0  # 2^k stays a normal number (k in [-1022, 1023])


#: Taylor coefficients as constants: a division per term (x / 6.0, x / 20.0, ...) is an ~14-cycle
#: instruction on the polynomial's critical path, and without fastmath LLVM may not turn x / 6.0 into
#: x * (1 / 6.0) (1 / 6 is not a binary fraction). Horner on these is a multiply and an add per term.
_S1, _S2, _S3, _S4, _S5, _S6, _S7 = ((-1.0) ** k / math.factorial(2 * k + 1) for k in range(1, 8))  # sin: 1/3! ..
_K1, _K2, _K3, _K4, _K5, _K6, _K7, _K8 = ((-1.0) ** k / math.factorial(2 * k) for k in range(1, 9))  # cos: 1/2! ..


@jit
def rot(c: float, s: float, d: float) -> tuple[float, float]:
    """(cos(a + d), sin(a + d)) from c = cos a, s = sin a, for |d| <= ROT_MAX (Taylor to d^9 / d^10:
    the next terms are below 3e-17 relative there)."""
    d2 = d * d
    sd = d + d * d2 * (_S1 + d2 * (_S2 + d2 * (_S3 + d2 * _S4)))
    cm = -d2 * (_K1 + d2 * (_K2 + d2 * (_K3 + d2 * (_K4 + d2 * _K5))))  # 1 - cos d
    return c - (c * cm + s * sd), s - (s * cm - c * sd)


@jit
def rot_at(a: float, c: float, s: float, d: float) -> tuple[float, float]:
    """(cos(a + d), sin(a + d)): rot() for a small step, libm otherwise."""
    if abs(d) <= ROT_MAX:
        return rot(c, s, d)
    return math.cos(a + d), math.sin(a + d)


@jit
def wrap(a: float) -> float:
    """atan2(sin a, cos a): the angle in (-pi, pi]; a itself when it already is."""
    if -math.pi < a < math.pi:
        return a
    return math.atan2(math.sin(a), math.cos(a))


if HAVE_NUMBA:  # pragma: no cover - depends on the environment
    from llvmlite import ir
    from numba import types
    from numba.extending import intrinsic

    @intrinsic
    def _pow2_bits(typingctx: Any, k: Any) -> Any:
        """2^k for an int64 k in [-1022, 1023], built in a register: the bits (k + 1023) << 52."""
        sig = types.float64(types.int64)

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            i64 = ir.IntType(64)
            bits = builder.shl(builder.add(args[0], ir.Constant(i64, 1023)), ir.Constant(i64, 52))
            return builder.bitcast(bits, ir.DoubleType())

        return sig, codegen

    _pow2_call: Any = _pow2_bits

    @jit
    def pow2(k: int) -> float:
        return _pow2_call(k)

else:  # pragma: no cover

    def pow2(k: int) -> float:
        return math.ldexp(1.0, int(k))


#: 1 / n! for n = 0..13, the Taylor coefficients of exp
_C0, _C1, _C2, _C3, _C4, _C5, _C6, _C7, _C8, _C9, _C10, _C11, _C12, _C13 = (1.0 / math.factorial(n) for n in range(14))


@jit
def fexp_into(x: np.ndarray, n: int, out: np.ndarray) -> None:
    """out[i] = exp(x[i]) for i < n, within 2 ulp of libm (0 below -745.2, inf above 709.78, nan
    for nan). x and out must not overlap."""
    for i in range(n):  # no call and no branch: a loop LLVM can vectorise
        v = x[i]
        vc = _EXP_LO if v < _EXP_LO else (_EXP_HI if v > _EXP_HI else v)
        kf = np.rint(vc * _LOG2E)
        r = (vc - kf * _LN2_HI) - kf * _LN2_LO
        # exp(r), |r| <= 0.347: Taylor to r^13 (the r^14 term is below 1.3e-17 relative), in
        # Estrin's scheme: short dependency chains, so the wheels' values overlap in the pipeline
        r2 = r * r
        r4 = r2 * r2
        r8 = r4 * r4
        lo = ((_C0 + r * _C1) + r2 * (_C2 + r * _C3)) + r4 * ((_C4 + r * _C5) + r2 * (_C6 + r * _C7))
        hi = ((_C8 + r * _C9) + r2 * (_C10 + r * _C11)) + r4 * (_C12 + r * _C13)
        out[i] = (lo + r8 * hi) * pow2(np.int64(kf))
    for i in range(n):  # the rare ends, out of the vector loop's way
        v = x[i]
        if not (_EXP_LO <= v <= _EXP_HI):  # exp(-inf) = 0, exp(+inf) = inf, subnormal results, nan
            out[i] = v if v != v else (0.0 if v < -745.2 else math.exp(v))


@jit
def ftanh_into(x: np.ndarray, n: int, out: np.ndarray, e: np.ndarray) -> None:
    """out[i] = tanh(x[i]) = 1 - 2 / (exp(2 x) + 1), through fexp_into: within 4.5e-16 absolute
    (not relative: near 0 the result is x to an ulp of 1, which is what the RBF inputs need).
    e: n floats of scratch."""
    for i in range(n):
        e[i] = 2.0 * x[i]
    fexp_into(e, n, out)
    for i in range(n):
        out[i] = 1.0 - 2.0 / (out[i] + 1.0)


@jit
def sincos_turn(u: float) -> tuple[float, float]:
    """(cos 2 pi u, sin 2 pi u) for u in [0, 1), the Box-Muller angle of random.gauss: reduced by
    quarter turns exactly (u - n/4), then Taylor to r^16 on |r| <= pi/4 (next terms below 5e-17)."""
    n = np.rint(4.0 * u)
    r = (u - 0.25 * n) * (2.0 * math.pi)
    r2 = r * r
    r4 = r2 * r2  # Estrin's scheme: two short chains instead of one long one
    s = r + r * r2 * ((_S1 + r2 * _S2) + r4 * ((_S3 + r2 * _S4) + r4 * ((_S5 + r2 * _S6) + r4 * _S7)))
    c = 1.0 + r2 * ((_K1 + r2 * _K2) + r4 * ((_K3 + r2 * _K4) + r4 * ((_K5 + r2 * _K6) + r4 * (_K7 + r2 * _K8))))
    # the quarter turn q = n mod 4 picks (c, s), (-s, c), (-c, -s) or (s, -c): by selects and an exact
    # sign flip, not branches (q is random: a branch on it mispredicts one time in two or more)
    q = int(n) & 3
    odd = (q & 1) == 1
    cs = s if odd else c
    sn = c if odd else s
    return cs * (-1.0 if q == 1 or q == 2 else 1.0), sn * (-1.0 if q >= 2 else 1.0)
