"""The compiled batched simulator: each member's whole run in one numba kernel (control/batch/jit.py).

The same loop as sim/batch/runner.py (and sim/runner.py): sensing -> control stack -> metrics row
-> RK4 plant, member by member, with every expression in the scalar code's order, so member j
equals the single run bit for bit. What the kernel cannot recompute in the same way is done once
in Python and passed in:
- the shapes of delta(t) at the plant's own clock (Python's `x ** 2` is libm's pow, which is not
  always x * x);
- references of trajectories without an array form (one table per distinct trajectory);
- each member's Mersenne Twister state, as `random.Random(seed).getstate()` gives it.

Used by `simulate_batch(..., backend="compiled")` when numba is installed and the controller has
a kernel; numpy's `_run` otherwise.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import math
import random
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from mwov_hil.metrics.table import SETTLE_S
from mwov_hil.control.batch.jit import (
    HAVE_NUMBA,
    JIT_DIGEST,
    NUMBA_VERSION,
    SCRATCH,
    code_bytes,
    jit,
    load_generated,
    py_hypot,
)
from mwov_hil.control.batch import fastmath as _fastmath
from mwov_hil.control.batch.fastmath import RESYNC, rot_at, sincos_turn, wrap
from mwov_hil.control.stack import ControlStack
from mwov_hil.model.plant import Plant
from mwov_hil.model.uncertainty import Uncertainty
from mwov_hil.scenarios.scenario import Scenario
from mwov_hil.sim.batch.plant import _delta_kind
from mwov_hil.sim.runner import DIVERGE_M
from mwov_hil.trajectories.circle_spin import CircleSpin
from mwov_hil.trajectories.lemniscate import Lemniscate
from mwov_hil.trajectories.s_curve import SCurve

# --- per-member environment columns (E) ---
MINV = 0  # 16, row-major inverse of the true inertia matrix
D, M, R4, R4K, LIM, COR = 16, 17, 18, 19, 20, 21
AMP, FREQ, PHASE = 22, 23, 24
UKIND, USTART, UEND, USCALE, UMG, UFG, UADD = 25, 26, 27, 28, 29, 30, 31  # UKIND: -1 none, else a shape index
X0, Y0, PHI0 = 32, 33, 34
ALSB, SLSB, TLSB, SR_ON, SR_LO, SR_HI, TR_ON, TR_LO, TR_HI, ANOISE, SNOISE, DELAY = range(35, 47)
ODO_R4, ODO_K, ST_R4, ST_R4K, GLIM = 47, 48, 49, 50, 51
KP, KI, KD = 52, 55, 58  # 3 each
VMAX, WMAX, IMAX, IZONE, ODT, INVR, LW = 61, 62, 63, 64, 65, 66, 67
RKIND, RP, RTAB, STEPS = 68, 69, 73, 74  # RKIND: 0 table, 1 lemniscate, 2 s-curve, 3 circle-spin; RP: 4
STEP_NM, STEP_AT = 75, 76  # the disturbance's step
FR_ON, FC, FINV, FAR, FN = 77, 78, 79, 80, 81  # WheelFriction (FR_ON: active)
ACT_DELAY = 82  # actuation delay in periods
NE = 83

#: the arithmetic of run_members: False, the scalar code's, bit for bit; True (`--math fast`), the
#: same quantities by the cheaper algebra of control/batch/fastmath.py. A compile-time constant
#: of each generated engine (engine_for), so the exact engine carries none of the fast branches.
FAST = False

# --- metrics out (OUT) ---
O_SX, O_SY, O_SP, O_SXA, O_SYA, O_SPA, O_SW, O_ST, O_SC, O_NN = range(10)
O_MPOS, O_MX, O_MY, O_MP, O_MPOSA = range(10, 15)
O_ROWS, O_LATE, O_LAST_T, O_DIV, O_FAULTS = range(15, 20)
NOUT = 20
#: trace columns (one member's rows): sim.runner.COLS t .. u4 (30), nn_active, faults so far, s (4), f_hat (4)
TRACE_COLS = 40


def _ukind_key(u: Uncertainty) -> tuple[str, str] | None:
    if u.kind == "none":
        return None
    return (u.kind, u.gauss_form if u.kind == "case2" else "")


def pack(scenarios: Sequence[Scenario], stacks: Sequence[ControlStack]) -> dict[str, Any]:
    """Everything the kernel needs, as arrays. All members share dt and the plant substeps."""
    n = len(scenarios)
    dt = scenarios[0].dt
    sub = scenarios[0].plant.substeps
    e = np.zeros((n, NE))
    kinds: dict[tuple[str, str], Uncertainty] = {}
    tables: list[np.ndarray] = []
    table_of: dict[str, int] = {}
    steps_max = max(sc.steps for sc in scenarios)
    for j, (sc, st) in enumerate(zip(scenarios, stacks)):
        pl = Plant(sc.plant, sc.start_pose)
        r = e[j]
        r[MINV:MINV + 16] = np.asarray(pl._minv).ravel()
        r[D], r[M], r[R4], r[R4K], r[LIM], r[COR] = pl._d, pl._m, pl._r4, pl._r4k, pl._lim, float(pl._cor)
        dist, unc = sc.plant.disturbance, sc.plant.uncertainty
        r[AMP], r[FREQ], r[PHASE] = dist.amplitude_nm, dist.frequency_rad_s, dist.phase_rad
        r[STEP_NM], r[STEP_AT] = dist.step_nm, dist.step_at_s
        fr = sc.plant.friction
        r[FR_ON], r[FC], r[FINV] = float(fr.active), fr.coulomb_nm, 1.0 / fr.coulomb_speed_rad_s
        r[FAR], r[FN] = fr.ripple_nm, float(fr.ripple_per_rev)
        r[ACT_DELAY] = float(sc.sensing.actuation_delay_samples)
        key = _ukind_key(unc)
        if key is not None:
            kinds.setdefault(key, unc)
        r[UKIND] = -1.0 if key is None else float(list(kinds).index(key))
        r[USTART], r[UEND], r[USCALE] = unc.start_s, unc.end_s, unc.scale
        r[UMG], r[UFG], r[UADD] = unc.mass_gain, unc.friction_gain, unc.additive_nm
        r[X0], r[Y0], r[PHI0] = (float(v) for v in sc.start_pose)
        s = sc.sensing
        r[ALSB], r[SLSB], r[TLSB] = s.angle_lsb_rad, s.speed_lsb_rad_s, s.torque_lsb_nm
        if s.speed_range_rad_s is not None:
            r[SR_ON], r[SR_LO], r[SR_HI] = 1.0, s.speed_range_rad_s[0], s.speed_range_rad_s[1]
        if s.torque_range_nm is not None:
            r[TR_ON], r[TR_LO], r[TR_HI] = 1.0, s.torque_range_nm[0], s.torque_range_nm[1]
        r[ANOISE], r[SNOISE], r[DELAY] = s.angle_noise_rad, s.speed_noise_rad_s, float(s.delay_samples)
        r[ODO_R4], r[ODO_K], r[ST_R4], r[ST_R4K], r[GLIM] = st.odom._r4, st.odom._k, st._r4, st._r4k, st.guard.limit
        g = st.outer.g
        r[KP:KP + 3], r[KI:KI + 3], r[KD:KD + 3] = g.kp, g.ki, g.kd
        r[VMAX], r[WMAX], r[IMAX], r[IZONE] = g.v_max_m_s, g.w_max_rad_s, g.i_max, g.i_zone
        r[ODT], r[INVR], r[LW] = st.outer.dt, st.outer.inv_r, st.outer.lw
        tr = st.traj
        if type(tr) is Lemniscate:
            r[RKIND], r[RP:RP + 4] = 1.0, (tr.ax, tr.ay, tr.w, tr.phi)
        elif type(tr) is SCurve:
            r[RKIND], r[RP:RP + 2] = 2.0, (tr.v, tr.phi)
        elif type(tr) is CircleSpin:
            r[RKIND], r[RP:RP + 3] = 3.0, (tr.r, tr.w, tr.pr)
        else:  # one table per distinct trajectory, from its own sample()
            tk = f"{type(tr).__qualname__}:{sorted(vars(tr).items())!r}"
            if tk not in table_of:
                table_of[tk] = len(tables)
                tab = np.empty((steps_max, 9))
                for k in range(steps_max):
                    a, b, c = tr.sample(k * dt)
                    tab[k] = (*a, *b, *c)
                tables.append(tab)
            r[RKIND], r[RTAB] = 0.0, float(table_of[tk])
        r[STEPS] = float(sc.steps)
    # the plant clock and delta's shapes on it: t_0, then per substep t + h/2 and t + h
    h = dt / sub
    hh = 0.5 * h
    nt = steps_max * sub
    times = np.empty((nt + 1, 2))  # [i, 0] = t_i + h/2, [i, 1] = t_i + h; t_i = times[i - 1, 1] (t_0 = 0)
    t = 0.0
    for i in range(nt):
        times[i, 0], times[i, 1] = t + hh, t + h
        t += h
    times[nt] = (t + hh, t + h)
    shapes = np.zeros((max(len(kinds), 1), nt + 1, 3))  # [kind, i, (at t_i, t_i + h/2, t_i + h)]
    clock = np.concatenate([[0.0], times[:, 1]])  # t_i, the plant clock as Plant.step advances it
    for ki, key in enumerate(kinds):
        u = kinds[key]
        sel = e[:, UKIND] == ki  # only inside the members' windows is the shape ever used
        lo, hi = float(e[sel, USTART].min()), float(e[sel, UEND].max())
        for i in map(int, np.flatnonzero((clock[: nt + 1] + h >= lo) & (clock[: nt + 1] <= hi))):
            t = float(clock[i])
            shapes[ki, i] = (_delta_kind(u, t), _delta_kind(u, t + hh), _delta_kind(u, t + h))
    mt = np.zeros((n, 627), dtype=np.int64)  # 624 words, index, has_gauss_next, (gauss_next in G)
    gn = np.zeros(n)
    for j, sc in enumerate(scenarios):
        if sc.sensing.noisy:
            state = random.Random(sc.sensing.seed).getstate()
            mt[j, :625] = state[1]
            if state[2] is not None:
                mt[j, 625], gn[j] = 1, state[2]
    tab = np.stack(tables) if tables else np.zeros((1, 1, 9))
    return {"e": e, "times": times, "shapes": shapes, "mt": mt, "gn": gn, "tables": tab, "dt": dt, "sub": sub}


@jit
def _genrand(mt: np.ndarray) -> int:
    """MT19937 genrand_uint32 (CPython's _randommodule.c) on 624 words + index mt[624].

    The refill is the reference's loop split where its indices wrap (kk + 397 at 227, kk + 1 at
    623), as the C reference writes it: the same words in the same order without a `% 624` per
    word, and the twist's odd bit as a mask instead of a branch (4.6 -> 3.5 ns a draw)."""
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
    y = mt[mt[624]]
    mt[624] += 1
    y ^= y >> 11
    y ^= (y << 7) & 0x9D2C5680
    y ^= (y << 15) & 0xEFC60000
    y ^= y >> 18
    return y & 0xFFFFFFFF


