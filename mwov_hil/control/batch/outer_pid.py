"""Batched control.outer_pid.OuterPID: world-frame pose PID with feed-forward, limits, anti-windup."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

import mwov_hil.libm as libm
from mwov_hil.control.batch.base import Arr, Batched
from mwov_hil.control.batch.pymath import py_hypot, wrap_angle
from mwov_hil.control.outer_pid import OuterPID

Triple = tuple[Any, Any, Any]


class BatchOuterPID(Batched):
    """Member j equals `OuterPID` j (same gains, limits and integrator logic)."""

    def __init__(self, members: Sequence[OuterPID]) -> None:
        self.n = len(members)
        for i, ax in enumerate("xyp"):
            self.shared(f"kp_{ax}", [m.g.kp[i] for m in members])
            self.shared(f"ki_{ax}", [m.g.ki[i] for m in members])
            self.shared(f"kd_{ax}", [m.g.kd[i] for m in members])
        for name in ("v_max_m_s", "w_max_rad_s", "i_max", "i_zone"):
            self.shared(name, [getattr(m.g, name) for m in members])
        self.shared("dt", [m.dt for m in members])
        self.shared("inv_r", [m.inv_r for m in members])
        self.shared("lw", [m.lw for m in members])
        self.state(integ=np.array([m.integ for m in members], dtype=float).T.copy())  # (3, N)

    def update(self, ref: tuple[Triple, Triple, Triple], pose: Triple, vel_w: Triple) -> tuple[Arr, Arr]:
        """Same arguments as OuterPID.update, as floats or (N,) arrays; returns (q_d', q_d'') (4, N)."""
        (rx, ry, rp), (vx, vy, vp), (ax, ay, ap) = ref
        ex, ey, ep = rx - pose[0], ry - pose[1], wrap_angle(rp - pose[2])
        I0, I1, I2 = self.integ
        c0 = vx + self.kp_x * ex + self.ki_x * I0 + self.kd_x * (vx - vel_w[0])
        c1 = vy + self.kp_y * ey + self.ki_y * I1 + self.kd_y * (vy - vel_w[1])
        c2 = vp + self.kp_p * ep + self.ki_p * I2 + self.kd_p * (vp - vel_w[2])
        vmax, wmax = self.v_max_m_s, self.w_max_rad_s
        speed = py_hypot(c0, c1)
        sat_v = speed > vmax
        if sat_v.any():
            with np.errstate(divide="ignore", invalid="ignore"):
                k = vmax / speed
            c0 = np.where(sat_v, c0 * k, c0)
            c1 = np.where(sat_v, c1 * k, c1)
        sat_w = np.abs(c2) > wmax
        c2 = np.where(sat_w, np.copysign(wmax, c2), c2)
        dt, im, iz = self.dt, self.i_max, self.i_zone
        I0 = np.where(~sat_v & (np.abs(ex) < iz), np.maximum(-im, np.minimum(im, I0 + ex * dt)), I0)
        I1 = np.where(~sat_v & (np.abs(ey) < iz), np.maximum(-im, np.minimum(im, I1 + ey * dt)), I1)
        I2 = np.where(~sat_w & (np.abs(ep) < iz), np.maximum(-im, np.minimum(im, I2 + ep * dt)), I2)
        self.integ = np.stack([I0, I1, I2])
        phi = pose[2]
        c, s = libm.cos(phi), libm.sin(phi)
        bx, by, bw = c * c0 + s * c1, -s * c0 + c * c1, c2
        # feed-forward body acceleration: Rot(-phi) r'' - phi' S v_b
        abx = c * ax + s * ay + bw * by
        aby = -s * ax + c * ay - bw * bx
        abw = ap
        ir, lw = self.inv_r, self.lw
        wd = np.stack(
            [ir * (-bx + by - lw * bw), ir * (bx + by - lw * bw), ir * (-bx + by + lw * bw), ir * (bx + by + lw * bw)]
        )
        ad = np.stack([ir * (-abx + aby - lw * abw), ir * (abx + aby - lw * abw), ir * (-abx + aby + lw * abw),
                       ir * (abx + aby + lw * abw)])
        return wd, ad
