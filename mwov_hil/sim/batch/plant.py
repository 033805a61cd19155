"""Batched model.plant.Plant: N uncertain plants of eq (3)-(5) integrated together by RK4.

Member j equals `Plant(cfgs[j], pose0s[j])`: the same environment (disturbance, delta(t) of
model/uncertainty.py), the same right-hand side and the same RK4 stages in the same order. All
members share the control period and the number of substeps, so the plant clock is one float.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

import mwov_hil.libm as libm
from mwov_hil.control.batch.base import Arr, Batched, shared_matrix
from mwov_hil.control.batch.pymath import py_clamp, py_tanh
from mwov_hil.model.plant import Plant, PlantConfig
from mwov_hil.model.uncertainty import Uncertainty


def _delta_kind(u: Uncertainty, t: float) -> float:
    """delta(t) of uncertainty kind u before the window and the scale (shared by all members)."""
    if u.kind == "case1":
        return 0.2 * math.sin(t)
    mu, sigma = 16.0, 1.0
    x = (t - mu) ** 2 if u.gauss_form == "squared" else (t - mu)
    return math.exp(-x / (2.0 * sigma**2)) / (math.sqrt(2.0 * math.pi) * sigma) + 0.2 * math.sin(t)


class BatchPlant(Batched):
    """State: q, q' (4, N); x, y, phi (N,). `t` is the plant clock (one float for all)."""

    def __init__(self, cfgs: Sequence[PlantConfig], pose0s: Sequence[tuple[float, float, float]]) -> None:
        subs = {c.substeps for c in cfgs}
        if len(subs) != 1:
            raise ValueError(f"members of one batch must share the plant substeps, got {sorted(subs)}")
        self.substeps = subs.pop()
        self.n = len(cfgs)
        plants = [Plant(c, p) for c, p in zip(cfgs, pose0s)]
        self.minv = shared_matrix([p._minv for p in plants])
        if self.minv.ndim == 3:
            self.state(minv=self.minv)
        self.shared("d", [p._d for p in plants])
        self.shared("m", [p._m for p in plants])
        self.shared("r4", [p._r4 for p in plants])
        self.shared("r4k", [p._r4k for p in plants])
        self.shared("lim", [p._lim for p in plants])
        cor = np.array([p._cor for p in plants])
        self.cor: Any = bool(cor[0]) if (cor == cor[0]).all() else None
        if self.cor is None:
            self.state(cor_mask=cor)
        # disturbance tau_d = A sin(w t + phase)
        dist = [c.disturbance for c in cfgs]
        self.shared("amp", [d.amplitude_nm for d in dist])
        self.shared("freq", [d.frequency_rad_s for d in dist])
        self.shared("phase", [d.phase_rad for d in dist])
        self.state(amp_zero=np.array([d.amplitude_nm == 0.0 for d in dist]))
        # ... plus a step of step_nm from step_at_s on
        self.shared("step_nm", [d.step_nm for d in dist])
        self.shared("step_at", [d.step_at_s for d in dist])
        self.any_step = any(d.step_nm != 0.0 for d in dist)
        # state-dependent wheel torques (model.uncertainty.WheelFriction), where active
        fr = [c.friction for c in cfgs]
        self.any_fric = any(f.active for f in fr)
        self.state(fric_on=np.array([f.active for f in fr]))
        self.shared("fc", [f.coulomb_nm for f in fr])
        self.shared("f_inv", [1.0 / f.coulomb_speed_rad_s for f in fr])
        self.shared("f_ar", [f.ripple_nm for f in fr])
        self.shared("f_n", [float(f.ripple_per_rev) for f in fr])
        # uncertainty delta(t): the kind's shape is a function of t alone, computed once per time
        unc = [c.uncertainty for c in cfgs]
        self.kinds: dict[tuple[str, str], Uncertainty] = {}
        for u in unc:
            if u.kind != "none":
                self.kinds.setdefault((u.kind, u.gauss_form if u.kind == "case2" else ""), u)
        self.state(kind_idx=np.array([-1 if u.kind == "none" else list(self.kinds).index(
            (u.kind, u.gauss_form if u.kind == "case2" else "")) for u in unc], dtype=np.int64))
        for name in ("start_s", "end_s", "scale", "mass_gain", "friction_gain", "additive_nm"):
            self.shared(f"u_{name}", [getattr(u, name) for u in unc])
        self.t = 0.0
        self.state(q=np.zeros((4, self.n)), w=np.zeros((4, self.n)),
                   x=np.array([float(p[0]) for p in pose0s]), y=np.array([float(p[1]) for p in pose0s]),
                   phi=np.array([float(p[2]) for p in pose0s]))

    def delta(self, t: float) -> Arr:
        """delta(t) per member (model.uncertainty.Uncertainty.delta)."""
        out = np.zeros(self.n)
        if not self.kinds:
            return out
        inside = ~((t < self.u_start_s) | (t > self.u_end_s))
        for i, u in enumerate(self.kinds.values()):
            sel = (self.kind_idx == i) & inside
            if sel.any():
                out = np.where(sel, self.u_scale * _delta_kind(u, t), out)
        return out

    def _env(self, t: float) -> tuple[Any, Any, Any]:
        """(disturbance torque N*m, inertia factor 1 + delta_M, friction N*m*s/rad) at time t."""
        delta = self.delta(t)
        if self.any_step:  # Disturbance.torque_nm: A sin(w t + phase) + step, or the step alone when A = 0
            step = np.where((self.step_nm != 0.0) & (t >= self.step_at), self.step_nm, 0.0)
            tau = np.where(self.amp_zero, step, self.amp * libm.sin(self.freq * t + self.phase) + step)
        else:
            tau = np.where(self.amp_zero, 0.0, self.amp * libm.sin(self.freq * t + self.phase))
        return (
            tau + self.u_additive_nm * delta,
            1.0 + self.u_mass_gain * delta,
            self.d * (1.0 + self.u_friction_gain * delta),
        )

    def _fric(self, q: Arr, w: Arr) -> Arr | None:
        """WheelFriction.torques per wheel (4, N): fc tanh(w / v) + ar sin(n q + i pi/2); None when off."""
        if not self.any_fric:
            return None
        half = 0.5 * math.pi
        ph = np.array([i * half for i in range(4)])[:, None]
        return self.fc * py_tanh(w * self.f_inv) + self.f_ar * libm.sin(self.f_n * q + ph)

    def _acc(self, w: Arr, u: Arr, env: tuple[Any, Any, Any], ts: Arr | None = None) -> Arr:
        """Wheel accelerations q'' of eq (4), (4, N); ts the state-dependent torques (or None)."""
        tau, gm, d = env
        r = u - tau - d * w
        if ts is not None:
            r = np.where(self.fric_on, r - ts, r)
        if self.cor is not False:  # body-frame rotation term c = J2^T [-m vw vy, m vw vx, 0]
            w1, w2, w3, w4 = w
            r4 = self.r4
            vx = r4 * (-w1 + w2 - w3 + w4)
            vy = r4 * (w1 + w2 + w3 + w4)
            vw = self.r4k * (-w1 - w2 + w3 + w4)
            fx = -self.m * gm * vw * vy
            fy = self.m * gm * vw * vx
            a, b = r4 * (-fx + fy), r4 * (fx + fy)
            rc = r - np.stack([a, b, a, b])
            r = rc if self.cor else np.where(self.cor_mask, rc, r)
        inv = 1.0 / gm
        m = self.minv
        if m.ndim == 2:
            return inv * (m[:, 0:1] * r[0] + m[:, 1:2] * r[1] + m[:, 2:3] * r[2] + m[:, 3:4] * r[3])
        return inv * (m[:, 0] * r[0] + m[:, 1] * r[1] + m[:, 2] * r[2] + m[:, 3] * r[3])

    def _vel(self, w: Arr, phi: Arr) -> tuple[Arr, Arr, Arr]:
        """World-frame pose rates: eq (2) rotated by phi."""
        w1, w2, w3, w4 = w
        r4 = self.r4
        vx = r4 * (-w1 + w2 - w3 + w4)
        vy = r4 * (w1 + w2 + w3 + w4)
        c, s = libm.cos(phi), libm.sin(phi)
        return c * vx - s * vy, s * vx + c * vy, self.r4k * (-w1 - w2 + w3 + w4)

    def step(self, u: Arr, dt: float) -> None:
        """Plant.step for all members: saturate u (4, N), then RK4 over dt holding it."""
        with np.errstate(invalid="ignore"):
            ua = np.where(np.isfinite(u), u, 0.0)
        ua = py_clamp(ua, -self.lim, self.lim)
        n = self.substeps
        h = dt / n
        hh, h6 = 0.5 * h, h / 6.0
        acc, vel, env = self._acc, self._vel, self._env
        q, w, x, y, phi = self.q, self.w, self.x, self.y, self.phi
        t = self.t
        e0 = env(t)
        fr = self._fric
        for _ in range(n):
            em, e1 = env(t + hh), env(t + h)
            a1 = acc(w, ua, e0, fr(q, w))
            v1 = vel(w, phi)
            b = w + hh * a1
            a2 = acc(b, ua, em, fr(q + hh * w, b) if self.any_fric else None)
            v2 = vel(b, phi + hh * v1[2])
            c = w + hh * a2
            a3 = acc(c, ua, em, fr(q + hh * b, c) if self.any_fric else None)
            v3 = vel(c, phi + hh * v2[2])
            d = w + h * a3
            a4 = acc(d, ua, e1, fr(q + h * c, d) if self.any_fric else None)
            v4 = vel(d, phi + h * v3[2])
            q = q + h6 * (w + 2.0 * (b + c) + d)
            w = w + h6 * (a1 + 2.0 * (a2 + a3) + a4)
            x = x + h6 * (v1[0] + 2.0 * (v2[0] + v3[0]) + v4[0])
            y = y + h6 * (v1[1] + 2.0 * (v2[1] + v3[1]) + v4[1])
            phi = phi + h6 * (v1[2] + 2.0 * (v2[2] + v3[2]) + v4[2])
            t += h
            e0 = e1
        self.q, self.w, self.x, self.y, self.phi = q, w, x, y, phi
        self.t = t