@jit
def _random(mt: np.ndarray) -> float:
    a = _genrand(mt) >> 5
    b = _genrand(mt) >> 6
    return (a * 67108864.0 + b) * (1.0 / 9007199254740992.0)


@jit
def _gauss(mt: np.ndarray, gn: np.ndarray, j: int, sigma: float) -> float:
    """random.gauss(0.0, sigma), with its cached second value."""
    if mt[625] == 1:
        z = gn[j]
        mt[625] = 0
    else:
        x2pi = _random(mt) * (2.0 * math.pi)
        g2rad = math.sqrt(-2.0 * math.log(1.0 - _random(mt)))
        z = math.cos(x2pi) * g2rad
        gn[j] = math.sin(x2pi) * g2rad
        mt[625] = 1
    return 0.0 + z * sigma


@jit
def _gauss_fast(mt: np.ndarray, gn: np.ndarray, j: int, sigma: float) -> float:
    """_gauss with the angle's cosine and sine from one reduction (fastmath.sincos_turn): the same
    random numbers, the same values to an ulp."""
    if mt[625] == 1:
        z = gn[j]
        mt[625] = 0
    else:
        u = _random(mt)
        g2rad = math.sqrt(-2.0 * math.log(1.0 - _random(mt)))
        c, s = sincos_turn(u)
        z = c * g2rad
        gn[j] = s * g2rad
        mt[625] = 1
    return 0.0 + z * sigma


