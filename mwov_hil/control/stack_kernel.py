"""ControlStack.step's arithmetic around the inner controller, compiled (control/compiled_stack.py runs it):
odometry (model.kinematics.Odometry, eq 2), the outer PID (control.outer_pid.OuterPID), the wheel
reference's trapezoid and the torque guard (control.guard.TorqueGuard), each written in the order of
the Python code, so that the numbers are its numbers bit for bit (tests/test_control_compiled.py).

The reference itself (the trajectory's sample, the resume ramp's retiming) stays in Python and comes
in as nine numbers: trajectories are any Python object, and it is one call.

`io` is one cycle's numbers, `k` the stack's state and constants (offsets below); both are views of
the compiled controller's one buffer (control/compiled.py).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mwov_hil.control.batch.jit import jit, py_hypot

# --- io: one cycle's numbers ---
IO_Q, IO_W, IO_REF, IO_LIM = 0, 4, 8, 17  # in: wheel angles, speeds, (r, r', r'') 9, the guard's limit
IO_QD, IO_WD, IO_AD = 18, 22, 26  # the wheel reference q_d, q_d', q_d'' (kept: q_d integrates q_d')
IO_U, IO_SF = 30, 34  # out: the torques after the guard; s (4) and f_hat (4)
IO_OUT = 42  # out: pose (3), the outer loop's error (3), guard ok, wheels clamped, nn_active
IO_TMP = 51  # the inner kernel's scratch (64)
IO_N = IO_TMP + 64

# --- k: the stack's state and constants ---
K_LATCHED, K_HAS_QD, K_X, K_Y, K_PHI, K_QPREV, K_INTEG = 0, 1, 2, 3, 4, 5, 9
K_ODO_R4, K_ODO_K, K_R4, K_R4K, K_KP, K_KI, K_KD = 12, 13, 14, 15, 16, 19, 22
K_VMAX, K_WMAX, K_IMAX, K_IZONE, K_ODT, K_INVR, K_LW, K_DT = 25, 26, 27, 28, 29, 30, 31, 32
K_N = 33


def constants(st: Any) -> list[tuple[int, float]]:
    """(offset, value) of a ControlStack's constants in `k`."""
    odom, outer = st.odom, st.outer
    g = outer.g
    out = [(K_ODO_R4, odom._r4), (K_ODO_K, odom._k), (K_R4, st._r4), (K_R4K, st._r4k),
           (K_VMAX, g.v_max_m_s), (K_WMAX, g.w_max_rad_s), (K_IMAX, g.i_max), (K_IZONE, g.i_zone),
           (K_ODT, outer.dt), (K_INVR, outer.inv_r), (K_LW, outer.lw), (K_DT, st.dt)]
    for i in range(3):
        out += [(K_KP + i, g.kp[i]), (K_KI + i, g.ki[i]), (K_KD + i, g.kd[i])]
    return [(o, float(v)) for o, v in out]


@jit
def _clamp_py(v: float, im: float) -> float:
    """max(-im, min(im, v)) with Python's builtins (the first argument wins a tie or a NaN)."""
    m = v if v < im else im
    return m if m > -im else -im


