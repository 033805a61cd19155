"""`--math exact` for robust NNASMC, member-major: a chunk's members in the vector lanes, the same bits.

member_major.py's form (a period as loops over the members, selects instead of branches, AVX2 code) with the
exact engine's arithmetic: compiled.run_members (FAST False) with robust NNASMC's exact step, operation for
operation per member. Every libm call of that engine stays a scalar libm call, member by member, in a loop of
its own: the RBF layer's 40 exp and 8 tanh a period, the plant's cos/sin at each RK4 stage, the disturbance's
sin, the metrics' atan2/sin/cos and hypot, the noise's log/cos/sin, the control stack. What goes into the
vector lanes is the arithmetic between them, IEEE add/mul/div/sqrt and fma where the scalar code has them,
with no fastmath flag (no contraction, no reassociation): lane by lane the same operations as the scalar
code, so every metric is the exact engine's bits, and `sim`'s (tests/test_sweep_mmx.py).

Supported (supports()): robust NNASMC's exact step (any RBF width, one width and one fused mode per chunk), no
wheel friction, delays 0..3. Anything else runs the one-member exact engine.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import math
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mwov_hil.control.batch.jit import HAVE_NUMBA, JIT_DIGEST, NUMBA_VERSION, cache_dir, fma, jit, load_generated
from mwov_hil.sim.batch import member_major as _mm
from mwov_hil.sim.batch.compiled import (
    ACT_DELAY, ALSB, ANOISE, DELAY, FR_ON, GLIM, LIM, NOUT, O_DIV, O_FAULTS, O_LAST_T, O_LATE, O_MP, O_MPOS,
    O_MPOSA, O_MX, O_MY, O_NN, O_ROWS, O_SC, O_SP, O_SPA, O_ST, O_SW, O_SX, O_SXA, O_SY, O_SYA, PHI0, SLSB, SNOISE,
    SR_HI, SR_LO, SR_ON, STEPS, TLSB, TR_HI, TR_LO, TR_ON, X0, Y0, _ref,
)
from mwov_hil.sim.batch.member_major import (
    _AD, _ALIVE, _AS, _AW, _D0, _DOT, _DTP, _FAULTS, _GAM, _IPHI, _K1P, _K2P, _KO, _LAM, _LEAK, _M0, _MEP, _MP,
    _MPOS, _MPOSA, _MX, _MY, _NN, _NPL, _NSTK, _OK, _OPHI, _OX, _OY, _PHI, _PW, _Q, _QD, _SC, _SP, _SPA, _ST, _SW,
    _SX, _SXA, _SY, _SYA, _TX, _TY, _U, _UPREV, _W, _WD, _WMX, _X, _Y, MAX_LANES, NOISE_BLOCK, _acc_m, _envs,
    _fill_words, _stack, _vel_m, shared_reference, vector_checks,
)

#: the RBF layer's width (its units, bias included): a constant of each generated engine (engine())
PW = 10
#: the controllers this engine runs (a chunk of any other runs compiled.run_members, one member at a time)
CONTROLLERS = ("nnasmc-robust",)
#: simulate_batch takes this engine for a chunk of at least this many runs (a sweep's chunk: 128 by default);
#: fewer runs keep the one-member exact engine, whose compile every `sim` and short study already paid (this
#: engine's is another ~45 s of CPU, once)
MIN_RUNS = 64
#: robust NNASMC's exact parameter row: the matmul's fused mode (the rest: member_major's rows)
_MMF = 13
# extra metric rows (after member_major's): the position error's hypot
_EPOS = 30
_NMETX = 31
# rows of the RK4 stages: a1, v1, b, a2, v2, c, a3, v3, d, the next stage's angle, its cos and sin
_A1, _V1, _RB, _A2, _V2, _RC, _A3, _V3, _RD, _ANG, _CS, _SN = 0, 4, 7, 11, 15, 18, 22, 26, 29, 33, 34, 35
_NRK = 36


@jit
def _noise_block_x(ET: np.ndarray, MT: np.ndarray, GN: np.ndarray, nb: int, Z: np.ndarray, words: np.ndarray,
                   u1: np.ndarray, u2: np.ndarray) -> None:
    """member_major._noise_block with compiled._gauss's libm cos/sin of the angle (the exact engine's)."""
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
        for p in range(npairs):  # as _gauss: libm's log, cos and sin
            x2pi = u1[p] * (2.0 * math.pi)
            g2rad = math.sqrt(-2.0 * math.log(1.0 - u2[p]))
            u1[p] = math.cos(x2pi) * g2rad
            u2[p] = math.sin(x2pi) * g2rad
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


def run_mmx(P: np.ndarray, S: np.ndarray, E: np.ndarray, times: np.ndarray, shapes: np.ndarray, MT: np.ndarray,
            GN: np.ndarray, tables: np.ndarray, dt: float, sub: int, settle: float, diverge: float, OUT: np.ndarray,
            shared_ref: bool) -> None:
    """Every member to its end or divergence, all members a period at a time; metric sums into OUT (as
    compiled.run_members with robust NNASMC's exact step: the same bits)."""
    nm = E.shape[0]
    h = dt / sub
    hh, h6 = 0.5 * h, h / 6.0
    ET = np.ascontiguousarray(E.T)
    PT = np.ascontiguousarray(P.T)
    ho = 4 * PW
    mm_fused = P[0, _MMF] == 1.0
    dot_fused = P[0, _DOT] == 1.0
    ko = _KO
    WS = np.ascontiguousarray(S.T)  # W (4 x pw), then h (4 x pw)
    A = np.zeros((_NPL, nm))
    for m in range(nm):
        A[_X, m], A[_Y, m], A[_PHI, m] = ET[X0, m], ET[Y0, m], ET[PHI0, m]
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
    CT = np.zeros((24, nm))  # s (4), de (4), f (4), a (4), -, -, -, -, active, n2, proj
    XA = np.zeros((8, nm))  # tanh's arguments, then values: z0 of the wheels, z1 of the wheels
    EX = np.zeros((4 * PW, nm))  # exp's arguments, then values
    RK = np.zeros((_NRK, nm))
    MET = np.zeros((_NMETX, nm))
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
            _noise_block_x(ET, MT, GN, min(NOISE_BLOCK, kmax - k), Z, words, u1, u2)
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
        # --- robust NNASMC, _step: s, tanh's arguments ---
        for i in range(4):
            for m in range(nm):
                de = STK[_WD + i, m] - SEN[4 + i, m]
                s = de + PT[_LAM, m] * (STK[_QD + i, m] - SEN[i, m])
                CT[i, m], CT[4 + i, m] = s, de
                XA[i, m] = s * PT[_AS, m]
                XA[4 + i, m] = SEN[4 + i, m] * PT[_AW, m]
        for i in range(8):  # libm's tanh
            for m in range(nm):
                XA[i, m] = math.tanh(XA[i, m])
        # h = exp([z0, z1, 1, |z|^2] @ K): the exponents, then libm's exp, then f = W . h
        if mm_fused:
            for i in range(4):
                for j in range(PW):
                    for m in range(nm):
                        z0, z1 = XA[i, m], XA[4 + i, m]
                        e = fma(z0, PT[ko + j, m], 0.0)
                        e = fma(z1, PT[ko + PW + j, m], e)
                        e = fma(1.0, PT[ko + 2 * PW + j, m], e)
                        EX[i * PW + j, m] = fma(z0 * z0 + z1 * z1, PT[ko + 3 * PW + j, m], e)
        else:
            for i in range(4):
                for j in range(PW):
                    for m in range(nm):
                        z0, z1 = XA[i, m], XA[4 + i, m]
                        e = 0.0 + z0 * PT[ko + j, m]
                        e = e + z1 * PT[ko + PW + j, m]
                        e = e + 1.0 * PT[ko + 2 * PW + j, m]
                        EX[i * PW + j, m] = e + (z0 * z0 + z1 * z1) * PT[ko + 3 * PW + j, m]
        for j in range(4 * PW):  # libm's exp
            for m in range(nm):
                EX[j, m] = math.exp(EX[j, m])
        for i in range(4):
            for m in range(nm):
                CT[8 + i, m] = 0.0
            for j in range(PW):
                if dot_fused:
                    for m in range(nm):
                        hj = EX[i * PW + j, m]
                        WS[ho + i * PW + j, m] = hj
                        if j < PW - 1:
                            CT[20, m] = 1.0 if hj > 0.01 else CT[20, m]
                        CT[8 + i, m] = fma(WS[i * PW + j, m], hj, CT[8 + i, m])
                else:
                    for m in range(nm):
                        hj = EX[i * PW + j, m]
                        WS[ho + i * PW + j, m] = hj
                        if j < PW - 1:
                            CT[20, m] = 1.0 if hj > 0.01 else CT[20, m]
                        CT[8 + i, m] = CT[8 + i, m] + WS[i * PW + j, m] * hj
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
        for m in range(nm):  # libm: the heading error's wrap, the position error's hypot (as run_members)
            am = REF[2, m] - A[_PHI, m]
            MET[_MEP, m] = math.atan2(math.sin(am), math.cos(am))
            MET[_EPOS, m] = math.hypot(REF[0, m] - A[_X, m], REF[1, m] - A[_Y, m])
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
            epos = MET[_EPOS, m]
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
        # --- Plant.step: RK4 over dt in `sub` substeps, each stage's cos/sin by libm in loops of their own ---
        for si in range(sub):
            _envs(E, shapes, times, ti, nm, ENV, si == 0, t_pl)  # libm's sin; env0 afresh at the period's start
            for m in range(nm):
                RK[_CS, m], RK[_SN, m] = math.cos(A[_PHI, m]), math.sin(A[_PHI, m])
            for m in range(nm):
                w1, w2, w3, w4 = A[_W, m], A[_W + 1, m], A[_W + 2, m], A[_W + 3, m]
                a11, a12, a13, a14 = _acc_m(ET, m, w1, w2, w3, w4, UA[0, m], UA[1, m], UA[2, m], UA[3, m],
                                            ENV[0, m], ENV[1, m], ENV[2, m])
                v11, v12, v13 = _vel_m(ET, m, w1, w2, w3, w4, RK[_CS, m], RK[_SN, m])
                RK[_A1, m], RK[_A1 + 1, m], RK[_A1 + 2, m], RK[_A1 + 3, m] = a11, a12, a13, a14
                RK[_V1, m], RK[_V1 + 1, m], RK[_V1 + 2, m] = v11, v12, v13
                RK[_RB, m], RK[_RB + 1, m] = w1 + hh * a11, w2 + hh * a12
                RK[_RB + 2, m], RK[_RB + 3, m] = w3 + hh * a13, w4 + hh * a14
                RK[_ANG, m] = A[_PHI, m] + hh * v13
            for m in range(nm):
                RK[_CS, m], RK[_SN, m] = math.cos(RK[_ANG, m]), math.sin(RK[_ANG, m])
            for m in range(nm):
                w1, w2, w3, w4 = A[_W, m], A[_W + 1, m], A[_W + 2, m], A[_W + 3, m]
                b1, b2, b3, b4 = RK[_RB, m], RK[_RB + 1, m], RK[_RB + 2, m], RK[_RB + 3, m]
                a21, a22, a23, a24 = _acc_m(ET, m, b1, b2, b3, b4, UA[0, m], UA[1, m], UA[2, m], UA[3, m],
                                            ENV[3, m], ENV[4, m], ENV[5, m])
                v21, v22, v23 = _vel_m(ET, m, b1, b2, b3, b4, RK[_CS, m], RK[_SN, m])
                RK[_A2, m], RK[_A2 + 1, m], RK[_A2 + 2, m], RK[_A2 + 3, m] = a21, a22, a23, a24
                RK[_V2, m], RK[_V2 + 1, m], RK[_V2 + 2, m] = v21, v22, v23
                RK[_RC, m], RK[_RC + 1, m] = w1 + hh * a21, w2 + hh * a22
                RK[_RC + 2, m], RK[_RC + 3, m] = w3 + hh * a23, w4 + hh * a24
                RK[_ANG, m] = A[_PHI, m] + hh * v23
            for m in range(nm):
                RK[_CS, m], RK[_SN, m] = math.cos(RK[_ANG, m]), math.sin(RK[_ANG, m])
            for m in range(nm):
                w1, w2, w3, w4 = A[_W, m], A[_W + 1, m], A[_W + 2, m], A[_W + 3, m]
                c1_, c2_, c3_, c4_ = RK[_RC, m], RK[_RC + 1, m], RK[_RC + 2, m], RK[_RC + 3, m]
                a31, a32, a33, a34 = _acc_m(ET, m, c1_, c2_, c3_, c4_, UA[0, m], UA[1, m], UA[2, m], UA[3, m],
                                            ENV[3, m], ENV[4, m], ENV[5, m])
                v31, v32, v33 = _vel_m(ET, m, c1_, c2_, c3_, c4_, RK[_CS, m], RK[_SN, m])
                RK[_A3, m], RK[_A3 + 1, m], RK[_A3 + 2, m], RK[_A3 + 3, m] = a31, a32, a33, a34
                RK[_V3, m], RK[_V3 + 1, m], RK[_V3 + 2, m] = v31, v32, v33
                RK[_RD, m], RK[_RD + 1, m] = w1 + h * a31, w2 + h * a32
                RK[_RD + 2, m], RK[_RD + 3, m] = w3 + h * a33, w4 + h * a34
                RK[_ANG, m] = A[_PHI, m] + h * v33
            for m in range(nm):
                RK[_CS, m], RK[_SN, m] = math.cos(RK[_ANG, m]), math.sin(RK[_ANG, m])
            for m in range(nm):
                w1, w2, w3, w4 = A[_W, m], A[_W + 1, m], A[_W + 2, m], A[_W + 3, m]
                d1_, d2_, d3_, d4_ = RK[_RD, m], RK[_RD + 1, m], RK[_RD + 2, m], RK[_RD + 3, m]
                a41, a42, a43, a44 = _acc_m(ET, m, d1_, d2_, d3_, d4_, UA[0, m], UA[1, m], UA[2, m], UA[3, m],
                                            ENV[6, m], ENV[7, m], ENV[8, m])
                v41, v42, v43 = _vel_m(ET, m, d1_, d2_, d3_, d4_, RK[_CS, m], RK[_SN, m])
                b1, b2, b3, b4 = RK[_RB, m], RK[_RB + 1, m], RK[_RB + 2, m], RK[_RB + 3, m]
                c1_, c2_, c3_, c4_ = RK[_RC, m], RK[_RC + 1, m], RK[_RC + 2, m], RK[_RC + 3, m]
                A[_Q, m] = A[_Q, m] + h6 * (w1 + 2.0 * (b1 + c1_) + d1_)
                A[_Q + 1, m] = A[_Q + 1, m] + h6 * (w2 + 2.0 * (b2 + c2_) + d2_)
                A[_Q + 2, m] = A[_Q + 2, m] + h6 * (w3 + 2.0 * (b3 + c3_) + d3_)
                A[_Q + 3, m] = A[_Q + 3, m] + h6 * (w4 + 2.0 * (b4 + c4_) + d4_)
                A[_W, m] = w1 + h6 * (RK[_A1, m] + 2.0 * (RK[_A2, m] + RK[_A3, m]) + a41)
                A[_W + 1, m] = w2 + h6 * (RK[_A1 + 1, m] + 2.0 * (RK[_A2 + 1, m] + RK[_A3 + 1, m]) + a42)
                A[_W + 2, m] = w3 + h6 * (RK[_A1 + 2, m] + 2.0 * (RK[_A2 + 2, m] + RK[_A3 + 2, m]) + a43)
                A[_W + 3, m] = w4 + h6 * (RK[_A1 + 3, m] + 2.0 * (RK[_A2 + 3, m] + RK[_A3 + 3, m]) + a44)
                A[_X, m] = A[_X, m] + h6 * (RK[_V1, m] + 2.0 * (RK[_V2, m] + RK[_V3, m]) + v41)
                A[_Y, m] = A[_Y, m] + h6 * (RK[_V1 + 1, m] + 2.0 * (RK[_V2 + 1, m] + RK[_V3 + 1, m]) + v42)
                A[_PHI, m] = A[_PHI, m] + h6 * (RK[_V1 + 2, m] + 2.0 * (RK[_V2 + 2, m] + RK[_V3 + 2, m]) + v43)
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


_ENGINES: dict[int, Callable[..., None]] = {}


@functools.cache
def _run_src() -> str:
    """run_mmx's source, read at the first engine build, as engine_name reads the files it hashes (inspect's
    tokenising costs ~20 ms, which every import of this module, by every sweep and `sim` command, need not pay)."""
    return inspect.getsource(run_mmx)


_DIGEST_FILES = (Path(__file__), Path(_mm.__file__), Path(_mm.__file__).with_name("compiled.py"),
                 Path(_mm.__file__).parents[2] / "control" / "batch" / "jit.py")


def engine_name(pw: int) -> str:
    """The generated module's name: the sources involved, the layer's width and numba's version, hashed."""
    digest = hashlib.sha256()
    digest.update(_run_src().encode())
    for f in _DIGEST_FILES:
        digest.update(hashlib.sha256(f.read_bytes()).digest())
    digest.update(JIT_DIGEST.encode())
    digest.update(NUMBA_VERSION.encode())
    digest.update(repr(pw).encode())
    return f"mwov_engine_mmx_nnasmc_robust_{digest.hexdigest()[:16]}"


def is_cached(name: str) -> bool:
    return any((cache_dir() / "__pycache__").glob(f"{name}.*.nbi"))


def engine(pw: int = PW) -> Callable[..., None] | None:
    """run_mmx for an RBF layer of `pw` units, cached in the kernel cache and loaded once per process; None
    where it cannot be cached and the width is not this module's own. Call it inside vector_checks()."""
    if pw in _ENGINES:
        return _ENGINES[pw]
    if not HAVE_NUMBA:  # pragma: no cover - run_compiled is not used without numba
        return run_mmx if pw == PW else None
    name = engine_name(pw)
    text = (
        f'"""Generated by {__name__}.engine (do not edit)."""\n'
        "import math\nimport numpy as np\nimport numba\n"
        f"from {__name__.rsplit('.', 1)[0]} import member_major as _mm, member_major_exact as _mmx\n"
        "globals().update({k: v for k, v in vars(_mm).items() if not k.startswith('__')})\n"
        "globals().update({k: v for k, v in vars(_mmx).items() if not k.startswith('__')})\n"
        f"PW = {pw!r}\n\n\n"
        f"{_run_src()}\n\nrun = numba.njit(cache=True, error_model='numpy')(run_mmx)\n"
    )
    try:
        if not is_cached(name):
            sys.stderr.write(f"compiling the member-major exact engine (nnasmc-robust) once: ~45 s of one core; "
                             f"cached in {cache_dir()}\n")
            sys.stderr.flush()
        fn = load_generated(name, text).run
    except OSError:  # no writable cache: compiled in memory, in this process only (this module's width only)
        if pw != PW:
            return None
        import numba

        fn = numba.njit(error_model="numpy")(run_mmx)
    _ENGINES[pw] = fn
    return fn


def supports(kernel: Any, P: np.ndarray, e: np.ndarray) -> bool:
    """Whether run_mmx computes these members: robust NNASMC's exact step, one RBF width and one fused mode
    across the chunk, no wheel friction, delays 0..3."""
    from mwov_hil.control.batch import nnasmc_robust

    if kernel.step is not nnasmc_robust._step or len(P) == 0:
        return False
    if np.any(e[:, FR_ON] != 0.0):
        return False
    for c in (_PW, _MMF, _DOT):
        if np.any(P[:, c] != P[0, c]):
            return False
    return bool(np.all(e[:, DELAY] <= 3) and np.all(e[:, ACT_DELAY] <= 3))


def run_member_major_exact(scenarios: Any, stacks: Any, kernel: Any, has_nn: bool) -> list[dict[str, Any]] | None:
    """The members' metrics by run_mmx, or None where it does not apply (the caller runs the one-member
    exact engine)."""
    from mwov_hil.metrics.table import SETTLE_S
    from mwov_hil.sim.batch.compiled import metrics_from, pack
    from mwov_hil.sim.runner import DIVERGE_M

    P, S0 = kernel.pack([st.inner for st in stacks])
    pk = pack(scenarios, stacks)
    if not supports(kernel, P, pk["e"]):
        return None
    run = engine(int(P[0, _PW]))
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