@jit
def _quant(x: float, lsb: float, on: float, lo: float, hi: float) -> float:
    """model.sensing.quantise."""
    if on == 1.0:
        x = lo if x < lo else (hi if x > hi else x)
    return np.rint(x / lsb) * lsb if lsb > 0 else x


@jit
def _env(r: np.ndarray, t: float, shape: float, out: np.ndarray) -> None:
    """Plant._env: (tau, 1 + delta_M, friction) at time t; `shape` is delta's kind shape at t."""
    _env_s(r, t, math.sin(r[FREQ] * t + r[PHASE]) if r[AMP] != 0.0 else 0.0, shape, out)


@jit
def _env_s(r: np.ndarray, t: float, sn: float, shape: float, out: np.ndarray) -> None:
    """_env with sn = sin(freq t + phase) of the disturbance given."""
    delta = 0.0
    if r[UKIND] >= 0 and not (t < r[USTART] or t > r[UEND]):
        delta = r[USCALE] * shape
    step = r[STEP_NM] if (r[STEP_NM] != 0.0 and t >= r[STEP_AT]) else 0.0  # Disturbance.torque_nm
    tau = step if r[AMP] == 0.0 else r[AMP] * sn + step
    out[0] = tau + r[UADD] * delta
    out[1] = 1.0 + r[UMG] * delta
    out[2] = r[D] * (1.0 + r[UFG] * delta)


@jit
def _fric(r: np.ndarray, i: int, q: float, w: float) -> float:
    """WheelFriction.torques for wheel i: fc tanh(w / v) + ar sin(n q + i pi/2)."""
    return r[FC] * math.tanh(w * r[FINV]) + r[FAR] * math.sin(r[FN] * q + i * (0.5 * math.pi))


@jit
def _acc(r: np.ndarray, w1: float, w2: float, w3: float, w4: float, u: np.ndarray, env: np.ndarray,
         out: np.ndarray, q1: float, q2: float, q3: float, q4: float) -> None:
    """Plant._acc; with friction on, the state-dependent torques at wheel angles q."""
    tau, gm, d = env[0], env[1], env[2]
    r1 = u[0] - tau - d * w1
    r2 = u[1] - tau - d * w2
    r3 = u[2] - tau - d * w3
    r4_ = u[3] - tau - d * w4
    if r[FR_ON] == 1.0:
        r1 -= _fric(r, 0, q1, w1)
        r2 -= _fric(r, 1, q2, w2)
        r3 -= _fric(r, 2, q3, w3)
        r4_ -= _fric(r, 3, q4, w4)
    if r[COR] == 1.0:  # body-frame rotation term c = J2^T [-m vw vy, m vw vx, 0]
        r4 = r[R4]
        vx = r4 * (-w1 + w2 - w3 + w4)
        vy = r4 * (w1 + w2 + w3 + w4)
        vw = r[R4K] * (-w1 - w2 + w3 + w4)
        fx = -r[M] * gm * vw * vy
        fy = r[M] * gm * vw * vx
        a, b = r4 * (-fx + fy), r4 * (fx + fy)
        r1 -= a
        r2 -= b
        r3 -= a
        r4_ -= b
    inv = 1.0 / gm
    for i in range(4):
        o = MINV + 4 * i
        out[i] = inv * (r[o] * r1 + r[o + 1] * r2 + r[o + 2] * r3 + r[o + 3] * r4_)