@jit
def stack_pre(k: np.ndarray, io: np.ndarray) -> None:
    """ControlStack.step up to the inner controller: the odometry, the body speed in the world frame, the
    outer PID and the wheel reference; writes the pose and the outer error to io[IO_OUT:], q_d, q_d', q_d''."""
    q = io[IO_Q:IO_Q + 4]
    # --- Odometry.update ---
    if k[K_LATCHED] == 0.0:  # the first call only latches q
        k[K_LATCHED] = 1.0
        for i in range(4):
            k[K_QPREV + i] = q[i]
    else:
        d1, d2 = q[0] - k[K_QPREV], q[1] - k[K_QPREV + 1]
        d3, d4 = q[2] - k[K_QPREV + 2], q[3] - k[K_QPREV + 3]
        for i in range(4):
            k[K_QPREV + i] = q[i]
        r4 = k[K_ODO_R4]
        dx_b = r4 * (-d1 + d2 - d3 + d4)
        dy_b = r4 * (d1 + d2 + d3 + d4)
        dphi = r4 * k[K_ODO_K] * (-d1 - d2 + d3 + d4)
        half = 0.5 * dphi
        kk = 1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half
        mid = k[K_PHI] + half
        c, s = kk * math.cos(mid), kk * math.sin(mid)
        k[K_X] += c * dx_b - s * dy_b
        k[K_Y] += s * dx_b + c * dy_b
        k[K_PHI] += dphi
    x, y, phi = k[K_X], k[K_Y], k[K_PHI]
    out = io[IO_OUT:IO_OUT + 9]
    out[0], out[1], out[2] = x, y, phi
    # --- the measured body velocity in the world frame (ControlStack.step) ---
    w1, w2, w3, w4 = io[IO_W], io[IO_W + 1], io[IO_W + 2], io[IO_W + 3]
    r4 = k[K_R4]
    bx, by = r4 * (-w1 + w2 - w3 + w4), r4 * (w1 + w2 + w3 + w4)
    c, s = math.cos(phi), math.sin(phi)  # (OuterPID.update takes the same two of the same angle)
    vwx, vwy, vwp = c * bx - s * by, s * bx + c * by, k[K_R4K] * (-w1 - w2 + w3 + w4)
    # --- OuterPID.update ---
    ref = io[IO_REF:IO_REF + 9]
    rx, ry, rp, vx, vy, vp, ax, ay, ap = ref[0], ref[1], ref[2], ref[3], ref[4], ref[5], ref[6], ref[7], ref[8]
    ex, ey = rx - x, ry - y
    e = rp - phi
    ep = math.atan2(math.sin(e), math.cos(e))  # wrap_angle
    out[3], out[4], out[5] = ex, ey, ep
    i0, i1, i2 = k[K_INTEG], k[K_INTEG + 1], k[K_INTEG + 2]
    c0 = vx + k[K_KP] * ex + k[K_KI] * i0 + k[K_KD] * (vx - vwx)
    c1 = vy + k[K_KP + 1] * ey + k[K_KI + 1] * i1 + k[K_KD + 1] * (vy - vwy)
    c2 = vp + k[K_KP + 2] * ep + k[K_KI + 2] * i2 + k[K_KD + 2] * (vp - vwp)
    vmax, wmax = k[K_VMAX], k[K_WMAX]
    speed = py_hypot(c0, c1)
    sat_v = speed > vmax
    if sat_v:
        kv = vmax / speed
        c0 *= kv
        c1 *= kv
    sat_w = abs(c2) > wmax
    if sat_w:
        c2 = math.copysign(wmax, c2)
    odt, im, iz = k[K_ODT], k[K_IMAX], k[K_IZONE]
    if not sat_v:
        if abs(ex) < iz:
            k[K_INTEG] = _clamp_py(i0 + ex * odt, im)
        if abs(ey) < iz:
            k[K_INTEG + 1] = _clamp_py(i1 + ey * odt, im)
    if not sat_w and abs(ep) < iz:
        k[K_INTEG + 2] = _clamp_py(i2 + ep * odt, im)
    bx, by, bw = c * c0 + s * c1, -s * c0 + c * c1, c2
    # feed-forward body acceleration: Rot(-phi) r'' - phi' S v_b
    abx = c * ax + s * ay + bw * by
    aby = -s * ax + c * ay - bw * bx
    abw = ap
    ir, lw = k[K_INVR], k[K_LW]
    n0, n1 = ir * (-bx + by - lw * bw), ir * (bx + by - lw * bw)
    n2, n3 = ir * (-bx + by + lw * bw), ir * (bx + by + lw * bw)
    ad = io[IO_AD:IO_AD + 4]
    ad[0], ad[1] = ir * (-abx + aby - lw * abw), ir * (abx + aby - lw * abw)
    ad[2], ad[3] = ir * (-abx + aby + lw * abw), ir * (abx + aby + lw * abw)
    # --- the wheel reference: q_d integrates q_d' (trapezoid), from the first measured angles ---
    qd, wd = io[IO_QD:IO_QD + 4], io[IO_WD:IO_WD + 4]
    if k[K_HAS_QD] == 0.0:
        k[K_HAS_QD] = 1.0
        for i in range(4):
            qd[i] = q[i]
    else:
        h = 0.5 * k[K_DT]
        qd[0] = qd[0] + h * (wd[0] + n0)
        qd[1] = qd[1] + h * (wd[1] + n1)
        qd[2] = qd[2] + h * (wd[2] + n2)
        qd[3] = qd[3] + h * (wd[3] + n3)
    wd[0], wd[1], wd[2], wd[3] = n0, n1, n2, n3


@jit
def stack_guard(io: np.ndarray, active: bool) -> None:
    """TorqueGuard.apply on io's torques, in its order (the wheels before a non-finite one are counted
    as clamped); io[IO_OUT + 6] = 1 when the command was finite, io[IO_OUT + 7] the wheels clamped."""
    lim = io[IO_LIM]
    u = io[IO_U:IO_U + 4]
    ok = True
    sat = 0
    for i in range(4):
        v = u[i]
        if not math.isfinite(v):
            ok = False
            break
        if v > lim:
            u[i] = lim
            sat += 1
        elif v < -lim:
            u[i] = -lim
            sat += 1
    if not ok:
        for i in range(4):
            u[i] = 0.0
    io[IO_OUT + 6] = 1.0 if ok else 0.0
    io[IO_OUT + 7] = float(sat)
    io[IO_OUT + 8] = 1.0 if active else 0.0
