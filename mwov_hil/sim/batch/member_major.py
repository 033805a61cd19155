"""`--math fast` for robust NNASMC, member-major: a chunk's members in the vector lanes.

compiled.run_members runs one member after another; each member-step is a few hundred scalar
operations in latency-bound chains (the controller's exp/tanh, RK4, the metrics), so the cores'
4-wide FMA units sit mostly idle. Here every per-member quantity is a row of M values (M = the
chunk's members), and one control period is a sequence of loops over the members whose bodies have
no call and no data-dependent branch (selects instead), so LLVM turns each into AVX2 code that
advances four members per instruction. Per member the arithmetic is the fast engine's own, operation
for operation (the vector lanes do not reassociate anything), so the result equals
`compiled.run_members(..., FAST=True)` with robust NNASMC's step_fast bit for bit (tests/test_sweep_mm.py),
and inherits its stated tolerance against `--math exact`.

What stays scalar, member by member, in loops of its own (what must stay libm, control/batch/fastmath.py):
- the control stack (odometry, reference, outer PID, wheel reference): libm's sin/cos/atan2 and CPython's
  hypot, which the loop integrates upstream of the quantisers;
- the disturbance's sin(w t + phase), which the plant integrates into the wheel states the encoders read;
- the sensor noise's Mersenne Twister and the log of Box-Muller: each member's own stream, drawn in blocks
  of NOISE_BLOCK periods ahead (the same draws in the same order as random.gauss, so the same numbers);
- rare fix-ups: a rotation step beyond ROT_MAX, an angle wrap beyond pi, a torque guard's reset.

Supported (supports()): robust NNASMC's factorised RBF layer, no wheel friction (its tanh/sin would need
vector forms next to the plant integration), delays 0..3. Anything else runs the one-member fast engine.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import inspect
import math
import sys
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from mwov_hil.control.batch import fastmath as _fastmath
from mwov_hil.control.batch.fastmath import ROT_MAX, RESYNC, _C0, _C1, _C2, _C3, _C4, _C5, _C6, _C7, _C8, _C9
from mwov_hil.control.batch.fastmath import _C10, _C11, _C12, _C13, _EXP_HI, _EXP_LO, _LN2_HI, _LN2_LO, _LOG2E
from mwov_hil.control.batch.fastmath import _K1, _K2, _K3, _K4, _K5, _S1, _S2, _S3, _S4, pow2, sincos_turn
from mwov_hil.control.batch.jit import HAVE_NUMBA, JIT_DIGEST, NUMBA_VERSION, cache_dir, fma, jit, load_generated
from mwov_hil.control.batch.jit import py_hypot
from mwov_hil.sim.batch.compiled import (
    ACT_DELAY, ALSB, AMP, ANOISE, COR, D, DELAY, FREQ, PHASE, STEP_AT, STEP_NM, UADD, UEND, UFG, UMG, USCALE, USTART,
    FR_ON, GLIM, IMAX, INVR, IZONE, KD, KI, KP, LIM, LW, M,
    MINV, NOUT, O_DIV, O_FAULTS, O_LAST_T, O_LATE, O_MP, O_MPOS, O_MPOSA, O_MX, O_MY, O_NN, O_ROWS, O_SC, O_SP,
    O_SPA, O_ST, O_SW, O_SX, O_SXA, O_SY, O_SYA, ODO_K, ODO_R4, ODT, PHI0, R4, R4K, RKIND, RP, RTAB, SLSB,
    SNOISE, SR_HI, SR_LO, SR_ON, ST_R4, ST_R4K, STEPS, TLSB, TR_HI, TR_LO, TR_ON, UKIND, VMAX, WMAX, X0, Y0, _ref,
)

#: the RBF layer's shape: PW units (G0 x G1 Gaussians and the bias), constants of each generated engine (engine())
PW, G0, G1 = 10, 3, 3
#: the controllers this engine runs (a chunk of any other runs compiled.run_members, one member at a time)
CONTROLLERS = ("nnasmc-robust",)
#: runs per engine call: a chunk of more runs goes in equal blocks of at most this many. A block's state is
#: ~450 rows of its runs (~450 KiB at 128): per member-step, 32-128 runs cost about the same, 256 ~30 % more, 512
#: ~80 % more (the rows no longer stay in the core's caches between the period's loops)
MAX_LANES = 128
#: control periods of sensor noise drawn ahead per block (8 values a member-period: 64 KiB at 128 members)
NOISE_BLOCK = 8

# rows of the plant state (double-buffered: a substep reads one, writes the other)
_Q, _W, _X, _Y, _PHI, _PC, _PS = 0, 4, 8, 9, 10, 11, 12
_NPL = 13
# rows of the stack's state
_OX, _OY, _OPHI, _QPREV, _INTEG, _QD, _WD, _AD, _WDOLD = 0, 1, 2, 3, 7, 10, 14, 18, 22
_NSTK = 26
# rows of the metric sums
(_SX, _SY, _SP, _SXA, _SYA, _SPA, _SW, _ST, _SC, _NN, _MPOS, _MX, _MY, _MP, _MPOSA, _FAULTS,
 _UPREV, _U, _OK, _MEP, _TX, _TY, _TPHI, _ALIVE) = (*range(16), 16, 20, 24, 25, 26, 27, 28, 29)
_NMET = 30


@jit
def fexp1(v: float) -> float:
    """fastmath.fexp_into's vector loop for one value (inlined into the member loops: no call, so
    LLVM vectorises them), for v in [-708, 709] (the callers' arguments are bounded: supports())."""
    vc = _EXP_LO if v < _EXP_LO else (_EXP_HI if v > _EXP_HI else v)
    kf = np.rint(vc * _LOG2E)
    r = (vc - kf * _LN2_HI) - kf * _LN2_LO
    r2 = r * r
    r4 = r2 * r2
    r8 = r4 * r4
    lo = ((_C0 + r * _C1) + r2 * (_C2 + r * _C3)) + r4 * ((_C4 + r * _C5) + r2 * (_C6 + r * _C7))
    hi = ((_C8 + r * _C9) + r2 * (_C10 + r * _C11)) + r4 * (_C12 + r * _C13)
    return (lo + r8 * hi) * pow2(np.int64(kf))


@jit
def ftanh1(x: float) -> float:
    """fastmath.ftanh_into for one value: the same bits for every x (a clamped 2x gives the same 1 - 2 / (e + 1))."""
    return 1.0 - 2.0 / (fexp1(2.0 * x) + 1.0)


@jit
def _fill_words(mt: np.ndarray, n: int, out: np.ndarray) -> None:
    """out[0:n] = the next n words of MT19937 (compiled._genrand's words, in the same order), the
    tempering over runs of the state between refills (a loop LLVM vectorises)."""
    done = 0
    while done < n:
        if mt[624] >= 624:
            for kk in range(227):
                y = (mt[kk] & 0x80000000) | (mt[kk + 1] & 0x7FFFFFFF)
                mt[kk] = mt[kk + 397] ^ (y >> 1) ^ (-(y & 1) & 0x9908B0DF)
            for kk in range(227, 623):
                y = (mt[kk] & 0x80000000) | (mt[kk + 1] & 0x7FFFFFFF)
                mt[kk] = mt[kk - 227] ^ (y >> 1) ^ (-(y & 1) & 0x9908B0DF)
            y = (mt[623] & 0x80000000) | (mt[0] & 0x7FFFFFFF)
            mt[623] = mt[396] ^ (y >> 1) ^ (-(y & 1) & 0x9908B0DF)
            mt[624] = 0
        i0 = mt[624]
        take = min(624 - i0, n - done)
        # unsigned indices: a signed one gets numba's negative-index wrap per element, which LLVM vectorised
        # into a gather and a scatter (12 % of the fast engine's own samples on AVX-512); these are never negative
        for i in range(take):
            y = mt[np.uint64(i0 + i)]
            y ^= y >> 11
            y ^= (y << 7) & 0x9D2C5680
            y ^= (y << 15) & 0xEFC60000
            y ^= y >> 18
            out[np.uint64(done + i)] = y & 0xFFFFFFFF
        mt[624] = i0 + take
        done += take


@jit
def _noise_block(ET: np.ndarray, MT: np.ndarray, GN: np.ndarray, nb: int, Z: np.ndarray, words: np.ndarray,
                 u1: np.ndarray, u2: np.ndarray) -> None:
    """Z[k, slot, m] for the next nb periods: member m's unit normals in random.gauss's order (the 4
    angle readings, then the 4 speed readings, of each period that has them), its cached second value
    first; GN/MT[m, 625] carry the cache to the next block as _gauss does."""
    nm = ET.shape[1]
    for m in range(nm):
        na = 4 if ET[ANOISE, m] > 0 else 0
        ns = 4 if ET[SNOISE, m] > 0 else 0
        need = (na + ns) * nb
        if need == 0:
            continue
        mt = MT[m]
        f = int(mt[625])
        npairs = (need - f + 1) // 2
        _fill_words(mt, 4 * npairs, words)
        for p in range(npairs):  # _random twice: the angle's uniform, then the radius's
            u1[p] = ((words[4 * p] >> 5) * 67108864.0 + (words[4 * p + 1] >> 6)) * (1.0 / 9007199254740992.0)
            u2[p] = ((words[4 * p + 2] >> 5) * 67108864.0 + (words[4 * p + 3] >> 6)) * (1.0 / 9007199254740992.0)
        for p in range(npairs):  # libm's log (as _gauss_fast): the radius
            u2[p] = math.sqrt(-2.0 * math.log(1.0 - u2[p]))
        for p in range(npairs):  # the angle's cosine and sine by fastmath.sincos_turn (as _gauss_fast)
            c, s = sincos_turn(u1[p])
            g = u2[p]
            u1[p] = c * g
            u2[p] = s * g
        if f == 0 and na == 4 and ns == 4:  # the usual stream: no cached value, both sensors noisy
            for k in range(nb):
                for q in range(4):
                    Z[k, 2 * q, m] = u1[4 * k + q]
                    Z[k, 2 * q + 1, m] = u2[4 * k + q]
        else:
            pos = 0
            for k in range(nb):
                for sl in range(8):
                    if (sl < 4 and na == 0) or (sl >= 4 and ns == 0):
                        continue
                    if f == 1 and pos == 0:
                        val = GN[m]
                    else:
                        vi = pos - f
                        val = u1[vi // 2] if vi % 2 == 0 else u2[vi // 2]
                    Z[k, sl, m] = val
                    pos += 1
        if (need - f) % 2 == 1:
            GN[m] = u2[npairs - 1]
            mt[625] = 1
        else:
            mt[625] = 0


@jit
def _rot_c(c: float, s: float, d: float) -> tuple[float, float]:
    """fastmath.rot, written out (inlined into the RK4 loop)."""
    d2 = d * d
    sd = d + d * d2 * (_S1 + d2 * (_S2 + d2 * (_S3 + d2 * _S4)))
    cm = -d2 * (_K1 + d2 * (_K2 + d2 * (_K3 + d2 * (_K4 + d2 * _K5))))
    return c - (c * cm + s * sd), s - (s * cm - c * sd)


@jit
def _rot_any(a: float, c: float, s: float, d: float, libm: bool) -> tuple[float, float]:
    """fastmath.rot_at where libm (the scalar fix-up), rot alone otherwise (the vector loop, which flags
    the members whose step was beyond ROT_MAX for the fix-up to redo)."""
    if libm and not abs(d) <= ROT_MAX:
        return math.cos(a + d), math.sin(a + d)
    return _rot_c(c, s, d)


@jit
def _acc_m(ET: np.ndarray, m: int, w1: float, w2: float, w3: float, w4: float, u1: float, u2: float, u3: float,
           u4: float, tau: float, gm: float, d: float) -> tuple[float, float, float, float]:
    """compiled._acc for member m without friction (supports()), the Coriolis term by a select."""
    r1 = u1 - tau - d * w1
    r2 = u2 - tau - d * w2
    r3 = u3 - tau - d * w3
    r4_ = u4 - tau - d * w4
    r4 = ET[R4, m]
    vx = r4 * (-w1 + w2 - w3 + w4)
    vy = r4 * (w1 + w2 + w3 + w4)
    vw = ET[R4K, m] * (-w1 - w2 + w3 + w4)
    fx = -ET[M, m] * gm * vw * vy
    fy = ET[M, m] * gm * vw * vx
    a, b = r4 * (-fx + fy), r4 * (fx + fy)
    cor = ET[COR, m] == 1.0
    r1 = r1 - a if cor else r1
    r2 = r2 - b if cor else r2
    r3 = r3 - a if cor else r3
    r4_ = r4_ - b if cor else r4_
    inv = 1.0 / gm
    o = MINV
    a1 = inv * (ET[o, m] * r1 + ET[o + 1, m] * r2 + ET[o + 2, m] * r3 + ET[o + 3, m] * r4_)
    a2 = inv * (ET[o + 4, m] * r1 + ET[o + 5, m] * r2 + ET[o + 6, m] * r3 + ET[o + 7, m] * r4_)
    a3 = inv * (ET[o + 8, m] * r1 + ET[o + 9, m] * r2 + ET[o + 10, m] * r3 + ET[o + 11, m] * r4_)
    a4 = inv * (ET[o + 12, m] * r1 + ET[o + 13, m] * r2 + ET[o + 14, m] * r3 + ET[o + 15, m] * r4_)
    return a1, a2, a3, a4


@jit
def _vel_m(ET: np.ndarray, m: int, w1: float, w2: float, w3: float, w4: float, c: float,
           s: float) -> tuple[float, float, float]:
    """compiled._vel_cs for member m."""
    r4 = ET[R4, m]
    vx = r4 * (-w1 + w2 - w3 + w4)
    vy = r4 * (w1 + w2 + w3 + w4)
    return c * vx - s * vy, s * vx + c * vy, ET[R4K, m] * (-w1 - w2 + w3 + w4)


@jit
def _rk4_m(ET: np.ndarray, A: np.ndarray, B: np.ndarray, UA: np.ndarray, ENV: np.ndarray, m: int, hh: float,
           h: float, h6: float, libm: bool) -> bool:
    """One RK4 substep of member m (run_members' FAST substep, operation for operation): state A -> B.
    Returns whether a rotation step was beyond ROT_MAX (the vector loop's rot was then not rot_at)."""
    w1, w2, w3, w4 = A[_W, m], A[_W + 1, m], A[_W + 2, m], A[_W + 3, m]
    u1, u2, u3, u4 = UA[0, m], UA[1, m], UA[2, m], UA[3, m]
    phi, pc, ps = A[_PHI, m], A[_PC, m], A[_PS, m]
    a11, a12, a13, a14 = _acc_m(ET, m, w1, w2, w3, w4, u1, u2, u3, u4, ENV[0, m], ENV[1, m], ENV[2, m])
    v11, v12, v13 = _vel_m(ET, m, w1, w2, w3, w4, pc, ps)
    b1, b2, b3, b4 = w1 + hh * a11, w2 + hh * a12, w3 + hh * a13, w4 + hh * a14
    a21, a22, a23, a24 = _acc_m(ET, m, b1, b2, b3, b4, u1, u2, u3, u4, ENV[3, m], ENV[4, m], ENV[5, m])
    d1 = hh * v13
    c_, s_ = _rot_any(phi, pc, ps, d1, libm)
    v21, v22, v23 = _vel_m(ET, m, b1, b2, b3, b4, c_, s_)
    c1_, c2_, c3_, c4_ = w1 + hh * a21, w2 + hh * a22, w3 + hh * a23, w4 + hh * a24
    a31, a32, a33, a34 = _acc_m(ET, m, c1_, c2_, c3_, c4_, u1, u2, u3, u4, ENV[3, m], ENV[4, m], ENV[5, m])
    d2 = hh * v23
    c_, s_ = _rot_any(phi, pc, ps, d2, libm)
    v31, v32, v33 = _vel_m(ET, m, c1_, c2_, c3_, c4_, c_, s_)
    d1_, d2_, d3_, d4_ = w1 + h * a31, w2 + h * a32, w3 + h * a33, w4 + h * a34
    a41, a42, a43, a44 = _acc_m(ET, m, d1_, d2_, d3_, d4_, u1, u2, u3, u4, ENV[6, m], ENV[7, m], ENV[8, m])
    d3 = h * v33
    c_, s_ = _rot_any(phi, pc, ps, d3, libm)
    v41, v42, v43 = _vel_m(ET, m, d1_, d2_, d3_, d4_, c_, s_)
    B[_Q, m] = A[_Q, m] + h6 * (w1 + 2.0 * (b1 + c1_) + d1_)
    B[_Q + 1, m] = A[_Q + 1, m] + h6 * (w2 + 2.0 * (b2 + c2_) + d2_)
    B[_Q + 2, m] = A[_Q + 2, m] + h6 * (w3 + 2.0 * (b3 + c3_) + d3_)
    B[_Q + 3, m] = A[_Q + 3, m] + h6 * (w4 + 2.0 * (b4 + c4_) + d4_)
    B[_W, m] = w1 + h6 * (a11 + 2.0 * (a21 + a31) + a41)
    B[_W + 1, m] = w2 + h6 * (a12 + 2.0 * (a22 + a32) + a42)
    B[_W + 2, m] = w3 + h6 * (a13 + 2.0 * (a23 + a33) + a43)
    B[_W + 3, m] = w4 + h6 * (a14 + 2.0 * (a24 + a34) + a44)
    B[_X, m] = A[_X, m] + h6 * (v11 + 2.0 * (v21 + v31) + v41)
    B[_Y, m] = A[_Y, m] + h6 * (v12 + 2.0 * (v22 + v32) + v42)
    dp = h6 * (v13 + 2.0 * (v23 + v33) + v43)
    c_, s_ = _rot_any(phi, pc, ps, dp, libm)
    B[_PC, m], B[_PS, m] = c_, s_
    B[_PHI, m] = phi + dp
    return not (abs(d1) <= ROT_MAX and abs(d2) <= ROT_MAX and abs(d3) <= ROT_MAX and abs(dp) <= ROT_MAX)


@jit
def _env_v(t: float, shape: float, amp: float, freq: float, phase: float, ukind: float, ustart: float, uend: float,
           uscale: float, step_nm: float, step_at: float, uadd: float, umg: float, d: float,
           ufg: float) -> tuple[float, float, float]:
    """compiled._env (tau, 1 + delta_M, friction) of one member from its row's values, the same operations in the
    same order. Scalars only: a helper that takes an array, inlined into a loop over the members, costs an atomic
    incref and decref of it per member (numba's NRT: ~23 % of the fast kernel's samples when it was so)."""
    sn = math.sin(freq * t + phase) if amp != 0.0 else 0.0
    delta = 0.0
    if ukind >= 0 and not (t < ustart or t > uend):
        delta = uscale * shape
    step = step_nm if (step_nm != 0.0 and t >= step_at) else 0.0  # Disturbance.torque_nm
    tau = step if amp == 0.0 else amp * sn + step
    return tau + uadd * delta, 1.0 + umg * delta, d * (1.0 + ufg * delta)


@jit
def _envs(E: np.ndarray, shapes: np.ndarray, times: np.ndarray, ti: int, nm: int, ENV: np.ndarray, first: bool,
          t_pl: float) -> None:
    """The disturbance and uncertainty at the substep's three times for every member (compiled._env, libm's
    sin): env0 only on the first substep of the run (after it, env0 is the last substep's env1)."""
    for m in range(nm):
        amp, fq, ph, uk, us, ue = E[m, AMP], E[m, FREQ], E[m, PHASE], E[m, UKIND], E[m, USTART], E[m, UEND]
        usc, sn, sa, ua = E[m, USCALE], E[m, STEP_NM], E[m, STEP_AT], E[m, UADD]
        ug, d, uf = E[m, UMG], E[m, D], E[m, UFG]
        kind = max(int(uk), 0)
        if first:
            ENV[0, m], ENV[1, m], ENV[2, m] = _env_v(t_pl, shapes[kind, ti, 0], amp, fq, ph, uk, us, ue, usc, sn, sa,
                                                     ua, ug, d, uf)
        ENV[3, m], ENV[4, m], ENV[5, m] = _env_v(times[ti, 0], shapes[kind, ti, 1], amp, fq, ph, uk, us, ue, usc, sn,
                                                 sa, ua, ug, d, uf)
        ENV[6, m], ENV[7, m], ENV[8, m] = _env_v(times[ti, 1], shapes[kind, ti, 2], amp, fq, ph, uk, us, ue, usc, sn,
                                                 sa, ua, ug, d, uf)


@jit
def _stack(E: np.ndarray, tables: np.ndarray, k: int, t: float, dt: float, nm: int, SEN: np.ndarray,
           STK: np.ndarray, REF: np.ndarray, shared: bool, ref: np.ndarray) -> None:
    """ControlStack.step before the inner controller for every member: odometry, reference, outer PID, the
    wheel reference (run_members' code, libm and CPython's hypot: see the module's note). The loop over the
    members is here, not the caller's: its body calls no helper that takes an array (see _env_v)."""
    for m in range(nm):
        if not shared:
            _ref(E[m], tables, k, t, ref)
        for i in range(9):
            REF[i, m] = ref[i]
        ox, oy, ophi = STK[_OX, m], STK[_OY, m], STK[_OPHI, m]
        if k == 0:
            for i in range(4):
                STK[_QPREV + i, m] = SEN[i, m]
        else:
            d1, d2 = SEN[0, m] - STK[_QPREV, m], SEN[1, m] - STK[_QPREV + 1, m]
            d3, d4 = SEN[2, m] - STK[_QPREV + 2, m], SEN[3, m] - STK[_QPREV + 3, m]
            for i in range(4):
                STK[_QPREV + i, m] = SEN[i, m]
            o4 = E[m, ODO_R4]
            dx_b = o4 * (-d1 + d2 - d3 + d4)
            dy_b = o4 * (d1 + d2 + d3 + d4)
            dphi = o4 * E[m, ODO_K] * (-d1 - d2 + d3 + d4)
            half = 0.5 * dphi
            kk = 1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half
            mid = ophi + half
            c, s = kk * math.cos(mid), kk * math.sin(mid)
            ox += c * dx_b - s * dy_b
            oy += s * dx_b + c * dy_b
            ophi += dphi
            STK[_OX, m], STK[_OY, m], STK[_OPHI, m] = ox, oy, ophi
        w1, w2, w3, w4 = SEN[4, m], SEN[5, m], SEN[6, m], SEN[7, m]
        r4 = E[m, ST_R4]
        bx, by = r4 * (-w1 + w2 - w3 + w4), r4 * (w1 + w2 + w3 + w4)
        cph, sph = math.cos(ophi), math.sin(ophi)
        vwx, vwy, vwp = cph * bx - sph * by, sph * bx + cph * by, E[m, ST_R4K] * (-w1 - w2 + w3 + w4)
        a = ref[2] - ophi
        ex, ey, ep = ref[0] - ox, ref[1] - oy, math.atan2(math.sin(a), math.cos(a))
        i0, i1, i2 = STK[_INTEG, m], STK[_INTEG + 1, m], STK[_INTEG + 2, m]
        c0 = ref[3] + E[m, KP] * ex + E[m, KI] * i0 + E[m, KD] * (ref[3] - vwx)
        c1 = ref[4] + E[m, KP + 1] * ey + E[m, KI + 1] * i1 + E[m, KD + 1] * (ref[4] - vwy)
        c2 = ref[5] + E[m, KP + 2] * ep + E[m, KI + 2] * i2 + E[m, KD + 2] * (ref[5] - vwp)
        speed = py_hypot(c0, c1)
        sat_v = speed > E[m, VMAX]
        if sat_v:
            kv = E[m, VMAX] / speed
            c0 *= kv
            c1 *= kv
        sat_w = abs(c2) > E[m, WMAX]
        if sat_w:
            c2 = math.copysign(E[m, WMAX], c2)
        odt, im, iz = E[m, ODT], E[m, IMAX], E[m, IZONE]
        if not sat_v:
            if abs(ex) < iz:
                STK[_INTEG, m] = max(-im, min(im, i0 + ex * odt))
            if abs(ey) < iz:
                STK[_INTEG + 1, m] = max(-im, min(im, i1 + ey * odt))
        if not sat_w and abs(ep) < iz:
            STK[_INTEG + 2, m] = max(-im, min(im, i2 + ep * odt))
        c, s = cph, sph
        bx, by, bw = c * c0 + s * c1, -s * c0 + c * c1, c2
        abx = c * ref[6] + s * ref[7] + bw * by
        aby = -s * ref[6] + c * ref[7] - bw * bx
        abw = ref[8]
        ir, lw = E[m, INVR], E[m, LW]
        for i in range(4):
            STK[_WDOLD + i, m] = STK[_WD + i, m]
        STK[_WD, m], STK[_WD + 1, m] = ir * (-bx + by - lw * bw), ir * (bx + by - lw * bw)
        STK[_WD + 2, m], STK[_WD + 3, m] = ir * (-bx + by + lw * bw), ir * (bx + by + lw * bw)
        STK[_AD, m], STK[_AD + 1, m] = ir * (-abx + aby - lw * abw), ir * (abx + aby - lw * abw)
        STK[_AD + 2, m], STK[_AD + 3, m] = ir * (-abx + aby + lw * abw), ir * (abx + aby + lw * abw)
        if k == 0:
            for i in range(4):
                STK[_QD + i, m] = SEN[i, m]
        else:
            hq = 0.5 * dt
            for i in range(4):
                STK[_QD + i, m] = STK[_QD + i, m] + hq * (STK[_WDOLD + i, m] + STK[_WD + i, m])


# robust NNASMC's parameter rows (control/batch/nnasmc_robust.py _pack / _pack_fast)
_K1P, _K2P, _LAM, _IPHI, _GAM, _WMX, _AS, _AW, _LEAK, _DTP = 0, 1, 2, 3, 4, 6, 7, 8, 9, 10
_D0, _PW, _DOT, _M0, _KO = 11, 12, 14, 15, 31


def run_mm(P: np.ndarray, S: np.ndarray, E: np.ndarray, times: np.ndarray, shapes: np.ndarray, MT: np.ndarray,
           GN: np.ndarray, tables: np.ndarray, dt: float, sub: int, settle: float, diverge: float, OUT: np.ndarray,
           shared_ref: bool) -> None:
    """Every member to its end or divergence, all members a period at a time; metric sums into OUT (as
    compiled.run_members with FAST and robust NNASMC's step_fast: the same bits)."""
    nm = E.shape[0]
    h = dt / sub
    hh, h6 = 0.5 * h, h / 6.0
    ET = np.ascontiguousarray(E.T)
    PT = np.ascontiguousarray(P.T)
    ho = 4 * PW
    dot_fused = P[0, _DOT] == 1.0
    fo = _KO + 4 * PW
    co = fo + 8
    WS = np.ascontiguousarray(S.T)  # W (4 x pw), then h (4 x pw)
    A = np.zeros((_NPL, nm))
    B = np.zeros((_NPL, nm))
    for m in range(nm):
        A[_X, m], A[_Y, m], A[_PHI, m] = ET[X0, m], ET[Y0, m], ET[PHI0, m]
        A[_PC, m], A[_PS, m] = math.cos(A[_PHI, m]), math.sin(A[_PHI, m])
    STK = np.zeros((_NSTK, nm))
    for m in range(nm):
        STK[_OX, m], STK[_OY, m], STK[_OPHI, m] = ET[X0, m], ET[Y0, m], ET[PHI0, m]
    SEN = np.zeros((8, nm))
    HQ = np.zeros((16, nm))
    HW = np.zeros((16, nm))
    HU = np.zeros((16, nm))
    UA = np.zeros((4, nm))
    ENV = np.zeros((9, nm))
    REF = np.zeros((9, nm))
    CT = np.zeros((24, nm))  # s (4), de (4), f (4), a (4), gm, gn, e0, e1, active, n2, proj
    MET = np.zeros((_NMET, nm))
    for r_ in (_MPOS, _MX, _MY, _MP, _MPOSA):
        for m in range(nm):
            MET[r_, m] = -np.inf
    for m in range(nm):
        MET[_ALIVE, m] = 1.0
    Z = np.zeros((NOISE_BLOCK, 8, nm))
    words = np.zeros(4 * 4 * NOISE_BLOCK + 8, dtype=np.int64)
    u1 = np.zeros(4 * NOISE_BLOCK + 2)
    u2 = np.zeros(4 * NOISE_BLOCK + 2)
    ref1 = np.zeros(9)
    flag = np.zeros(nm, dtype=np.bool_)
    kmax = 0
    for m in range(nm):
        kmax = max(kmax, int(ET[STEPS, m]))
    nalive = nm
    late = 0
    ti = 0
    t_pl = 0.0
    for k in range(kmax):
        t = k * dt
        kb = k % NOISE_BLOCK
        if kb == 0:
            _noise_block(ET, MT, GN, min(NOISE_BLOCK, kmax - k), Z, words, u1, u2)
        # --- SensorChain.measure: noise, LSB, range, delay ---
        slot = k % 4
        s1, s2, s3 = (k - 1 if k > 1 else 0) % 4, (k - 2 if k > 2 else 0) % 4, (k - 3 if k > 3 else 0) % 4
        for i in range(4):
            for m in range(nm):
                qn = A[_Q + i, m]
                an = ET[ANOISE, m]
                qn = qn + (0.0 + Z[kb, i, m] * an) if an > 0 else qn
                lsb = ET[ALSB, m]
                qm = np.rint(qn / lsb) * lsb if lsb > 0 else qn
                wn = A[_W + i, m]
                sn = ET[SNOISE, m]
                wn = wn + (0.0 + Z[kb, 4 + i, m] * sn) if sn > 0 else wn
                lo, hi = ET[SR_LO, m], ET[SR_HI, m]
                wn = (lo if wn < lo else (hi if wn > hi else wn)) if ET[SR_ON, m] == 1.0 else wn
                lsb = ET[SLSB, m]
                wm = np.rint(wn / lsb) * lsb if lsb > 0 else wn
                HQ[4 * slot + i, m] = qm
                HW[4 * slot + i, m] = wm
                dl = ET[DELAY, m]
                SEN[i, m] = qm if dl == 0.0 else (HQ[4 * s1 + i, m] if dl == 1.0 else (
                    HQ[4 * s2 + i, m] if dl == 2.0 else HQ[4 * s3 + i, m]))
                SEN[4 + i, m] = wm if dl == 0.0 else (HW[4 * s1 + i, m] if dl == 1.0 else (
                    HW[4 * s2 + i, m] if dl == 2.0 else HW[4 * s3 + i, m]))
        # --- the stack before the inner controller (scalar: libm) ---
        if shared_ref:
            _ref(E[0], tables, k, t, ref1)
        _stack(E, tables, k, t, dt, nm, SEN, STK, REF, shared_ref, ref1)
        # --- robust NNASMC, step_fast: s, the factorised Gaussians' factors ---
        for i in range(4):
            for m in range(nm):
                de = STK[_WD + i, m] - SEN[4 + i, m]
                s = de + PT[_LAM, m] * (STK[_QD + i, m] - SEN[i, m])
                CT[i, m], CT[4 + i, m] = s, de
                z0 = ftanh1(s * PT[_AS, m])
                z1 = ftanh1(SEN[4 + i, m] * PT[_AW, m])
                ib2 = PT[fo + 3, m]
                CT[16, m] = fexp1((-0.5 * (z0 * z0 + z1 * z1) + PT[fo + 4, m] * z0 + PT[fo + 6, m] * z1) * ib2)
                CT[18, m] = fexp1(PT[fo + 5, m] * z0 * ib2)
                CT[19, m] = fexp1(PT[fo + 7, m] * z1 * ib2)
                CT[8 + i, m] = 0.0
            for a_ in range(G0):
                for m in range(nm):
                    CT[17, m] = CT[16, m]
                for b_ in range(G1):
                    j = a_ * G1 + b_
                    for m in range(nm):
                        hj = CT[17, m] * PT[co + j, m]
                        WS[ho + i * PW + j, m] = hj
                        CT[20, m] = 1.0 if hj > 0.01 else CT[20, m]
                        CT[8 + i, m] += WS[i * PW + j, m] * hj
                        CT[17, m] *= CT[19, m]
                for m in range(nm):
                    CT[16, m] *= CT[18, m]
            for j in range(G0 * G1, PW):
                for m in range(nm):
                    WS[ho + i * PW + j, m] = 1.0
                    CT[8 + i, m] += WS[i * PW + j, m]
        # --- _learn_out: the weights' update and projection, the torques ---
        for i in range(4):
            for m in range(nm):
                CT[21, m] = 0.0
            for j in range(PW):
                for m in range(nm):
                    sc = PT[_DTP, m] * PT[_GAM, m] * CT[i, m]  # (dt gamma) s, as _learn_out
                    v = WS[i * PW + j, m] * PT[_LEAK, m] + WS[ho + i * PW + j, m] * sc
                    WS[i * PW + j, m] = v
                    CT[21, m] = fma(v, v, CT[21, m]) if dot_fused else CT[21, m] + v * v
            for m in range(nm):
                wmx = PT[_WMX, m]
                n2 = CT[21, m]
                CT[22, m] = wmx / math.sqrt(n2) if n2 > wmx * wmx else 1.0
            for j in range(PW):
                for m in range(nm):
                    WS[i * PW + j, m] = WS[i * PW + j, m] * CT[22, m]
            for m in range(nm):
                s = CT[i, m]
                z = s * PT[_IPHI, m]
                sat = 1.0 if z > 1.0 else (-1.0 if z < -1.0 else z)
                CT[12 + i, m] = PT[_K1P, m] * s + PT[_K2P, m] * sat + PT[_LAM, m] * CT[4 + i, m] + STK[_AD + i, m] \
                    + CT[8 + i, m]
        # --- the torques, TorqueGuard.apply, the row's metrics ---
        if t >= settle and late == 0:
            for m in range(nm):
                MET[_SX, m] = MET[_SY, m] = MET[_SP, m] = MET[_SW, m] = 0.0
                MET[_MPOS, m] = MET[_MX, m] = MET[_MY, m] = MET[_MP, m] = -np.inf
        for m in range(nm):  # the angle wrap: atan2 only beyond pi (rare: a branch that stays predicted)
            am = REF[2, m] - A[_PHI, m]
            MET[_MEP, m] = am if -math.pi < am < math.pi else math.atan2(math.sin(am), math.cos(am))
        for m in range(nm):
            a0, a1, a2, a3 = CT[12, m], CT[13, m], CT[14, m], CT[15, m]
            o = _M0
            u0 = PT[o, m] * a0 + PT[o + 1, m] * a1 + PT[o + 2, m] * a2 + PT[o + 3, m] * a3
            u1_ = PT[o + 4, m] * a0 + PT[o + 5, m] * a1 + PT[o + 6, m] * a2 + PT[o + 7, m] * a3
            u2_ = PT[o + 8, m] * a0 + PT[o + 9, m] * a1 + PT[o + 10, m] * a2 + PT[o + 11, m] * a3
            u3 = PT[o + 12, m] * a0 + PT[o + 13, m] * a1 + PT[o + 14, m] * a2 + PT[o + 15, m] * a3
            d0 = PT[_D0, m]
            u0 = u0 + d0 * SEN[4, m]
            u1_ = u1_ + d0 * SEN[5, m]
            u2_ = u2_ + d0 * SEN[6, m]
            u3 = u3 + d0 * SEN[7, m]
            ok = math.isfinite(u0) and math.isfinite(u1_) and math.isfinite(u2_) and math.isfinite(u3)
            lim = ET[GLIM, m]
            u0 = (lim if u0 > lim else (-lim if u0 < -lim else u0)) if ok else 0.0
            u1_ = (lim if u1_ > lim else (-lim if u1_ < -lim else u1_)) if ok else 0.0
            u2_ = (lim if u2_ > lim else (-lim if u2_ < -lim else u2_)) if ok else 0.0
            u3 = (lim if u3 > lim else (-lim if u3 < -lim else u3)) if ok else 0.0
            MET[_OK, m] = 1.0 if ok else 0.0
            MET[_FAULTS, m] += 0.0 if ok else 1.0
            MET[_U, m], MET[_U + 1, m], MET[_U + 2, m], MET[_U + 3, m] = u0, u1_, u2_, u3
            # metrics.table.compute_metrics, accumulated (run_members' order)
            mex, mey = REF[0, m] - A[_X, m], REF[1, m] - A[_Y, m]
            mep = MET[_MEP, m]
            epos = math.sqrt(mex * mex + mey * mey)
            MET[_SXA, m] += mex * mex
            MET[_SYA, m] += mey * mey
            MET[_SPA, m] += mep * mep
            MET[_MPOSA, m] = max(MET[_MPOSA, m], epos)
            MET[_SX, m] += mex * mex
            MET[_SY, m] += mey * mey
            MET[_SP, m] += mep * mep
            MET[_MPOS, m] = max(MET[_MPOS, m], epos)
            MET[_MX, m] = max(MET[_MX, m], abs(mex))
            MET[_MY, m] = max(MET[_MY, m], abs(mey))
            MET[_MP, m] = max(MET[_MP, m], abs(mep))
            e0, e1 = STK[_WD, m] - SEN[4, m], STK[_WD + 1, m] - SEN[5, m]
            e2, e3 = STK[_WD + 2, m] - SEN[6, m], STK[_WD + 3, m] - SEN[7, m]
            MET[_SW, m] += e0 * e0 + e1 * e1 + e2 * e2 + e3 * e3
            MET[_ST, m] += u0 * u0 + u1_ * u1_ + u2_ * u2_ + u3 * u3
            if k > 0:
                MET[_SC, m] += (abs(u0 - MET[_UPREV, m]) + abs(u1_ - MET[_UPREV + 1, m])
                                + abs(u2_ - MET[_UPREV + 2, m]) + abs(u3 - MET[_UPREV + 3, m]))
            MET[_UPREV, m], MET[_UPREV + 1, m], MET[_UPREV + 2, m], MET[_UPREV + 3, m] = u0, u1_, u2_, u3
            MET[_NN, m] += 1.0 if CT[20, m] == 1.0 else 0.0
            MET[_TX, m], MET[_TY, m] = mex, mey
            CT[20, m] = 0.0
        for m in range(nm):  # the guard's reset after a non-finite torque (rare)
            if MET[_OK, m] == 0.0:
                for j in range(4 * PW):
                    WS[j, m] = 0.0
        if t >= settle:
            late += 1
        # --- SensorChain.actuate: the wire's LSB and range, the actuation delay; Plant.step's saturation ---
        for i in range(4):
            for m in range(nm):
                x = MET[_U + i, m]
                lo, hi = ET[TR_LO, m], ET[TR_HI, m]
                x = (lo if x < lo else (hi if x > hi else x)) if ET[TR_ON, m] == 1.0 else x
                lsb = ET[TLSB, m]
                v = np.rint(x / lsb) * lsb if lsb > 0 else x
                HU[4 * slot + i, m] = v
                ad = ET[ACT_DELAY, m]
                v = v if ad == 0.0 else (
                    (HU[4 * ((k - 1) % 4) + i, m] if k >= 1 else 0.0) if ad == 1.0 else (
                        (HU[4 * ((k - 2) % 4) + i, m] if k >= 2 else 0.0) if ad == 2.0 else (
                            HU[4 * ((k - 3) % 4) + i, m] if k >= 3 else 0.0)))
                v = v if math.isfinite(v) else 0.0
                lim = ET[LIM, m]
                UA[i, m] = lim if v > lim else (-lim if v < -lim else v)
        # --- Plant.step: RK4 over dt in `sub` substeps ---
        for _ in range(sub):
            _envs(E, shapes, times, ti, nm, ENV, k == 0 and ti == 0, t_pl)  # libm's sin (kept exact: fastmath.py)
            if ti % RESYNC == 0:
                for m in range(nm):
                    A[_PC, m], A[_PS, m] = math.cos(A[_PHI, m]), math.sin(A[_PHI, m])
            for m in range(nm):
                flag[m] = _rk4_m(ET, A, B, UA, ENV, m, hh, h, h6, False)
            for m in range(nm):  # a rotation step beyond ROT_MAX: libm's, as rot_at (rare)
                if flag[m]:
                    _rk4_m(ET, A, B, UA, ENV, m, hh, h, h6, True)
            A, B = B, A
            t_pl = times[ti, 1]
            ti += 1
            for m in range(nm):
                ENV[0, m], ENV[1, m], ENV[2, m] = ENV[6, m], ENV[7, m], ENV[8, m]
        # --- divergence and the run's end: the member's sums into OUT, once ---
        for m in range(nm):
            if MET[_ALIVE, m] == 1.0:
                dead = not (abs(MET[_TX, m]) + abs(MET[_TY, m]) < diverge) or not math.isfinite(
                    A[_W, m] + A[_W + 1, m] + A[_W + 2, m] + A[_W + 3, m])
                if dead or k + 1 >= int(ET[STEPS, m]):
                    out = OUT[m]
                    out[O_SX], out[O_SY], out[O_SP] = MET[_SX, m], MET[_SY, m], MET[_SP, m]
                    out[O_SXA], out[O_SYA], out[O_SPA] = MET[_SXA, m], MET[_SYA, m], MET[_SPA, m]
                    out[O_SW], out[O_ST], out[O_SC], out[O_NN] = MET[_SW, m], MET[_ST, m], MET[_SC, m], MET[_NN, m]
                    out[O_MPOS], out[O_MX], out[O_MY] = MET[_MPOS, m], MET[_MX, m], MET[_MY, m]
                    out[O_MP], out[O_MPOSA] = MET[_MP, m], MET[_MPOSA, m]
                    out[O_ROWS], out[O_LATE], out[O_LAST_T] = k + 1, late, t
                    out[O_DIV], out[O_FAULTS] = 1.0 if dead else 0.0, MET[_FAULTS, m]
                    MET[_ALIVE, m] = 0.0
                    nalive -= 1
        if nalive == 0:
            break


_ENGINES: dict[tuple[int, int, int], Callable[..., None]] = {}


@functools.cache
def _run_src() -> str:
    """run_mm's source, read at the first engine build, as engine_name reads the files it hashes (inspect's
    tokenising costs ~20 ms, which every import of this module, by every sweep and `sim` command, need not pay)."""
    return inspect.getsource(run_mm)


_DIGEST_FILES = (Path(__file__), Path(_fastmath.__file__), Path(_fastmath.__file__).with_name("jit.py"),
                 Path(__file__).with_name("compiled.py"))


def engine_name(layer: tuple[int, int, int]) -> str:
    """The generated module's name: the sources involved, the layer's shape and numba's version, hashed (an
    edit compiles afresh)."""
    digest = hashlib.sha256()
    digest.update(_run_src().encode())
    for f in _DIGEST_FILES:
        digest.update(hashlib.sha256(f.read_bytes()).digest())
    digest.update(JIT_DIGEST.encode())
    digest.update(NUMBA_VERSION.encode())
    digest.update(repr(layer).encode())
    return f"mwov_engine_mm_nnasmc_robust_{digest.hexdigest()[:16]}"


def is_cached(name: str) -> bool:
    return any((cache_dir() / "__pycache__").glob(f"{name}.*.nbi"))


def engine(layer: tuple[int, int, int] = (PW, G0, G1)) -> Callable[..., None] | None:
    """run_mm for an RBF layer of `layer` = (units, grid rows, grid columns), cached in the kernel cache (as
    compiled.engine_for's engines) and loaded once per process; None where it cannot be cached and the layer
    is not this module's own. Call it inside vector_checks(): its first call compiles it (and says so)."""
    if layer in _ENGINES:
        return _ENGINES[layer]
    if not HAVE_NUMBA:  # pragma: no cover - run_compiled is not used without numba
        return run_mm if layer == (PW, G0, G1) else None
    name = engine_name(layer)
    text = (
        f'"""Generated by {__name__}.engine (do not edit)."""\n'
        "import math\nimport numpy as np\nimport numba\n"
        f"from {__name__.rsplit('.', 1)[0]} import member_major as _mm\n"
        "globals().update({k: v for k, v in vars(_mm).items() if not k.startswith('__')})\n"
        f"PW, G0, G1 = {layer[0]!r}, {layer[1]!r}, {layer[2]!r}\n\n\n"
        f"{_run_src()}\n\nrun = numba.njit(cache=True, error_model='numpy')(run_mm)\n"
    )
    try:
        if not is_cached(name):
            sys.stderr.write(f"compiling the member-major fast engine (nnasmc-robust) once: ~40 s of one core; "
                             f"cached in {cache_dir()}\n")
            sys.stderr.flush()
        fn = load_generated(name, text).run
    except OSError:  # no writable cache: compiled in memory, in this process only (this module's layer only)
        if layer != (PW, G0, G1):
            return None
        import numba

        fn = numba.njit(error_model="numpy")(run_mm)
    _ENGINES[layer] = fn
    return fn


#: LLVM's defaults: the loop vectoriser gives up on a loop that needs more run-time overlap checks between its
#: arrays than this (8; 128 for a loop marked for vectorisation)
_LLVM_CHECKS = (("runtime-memory-check-threshold", 8), ("vectorize-memory-check-threshold", 128))


@contextlib.contextmanager
def vector_checks(limit: int = 4096) -> Iterator[None]:
    """LLVM's limits on run-time overlap checks raised to `limit` while the engine compiles, LLVM's defaults
    restored after. numba cannot tell LLVM that two arrays (or two rows of one array) do not overlap, so a
    member loop reading ~50 rows (the plant's RK4: the inverse inertia's 16, the state's 13, ...) needs a
    check per pair of rows, one comparison each per loop entry (a few hundred cycles against the loop's
    thousands): above the defaults the loop stayed scalar. Vectorised or not, each lane's arithmetic is the same."""
    import llvmlite.binding as llvm

    for opt, _ in _LLVM_CHECKS:
        llvm.set_option("", f"-{opt}={limit}")
    try:
        yield
    finally:
        for opt, default in _LLVM_CHECKS:
            llvm.set_option("", f"-{opt}={default}")


def supports(kernel: Any, P: np.ndarray, e: np.ndarray) -> bool:
    """Whether run_mm computes these members (robust NNASMC's factorised layer, no wheel friction, RBF
    exponents inside fexp1's range, one layer shape and one fused-dot mode across the chunk)."""
    from mwov_hil.control.batch import nnasmc_robust

    if kernel.step_fast is not nnasmc_robust._step_fast or len(P) == 0:
        return False
    pw = int(P[0, _PW])
    fo = _KO + 4 * pw
    if P.shape[1] < fo + 8 or not np.all(P[:, fo] == 1.0) or np.any(e[:, FR_ON] != 0.0):
        return False
    for c in (_PW, _DOT, fo + 1, fo + 2):
        if np.any(P[:, c] != P[0, c]):
            return False
    ib2 = np.abs(P[:, fo + 3])
    bound = np.max(np.maximum.reduce([(1.0 + np.abs(P[:, fo + 4]) + np.abs(P[:, fo + 6])) * ib2,
                                      np.abs(P[:, fo + 5]) * ib2, np.abs(P[:, fo + 7]) * ib2]))
    return bool(bound < 700.0) and bool(np.all(e[:, DELAY] <= 3) and np.all(e[:, ACT_DELAY] <= 3))


def shared_reference(e: np.ndarray) -> bool:
    """Every member follows the same reference (then it is computed once a period: the same libm calls)."""
    cols = [RKIND, RTAB, *range(RP, RP + 4)]
    return bool(np.all(e[:, cols] == e[0, cols]))


def run_member_major(scenarios: Any, stacks: Any, kernel: Any, has_nn: bool) -> list[dict[str, Any]] | None:
    """The members' metrics by run_mm, or None where it does not apply (the caller runs the one-member
    fast engine)."""
    from mwov_hil.metrics.table import SETTLE_S
    from mwov_hil.sim.batch.compiled import metrics_from, pack
    from mwov_hil.sim.runner import DIVERGE_M

    if kernel.pack_fast is None:
        return None
    P, S0 = kernel.pack_fast([st.inner for st in stacks])
    pk = pack(scenarios, stacks)
    if not supports(kernel, P, pk["e"]):
        return None
    run = engine(layer_of(P))
    if run is None:
        return None
    n = len(scenarios)
    out = np.zeros((n, NOUT))
    e, shared = pk["e"], shared_reference(pk["e"])
    cuts = np.linspace(0, n, -(-n // MAX_LANES) + 1).astype(int)  # equal blocks of at most MAX_LANES runs
    with vector_checks():
        for a, b in zip(cuts[:-1], cuts[1:]):
            run(np.ascontiguousarray(P[a:b]), np.ascontiguousarray(S0[a:b]), np.ascontiguousarray(e[a:b]),
                pk["times"], pk["shapes"], np.ascontiguousarray(pk["mt"][a:b]), np.ascontiguousarray(pk["gn"][a:b]),
                pk["tables"], pk["dt"], pk["sub"], SETTLE_S, DIVERGE_M, out[a:b], shared)
    return [metrics_from(o, has_nn) for o in out]


def layer_of(P: np.ndarray) -> tuple[int, int, int]:
    """The RBF layer's shape of packed members: (units, grid rows, grid columns)."""
    pw = int(P[0, _PW])
    fo = _KO + 4 * pw
    return pw, int(P[0, fo + 1]), int(P[0, fo + 2])