@jit
def _vel(r: np.ndarray, w1: float, w2: float, w3: float, w4: float, phi: float, out: np.ndarray) -> None:
    _vel_cs(r, w1, w2, w3, w4, math.cos(phi), math.sin(phi), out)


@jit
def _vel_cs(r: np.ndarray, w1: float, w2: float, w3: float, w4: float, c: float, s: float, out: np.ndarray) -> None:
    """_vel with c, s = cos(phi), sin(phi) given."""
    r4 = r[R4]
    vx = r4 * (-w1 + w2 - w3 + w4)
    vy = r4 * (w1 + w2 + w3 + w4)
    out[0] = c * vx - s * vy
    out[1] = s * vx + c * vy
    out[2] = r[R4K] * (-w1 - w2 + w3 + w4)


@jit
def _ref(r: np.ndarray, tables: np.ndarray, k: int, t: float, out: np.ndarray) -> None:
    kind = r[RKIND]
    if kind == 1.0:  # Lemniscate.sample
        w = r[RP + 2]
        _ref_sc(r, t, math.sin(w * t), math.cos(w * t), math.sin(2 * w * t), math.cos(2 * w * t), out)
    elif kind == 2.0:  # SCurve.sample
        x = r[RP] * t
        _ref_sc(r, t, math.sin(0.5 * x), math.cos(0.5 * x), 0.0, 0.0, out)
    elif kind == 3.0:  # CircleSpin.sample
        w = r[RP + 1]
        _ref_sc(r, t, math.sin(w * t), math.cos(w * t), 0.0, 0.0, out)
    else:
        tab = tables[int(r[RTAB])]
        for i in range(9):
            out[i] = tab[k, i]


@jit
def _ref_sc(r: np.ndarray, t: float, s1: float, c1: float, s2: float, c2: float, out: np.ndarray) -> None:
    """The closed-form references from the sines and cosines of their phase: w t and 2 w t
    (lemniscate), v t / 2 (s-curve), w t (circle-spin)."""
    kind = r[RKIND]
    if kind == 1.0:
        ax, ay, w, phi = r[RP], r[RP + 1], r[RP + 2], r[RP + 3]
        out[0], out[1], out[2] = ax * s1, ay * s2, phi
        out[3], out[4], out[5] = ax * w * c1, 2 * ay * w * c2, 0.0
        out[6], out[7], out[8] = -ax * w * w * s1, -4 * ay * w * w * s2, 0.0
    elif kind == 2.0:
        v, phi = r[RP], r[RP + 1]
        x = v * t
        out[0], out[1], out[2] = x, s1 + 0.5 * x + 1.0, phi
        out[3], out[4], out[5] = v, (0.5 * c1 + 0.5) * v, 0.0
        out[6], out[7], out[8] = 0.0, -0.25 * s1 * v * v, 0.0
    else:
        rr, w, pr = r[RP], r[RP + 1], r[RP + 2]
        s, c = s1, c1
        out[0], out[1], out[2] = rr * s, rr * (1.0 - c), pr * t
        out[3], out[4], out[5] = rr * w * c, rr * w * s, pr
        out[6], out[7], out[8] = -rr * w * w * s, rr * w * w * c, 0.0


def run_members(step: Any, reset: Any, P: np.ndarray, S: np.ndarray, E: np.ndarray, times: np.ndarray,
                shapes: np.ndarray, MT: np.ndarray, GN: np.ndarray, tables: np.ndarray, dt: float, sub: int,
                settle: float, diverge: float, OUT: np.ndarray, trace: np.ndarray, strace: np.ndarray) -> None:
    """Run every member to its end or divergence; metric sums into OUT, rows into trace and the
    controller state after each step into strace (if sized: for a single member)."""
    n = E.shape[0]
    do_trace = trace.shape[0] > 0
    h = dt / sub
    hh, h6 = 0.5 * h, h / 6.0
    for j in range(n):
        r = E[j]
        p = P[j]
        st = S[j]
        mt = MT[j]
        out = OUT[j]
        steps = int(r[STEPS])
        # plant
        q = np.zeros(4)
        w = np.zeros(4)
        x, y, phi = r[X0], r[Y0], r[PHI0]
        ua = np.zeros(4)
        env0, envm, env1 = np.empty(3), np.empty(3), np.empty(3)
        a1, a2, a3, a4 = np.empty(4), np.empty(4), np.empty(4), np.empty(4)
        v1, v2, v3, v4 = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
        ti = 0  # index of the plant clock in `times`
        t_pl = 0.0
        # sensors
        qn, wn, qm, wm = np.empty(4), np.empty(4), np.empty(4), np.empty(4)
        hist_q, hist_w, hist_u = np.zeros((4, 4)), np.zeros((4, 4)), np.zeros((4, 4))
        uq = np.zeros(4)
        delay = int(r[DELAY])
        adel = int(r[ACT_DELAY])
        # odometry, outer loop, stack
        ox, oy, ophi = r[X0], r[Y0], r[PHI0]
        qprev = np.zeros(4)
        integ = np.zeros(3)
        qd, wd, ad = np.zeros(4), np.zeros(4), np.zeros(4)
        wd_old = np.zeros(4)
        ref = np.empty(9)
        u, sf, tmp = np.empty(4), np.empty(8), np.empty(SCRATCH)
        faults = 0
        # metrics
        sx = sy = sp = sxa = sya = spa = swh = sto = sch = nn = 0.0
        mpos = mx = my = mp = mposa = -np.inf
        late = 0
        u_prev = np.zeros(4)
        diverged = 0.0
        rows = 0
        last_t = 0.0
        # --math fast: the plant heading's recurrence (it moves only the true pose, which no sensor reads)
        pc, ps = math.cos(phi), math.sin(phi)
        for k in range(steps):
            t = k * dt
            tx, ty, tphi = x, y, phi  # true pose at t_k
            # --- SensorChain.measure ---
            for i in range(4):
                qn[i] = q[i]
                wn[i] = w[i]
            if r[ANOISE] > 0:
                for i in range(4):
                    qn[i] = qn[i] + (_gauss_fast(mt, GN, j, r[ANOISE]) if FAST else _gauss(mt, GN, j, r[ANOISE]))
            if r[SNOISE] > 0:
                for i in range(4):
                    wn[i] = wn[i] + (_gauss_fast(mt, GN, j, r[SNOISE]) if FAST else _gauss(mt, GN, j, r[SNOISE]))
            for i in range(4):
                qm[i] = _quant(qn[i], r[ALSB], 0.0, 0.0, 0.0)
                wm[i] = _quant(wn[i], r[SLSB], r[SR_ON], r[SR_LO], r[SR_HI])
            if delay > 0:
                slot = k % 4
                src = (k - delay if k > delay else 0) % 4
                for i in range(4):
                    hist_q[slot, i] = qm[i]
                    hist_w[slot, i] = wm[i]
                for i in range(4):
                    qm[i] = hist_q[src, i]
                    wm[i] = hist_w[src, i]
            # --- ControlStack.step: Odometry.update ---
            # The stack (odometry, reference, outer PID) stays libm under FAST too: the wheel reference
            # q_d integrates w_d and the NN's weights integrate s, so a rounding difference here grows
            # with the run instead of staying at an ulp (with recurrences here: 2.4e-10 Nm in the torques
            # after 3 s, and in 1 of 1,000 runs a torque then rounded to the other side of its wire's
            # half-LSB, after which the run is another run; docs/sweeps.md). Fast stays out of that chain.
            if k == 0:
                for i in range(4):
                    qprev[i] = qm[i]
            else:
                d1, d2, d3, d4 = qm[0] - qprev[0], qm[1] - qprev[1], qm[2] - qprev[2], qm[3] - qprev[3]
                for i in range(4):
                    qprev[i] = qm[i]
                o4 = r[ODO_R4]
                dx_b = o4 * (-d1 + d2 - d3 + d4)
                dy_b = o4 * (d1 + d2 + d3 + d4)
                dphi = o4 * r[ODO_K] * (-d1 - d2 + d3 + d4)
                half = 0.5 * dphi
                kk = 1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half
                mid = ophi + half
                c, s = kk * math.cos(mid), kk * math.sin(mid)
                ox += c * dx_b - s * dy_b
                oy += s * dx_b + c * dy_b
                ophi += dphi
            w1, w2, w3, w4 = wm[0], wm[1], wm[2], wm[3]
            r4 = r[ST_R4]
            bx, by = r4 * (-w1 + w2 - w3 + w4), r4 * (w1 + w2 + w3 + w4)
            cph, sph = math.cos(ophi), math.sin(ophi)  # the outer loop's Rot(-phi) takes the same two
            vwx, vwy, vwp = cph * bx - sph * by, sph * bx + cph * by, r[ST_R4K] * (-w1 - w2 + w3 + w4)
            _ref(r, tables, k, t, ref)
            # --- OuterPID.update ---
            a = ref[2] - ophi
            ex, ey, ep = ref[0] - ox, ref[1] - oy, math.atan2(math.sin(a), math.cos(a))
            c0 = ref[3] + r[KP] * ex + r[KI] * integ[0] + r[KD] * (ref[3] - vwx)
            c1 = ref[4] + r[KP + 1] * ey + r[KI + 1] * integ[1] + r[KD + 1] * (ref[4] - vwy)
            c2 = ref[5] + r[KP + 2] * ep + r[KI + 2] * integ[2] + r[KD + 2] * (ref[5] - vwp)
            speed = py_hypot(c0, c1)
            sat_v = speed > r[VMAX]
            if sat_v:
                kv = r[VMAX] / speed
                c0 *= kv
                c1 *= kv
            sat_w = abs(c2) > r[WMAX]
            if sat_w:
                c2 = math.copysign(r[WMAX], c2)
            odt, im, iz = r[ODT], r[IMAX], r[IZONE]
            if not sat_v:
                if abs(ex) < iz:
                    integ[0] = max(-im, min(im, integ[0] + ex * odt))
                if abs(ey) < iz:
                    integ[1] = max(-im, min(im, integ[1] + ey * odt))
            if not sat_w and abs(ep) < iz:
                integ[2] = max(-im, min(im, integ[2] + ep * odt))
            c, s = cph, sph
            bx, by, bw = c * c0 + s * c1, -s * c0 + c * c1, c2
            abx = c * ref[6] + s * ref[7] + bw * by
            aby = -s * ref[6] + c * ref[7] - bw * bx
            abw = ref[8]
            ir, lw = r[INVR], r[LW]
            wd_old[0], wd_old[1], wd_old[2], wd_old[3] = wd[0], wd[1], wd[2], wd[3]
            wd[0], wd[1] = ir * (-bx + by - lw * bw), ir * (bx + by - lw * bw)
            wd[2], wd[3] = ir * (-bx + by + lw * bw), ir * (bx + by + lw * bw)
            ad[0], ad[1] = ir * (-abx + aby - lw * abw), ir * (abx + aby - lw * abw)
            ad[2], ad[3] = ir * (-abx + aby + lw * abw), ir * (abx + aby + lw * abw)
            if k == 0:
                for i in range(4):
                    qd[i] = qm[i]
            else:
                hq = 0.5 * dt
                for i in range(4):
                    qd[i] = qd[i] + hq * (wd_old[i] + wd[i])
            active = step(p, st, qm, wm, qd, wd, ad, u, sf, tmp)
            # --- TorqueGuard.apply ---
            ok = True
            for i in range(4):
                if not math.isfinite(u[i]):
                    ok = False
            lim = r[GLIM]
            if ok:
                for i in range(4):
                    v = u[i]
                    u[i] = lim if v > lim else (-lim if v < -lim else v)
            else:
                for i in range(4):
                    u[i] = 0.0
                faults += 1
                reset(p, st)
            # --- the row's metrics (metrics.table.compute_metrics, accumulated) ---
            mex, mey = ref[0] - tx, ref[1] - ty
            am = ref[2] - tphi
            mep = wrap(am) if FAST else math.atan2(math.sin(am), math.cos(am))
            epos = math.sqrt(mex * mex + mey * mey) if FAST else math.hypot(mex, mey)
            sxa += mex * mex
            sya += mey * mey
            spa += mep * mep
            mposa = max(mposa, epos)
            if t >= settle and late == 0:
                sx = sy = sp = swh = 0.0
                mpos = mx = my = mp = -np.inf
            if t >= settle:
                late += 1
            sx += mex * mex
            sy += mey * mey
            sp += mep * mep
            mpos = max(mpos, epos)
            mx = max(mx, abs(mex))
            my = max(my, abs(mey))
            mp = max(mp, abs(mep))
            # per step, the four wheels summed first (as numpy's sum over the wheel axis), then added
            e0, e1, e2, e3 = wd[0] - wm[0], wd[1] - wm[1], wd[2] - wm[2], wd[3] - wm[3]
            swh += e0 * e0 + e1 * e1 + e2 * e2 + e3 * e3
            sto += u[0] * u[0] + u[1] * u[1] + u[2] * u[2] + u[3] * u[3]
            if rows > 0:
                sch += (abs(u[0] - u_prev[0]) + abs(u[1] - u_prev[1]) + abs(u[2] - u_prev[2])
                        + abs(u[3] - u_prev[3]))
            for i in range(4):
                u_prev[i] = u[i]
            if active:
                nn += 1.0
            if do_trace:
                row = trace[k]
                row[0] = t
                for i in range(3):
                    row[1 + i] = ref[i]
                row[4], row[5], row[6], row[7], row[8], row[9] = ox, oy, ophi, tx, ty, tphi
                for i in range(4):
                    row[10 + i], row[14 + i], row[18 + i], row[22 + i], row[26 + i] = qm[i], wm[i], qd[i], wd[i], u[i]
                row[30] = 1.0 if active else 0.0
                row[31] = faults
                for i in range(8):  # the scalar logs s, f_hat after a fault's reset: zeros
                    row[32 + i] = sf[i] if ok else 0.0
                if strace.shape[0] > 0:
                    for i in range(st.shape[0]):
                        strace[k, i] = st[i]
            rows += 1
            last_t = t
            # --- SensorChain.actuate, then Plant.step (saturate, RK4 over dt) ---
            for i in range(4):
                uq[i] = _quant(u[i], r[TLSB], r[TR_ON], r[TR_LO], r[TR_HI])
            if adel > 0:  # SensorChain.actuate: the line holds adel commands, zeros at first
                hist_u[k % 4, :] = uq
                for i in range(4):
                    uq[i] = hist_u[(k - adel) % 4, i] if k >= adel else 0.0
            for i in range(4):
                v = uq[i]
                if not math.isfinite(v):
                    v = 0.0
                ua[i] = r[LIM] if v > r[LIM] else (-r[LIM] if v < -r[LIM] else v)
            if k == 0 or not FAST:
                _env(r, t_pl, shapes[max(int(r[UKIND]), 0), ti, 0], env0)
            for _ in range(sub):
                # the disturbance stays libm under FAST too: the plant integrates it (twice) into the
                # wheel angles the encoders quantise (see the stack's note above)
                _env(r, times[ti, 0], shapes[max(int(r[UKIND]), 0), ti, 1], envm)
                _env(r, times[ti, 1], shapes[max(int(r[UKIND]), 0), ti, 2], env1)
                if FAST and ti % RESYNC == 0:
                    pc, ps = math.cos(phi), math.sin(phi)
                w1, w2, w3, w4 = w[0], w[1], w[2], w[3]
                q1, q2, q3, q4 = q[0], q[1], q[2], q[3]
                _acc(r, w1, w2, w3, w4, ua, env0, a1, q1, q2, q3, q4)
                if FAST:
                    _vel_cs(r, w1, w2, w3, w4, pc, ps, v1)
                else:
                    _vel(r, w1, w2, w3, w4, phi, v1)
                b1, b2, b3, b4 = w1 + hh * a1[0], w2 + hh * a1[1], w3 + hh * a1[2], w4 + hh * a1[3]
                _acc(r, b1, b2, b3, b4, ua, envm, a2, q1 + hh * w1, q2 + hh * w2, q3 + hh * w3, q4 + hh * w4)
                if FAST:
                    c_, s_ = rot_at(phi, pc, ps, hh * v1[2])
                    _vel_cs(r, b1, b2, b3, b4, c_, s_, v2)
                else:
                    _vel(r, b1, b2, b3, b4, phi + hh * v1[2], v2)
                c1_, c2_, c3_, c4_ = w1 + hh * a2[0], w2 + hh * a2[1], w3 + hh * a2[2], w4 + hh * a2[3]
                _acc(r, c1_, c2_, c3_, c4_, ua, envm, a3, q1 + hh * b1, q2 + hh * b2, q3 + hh * b3, q4 + hh * b4)
                if FAST:
                    c_, s_ = rot_at(phi, pc, ps, hh * v2[2])
                    _vel_cs(r, c1_, c2_, c3_, c4_, c_, s_, v3)
                else:
                    _vel(r, c1_, c2_, c3_, c4_, phi + hh * v2[2], v3)
                d1_, d2_, d3_, d4_ = w1 + h * a3[0], w2 + h * a3[1], w3 + h * a3[2], w4 + h * a3[3]
                _acc(r, d1_, d2_, d3_, d4_, ua, env1, a4, q1 + h * c1_, q2 + h * c2_, q3 + h * c3_, q4 + h * c4_)
                if FAST:
                    c_, s_ = rot_at(phi, pc, ps, h * v3[2])
                    _vel_cs(r, d1_, d2_, d3_, d4_, c_, s_, v4)
                else:
                    _vel(r, d1_, d2_, d3_, d4_, phi + h * v3[2], v4)
                q[0] += h6 * (w1 + 2.0 * (b1 + c1_) + d1_)
                q[1] += h6 * (w2 + 2.0 * (b2 + c2_) + d2_)
                q[2] += h6 * (w3 + 2.0 * (b3 + c3_) + d3_)
                q[3] += h6 * (w4 + 2.0 * (b4 + c4_) + d4_)
                for i in range(4):
                    w[i] += h6 * (a1[i] + 2.0 * (a2[i] + a3[i]) + a4[i])
                x += h6 * (v1[0] + 2.0 * (v2[0] + v3[0]) + v4[0])
                y += h6 * (v1[1] + 2.0 * (v2[1] + v3[1]) + v4[1])
                dp = h6 * (v1[2] + 2.0 * (v2[2] + v3[2]) + v4[2])
                if FAST:
                    pc, ps = rot_at(phi, pc, ps, dp)
                phi += dp
                t_pl = times[ti, 1]
                ti += 1
                env0[0], env0[1], env0[2] = env1[0], env1[1], env1[2]
            if not (abs(mex) + abs(mey) < diverge) or not math.isfinite(w[0] + w[1] + w[2] + w[3]):
                diverged = 1.0
                break
        out[O_SX], out[O_SY], out[O_SP], out[O_SXA], out[O_SYA], out[O_SPA] = sx, sy, sp, sxa, sya, spa
        out[O_SW], out[O_ST], out[O_SC], out[O_NN] = swh, sto, sch, nn
        out[O_MPOS], out[O_MX], out[O_MY], out[O_MP], out[O_MPOSA] = mpos, mx, my, mp, mposa
        out[O_ROWS], out[O_LATE], out[O_LAST_T], out[O_DIV], out[O_FAULTS] = rows, late, last_t, diverged, faults


def metrics_from(out: np.ndarray, has_nn: bool) -> dict[str, Any]:
    """The compute_metrics dict from one member's OUT row."""
    n = int(out[O_ROWS])
    nl = int(out[O_LATE]) or n
    rx, ry = math.sqrt(out[O_SX] / nl), math.sqrt(out[O_SY] / nl)
    rxa, rya = math.sqrt(out[O_SXA] / n), math.sqrt(out[O_SYA] / n)
    m: dict[str, Any] = {
        "rmse_pos_m": math.hypot(rx, ry),
        "rmse_x_m": rx,
        "rmse_y_m": ry,
        "rmse_phi_rad": math.sqrt(out[O_SP] / nl),
        "max_pos_m": float(out[O_MPOS]),
        "max_x_m": float(out[O_MX]),
        "max_y_m": float(out[O_MY]),
        "max_phi_rad": float(out[O_MP]),
        "rmse_x_all_m": rxa,
        "rmse_y_all_m": rya,
        "rmse_phi_all_rad": math.sqrt(out[O_SPA] / n),
        "rmse_pos_all_m": math.hypot(rxa, rya),
        "max_pos_all_m": float(out[O_MPOSA]),
        "rmse_wheel_rad_s": math.sqrt(out[O_SW] / (4 * nl)),
        "rms_torque_nm": math.sqrt(out[O_ST] / (4 * n)),
        "chattering_nm": float(out[O_SC] / (4 * (n - 1))) if n > 1 else 0.0,
        "nn_activity": float(out[O_NN] / n) if has_nn else None,
        "diverged": bool(out[O_DIV] == 1.0),
        "samples": n,
        "error_samples": nl,
        "duration_s": float(out[O_LAST_T]) if n > 1 else 0.0,
    }
    for k, v in list(m.items()):
        if isinstance(v, float) and not math.isfinite(v):
            m[k] = None
    return m


_ENGINES: dict[Any, Callable[..., None]] = {}
_RUN_SRC = inspect.getsource(run_members)  # as imported (see engine_for)
_SELF_DIGEST = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()
FAST_DIGEST = hashlib.sha256(Path(_fastmath.__file__).read_bytes()).hexdigest()


def engine_for(kernel: Any, fast: bool = False) -> Callable[..., None]:
    """run_members compiled with `kernel`'s step and reset bound in, cached on disk; with `fast`,
    FAST = True and the kernel's step_fast (if it has one) in place of step.

    numba does not cache a function that takes another compiled function as an argument (the
    type of the argument is the function itself), which would cost every worker process a fresh
    5-15 s compile per controller. So we write a tiny module per kernel whose `run` is
    run_members' source with step/reset imported as globals, and let numba cache that. The file
    name carries a hash of every source involved, so an edit anywhere compiles afresh.
    """
    step, reset = kernel.step, kernel.reset
    if fast and kernel.step_fast is not None:
        step = kernel.step_fast
    key = (id(step), id(reset), fast)
    if key in _ENGINES:
        return _ENGINES[key]
    if not HAVE_NUMBA:  # plain Python: FAST is this module's (False); the fast step alone still applies
        _ENGINES[key] = functools.partial(run_members, step, reset)
        return _ENGINES[key]
    sfn = getattr(step, "py_func", step)
    rfn = getattr(reset, "py_func", reset)
    # Identify the engine by the code loaded in this process (not by the files on disk, which an
    # edit or an upgrade during a long sweep may have changed): run_members' source as imported,
    # the kernel's compiled code objects, the helpers' module sources as imported.
    digest = hashlib.sha256()
    digest.update(_RUN_SRC.encode())
    digest.update(_SELF_DIGEST.encode())
    digest.update(JIT_DIGEST.encode())
    for f in (sfn, rfn):
        digest.update(code_bytes(f))
    digest.update(NUMBA_VERSION.encode())
    digest.update(FAST_DIGEST.encode())
    digest.update(b"fast" if fast else b"exact")
    body = _RUN_SRC.replace("def run_members(step: Any, reset: Any, ", "def run(", 1)
    name = f"mwov_engine_{sfn.__module__.rsplit('.', 1)[-1]}_{'fast_' if fast else ''}{digest.hexdigest()[:16]}"
    text = (
        f'"""Generated by {__name__}.engine_for for {sfn.__module__} (do not edit)."""\n'
        f"from typing import Any\nimport math\nimport numpy as np\nimport numba\n"
        f"from {__name__} import *  # noqa\n"
        f"from {__name__} import _env, _env_s, _acc, _vel, _vel_cs, _ref, _quant, _gauss, "
        "_gauss_fast, _fric  # noqa\n"
        f"from mwov_hil.control.batch.jit import py_hypot  # noqa\n"
        f"from mwov_hil.control.batch.fastmath import RESYNC, rot_at, wrap  # noqa\n"
        f"from {sfn.__module__} import {sfn.__name__} as step, {rfn.__name__} as reset  # noqa\n"
        f"FAST = {bool(fast)!r}\n\n\n"
        f"{body}\n\nrun = numba.njit(cache=True, error_model='numpy')(run)\n"
    )
    try:
        fn = load_generated(name, text).run
    except OSError:  # no writable cache: compile in memory (every process pays the compile)
        fn = functools.partial(jit(run_members), step, reset)
    _ENGINES[key] = fn
    return fn


def run_compiled(
    scenarios: Sequence[Scenario],
    stacks: Sequence[ControlStack],
    kernel: Any,
    has_nn: bool,
    trace_steps: int = 0,
    state_trace: bool = False,
    fast: bool = False,
) -> tuple[list[dict[str, Any]], Any]:
    """Metrics of each member (and, with trace_steps, the rows of a single member) by the kernel;
    `fast`: by the fast engine (`--math fast`), within the stated tolerance instead of bit for bit.

    Raises KernelUnavailable when the kernel cannot reproduce the scalar arithmetic for these
    members (the caller then uses the numpy backend)."""
    pack_p = kernel.pack_fast if fast and kernel.step_fast is not None and kernel.pack_fast is not None else kernel.pack
    P, S0 = pack_p([st.inner for st in stacks])
    pk = pack(scenarios, stacks)
    S = np.ascontiguousarray(S0.copy())
    out = np.zeros((len(scenarios), NOUT))
    trace = np.zeros((trace_steps, TRACE_COLS))
    strace = np.zeros((trace_steps if state_trace else 0, S.shape[1]))
    engine_for(kernel, fast)(np.ascontiguousarray(P), S, pk["e"], pk["times"], pk["shapes"], pk["mt"], pk["gn"],
                       pk["tables"], pk["dt"], pk["sub"], SETTLE_S, DIVERGE_M, out, trace, strace)
    rows = int(out[0, O_ROWS]) if len(out) == 1 else trace_steps
    if state_trace:
        return [metrics_from(o, has_nn) for o in out], (trace[:rows], strace[:rows], P[0])
    return [metrics_from(o, has_nn) for o in out], trace
