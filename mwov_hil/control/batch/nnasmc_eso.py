"""Batched control.nnasmc_eso.ESONNASMC: SMC + ESO, plus lattice networks of the wheel's speed and
roller phase that learn what the observer still sees (high-passed)."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from mwov_hil.control.base import InnerController
from mwov_hil.control.batch.base import Arr, matvec4, member_first, register
from mwov_hil.control.batch.eso import (
    applied_accel,
    applied_accel_k,
    eso_params,
    eso_step,
    nonfinite_out,
)
from mwov_hil.control.batch.jit import Kernel, jit, rows, zero_state
from mwov_hil.control.batch.jit import matvec4 as matvec4_k
from mwov_hil.control.batch.pymath import py_clamp, py_tanh
from mwov_hil.control.batch.smc_eso import BatchSMCESO


@register("nnasmc-eso")
class BatchESONNASMC(BatchSMCESO):
    has_nn = True

    def __init__(self, members: Sequence[InnerController]) -> None:
        super().__init__(members)
        ns = self.same(members, "n_speed")
        nph = self.same(members, "n_phase")
        self.ns, self.nph = ns, nph
        for name in ("gamma", "w_max", "inv_speed", "_half_span", "_phase_scale", "_hp_a", "dt"):
            self.shared(name.lstrip("_"), [getattr(m, name) for m in members])
        self.state(axis=0, ws=np.zeros((self.n, 4, ns)), wp=np.zeros((self.n, 4, nph)))
        self.state(lp1=np.zeros((4, self.n)), lp2=np.zeros((4, self.n)), f_prev=np.zeros((4, self.n)))

    @classmethod
    def group_key(cls, member: InnerController) -> object:
        return (member.eso.n_ext, member.n_speed, member.n_phase)  # type: ignore[attr-defined]

    def reset(self, mask: Arr | None = None) -> None:
        super().reset(mask)
        sel = self._sel(mask)
        self.ws[sel] = 0.0
        self.wp[sel] = 0.0
        for a in (self.lp1, self.lp2, self.f_prev):
            a[:, sel] = 0.0  # type: ignore[index]

    def nn_active(self) -> Arr:
        return np.ones(self.n, dtype=bool)  # two triangular basis functions per lattice are never zero

    def update(self, q: Arr, qdot: Arr, q_d: Arr, qd_dot: Arr, qd_ddot: Arr) -> Arr:
        w, d = self.observe(qdot, self.a_prev + self.f_prev)  # the observer's known input is a + f^
        # basis: two knots of the speed lattice, two of the periodic roller-phase lattice
        x = (py_tanh(qdot * self.inv_speed) + 1.0) * self.half_span
        j = np.minimum(np.floor(x).astype(np.int64), self.ns - 2)
        al_s = x - j
        y = q * self.phase_scale
        fl = np.floor(y)
        be = y - fl
        jp = np.mod(fl.astype(np.int64), self.nph)
        jq = np.where(jp + 1 < self.nph, jp + 1, 0)

        def get(wt: Arr, idx: Arr) -> Arr:
            return np.take_along_axis(wt, idx.T[:, :, None], axis=2)[:, :, 0].T

        fi = (1.0 - al_s) * get(self.ws, j) + al_s * get(self.ws, j + 1) + (1.0 - be) * get(self.wp, jp) \
            + be * get(self.wp, jq)
        k = self.dt * self.gamma
        learn = np.broadcast_to(np.asarray(k > 0.0), (self.n,))
        if learn.any():
            al, bl = self.hp_a, 1.0 - self.hp_a
            l1 = al * self.lp1 + bl * d
            x1 = d - l1
            l2 = al * self.lp2 + bl * x1
            self.lp1 = np.where(learn, l1, self.lp1)
            self.lp2 = np.where(learn, l2, self.lp2)
            e = k * (x1 - l2)
            wm = member_first(self.w_max, 1)
            for wt, idx, g in ((self.ws, j, 1.0 - al_s), (self.ws, j + 1, al_s), (self.wp, jp, 1.0 - be),
                               (self.wp, jq, be)):
                v = get(wt, idx) + e * g
                new = py_clamp(v.T, -wm, wm)
                old = get(wt, idx).T
                np.put_along_axis(wt, idx.T[:, :, None], np.where(learn[:, None], new, old)[:, :, None], axis=2)
        a = self.law(q, qdot, q_d, qd_dot, qd_ddot, w, d) - fi
        self.f_hat = fi
        self.f_prev = fi
        u = matvec4(self.m0, a) + self.d0 * qdot
        self.a_prev = applied_accel(self.m0inv, a, u, self.torque_limit_nm)
        return u


# --- compiled kernel: one member, ESONNASMC.update ---
# p: [k1, k2, lam, inv_phi, h_pred, limit, use_hat, d0, gamma, dt, w_max, inv_speed, half_span, phase_scale,
#     hp_a, n_speed, n_phase, M0 (16), M0^-1 (16), n_ext, dt, c (4), g (4)]
# s: [z (16), started, a_prev (4), f_prev (4), lp1 (4), lp2 (4), ws (4 n_speed), wp (4 n_phase)]
_M0 = 17
_ESO = _M0 + 32


def _pack(members: Sequence[InnerController]) -> tuple[Arr, Arr]:
    p = rows(members, lambda m: [m.k1, m.k2, m.lam, m.inv_phi, m.h_pred, m.torque_limit_nm,
                                 float(m.observer_speed), m.d0, m.gamma, m.dt, m.w_max, m.inv_speed,
                                 m._half_span, m._phase_scale, m._hp_a, float(m.n_speed), float(m.n_phase),
                                 *[v for r in m._m0 for v in r], *[v for r in m._m0inv for v in r],
                                 *eso_params(m.eso)])
    m = members[0]
    return p, np.zeros((len(members), 37 + 4 * (m.n_speed + m.n_phase)))  # type: ignore[attr-defined,arg-type]


@jit
def _step(p: Arr, st: Arr, q: Arr, qdot: Arr, q_d: Arr, qd_dot: Arr, qd_ddot: Arr, u: Arr, sf: Arr,
          tmp: Arr) -> bool:
    if nonfinite_out(q, qdot, u):
        return True
    k1, k2, lam, inv_phi, hp, lim, use_hat, d0 = p[0], p[1], p[2], p[3], p[4], p[5], p[6] == 1.0, p[7]
    gamma, dt, wmax, inv_s, half, ph_scale, al = p[8], p[9], p[10], p[11], p[12], p[13], p[14]
    nsp, nph = int(p[15]), int(p[16])
    n_ext = int(p[_ESO])
    z, a_prev, f_prev, L1, L2 = st[0:16], st[17:21], st[21:25], st[25:29], st[29:33]
    WS, WP = st[33:33 + 4 * nsp], st[33 + 4 * nsp:33 + 4 * nsp + 4 * nph]
    known = tmp[0:4]
    for i in range(4):
        known[i] = a_prev[i] + f_prev[i]
    eso_step(n_ext, p[_ESO + 1], p[_ESO + 2:_ESO + 6], p[_ESO + 6:_ESO + 10], z, st[16:17], qdot, known, tmp[40:48])
    k = dt * gamma
    learn = k > 0.0
    bl = 1.0 - al
    nsp1 = nsp - 2
    a = tmp[4:8]
    for i in range(4):
        di = z[4 + i] + hp * z[8 + i] if (n_ext >= 2 and hp != 0.0) else z[4 + i]
        x = (math.tanh(qdot[i] * inv_s) + 1.0) * half
        j = int(x)
        if j > nsp1:
            j = nsp1
        al_s = x - j
        y = q[i] * ph_scale
        fl = math.floor(y)
        be = y - fl
        jp = int(fl) % nph
        jq = jp + 1 if jp + 1 < nph else 0
        o, op = i * nsp, i * nph
        fi = (1.0 - al_s) * WS[o + j] + al_s * WS[o + j + 1] + (1.0 - be) * WP[op + jp] + be * WP[op + jq]
        f_prev[i] = fi
        sf[4 + i] = fi
        if learn:
            l1 = al * L1[i] + bl * di
            x1 = di - l1
            l2 = al * L2[i] + bl * x1
            L1[i], L2[i] = l1, l2
            e = k * (x1 - l2)
            v = WS[o + j] + e * (1.0 - al_s)
            WS[o + j] = wmax if v > wmax else (-wmax if v < -wmax else v)
            v = WS[o + j + 1] + e * al_s
            WS[o + j + 1] = wmax if v > wmax else (-wmax if v < -wmax else v)
            v = WP[op + jp] + e * (1.0 - be)
            WP[op + jp] = wmax if v > wmax else (-wmax if v < -wmax else v)
            v = WP[op + jq] + e * be
            WP[op + jq] = wmax if v > wmax else (-wmax if v < -wmax else v)
        de = qd_dot[i] - (z[i] if use_hat else qdot[i])
        si = de + lam * (q_d[i] - q[i])
        sf[i] = si
        zz = si * inv_phi
        sat = 1.0 if zz > 1.0 else (-1.0 if zz < -1.0 else zz)
        a[i] = k1 * si + k2 * sat + lam * de + qd_ddot[i] - di - fi
    matvec4_k(p, _M0, a, u)
    for i in range(4):
        u[i] = u[i] + d0 * qdot[i]
    applied_accel_k(p[_M0 + 16:_M0 + 32], a, u, lim, a_prev)
    return True


def _w_norm(p: Arr, st: Arr) -> float:
    """ESONNASMC.w_norm: sqrt of Python's sum of squares over ws rows, then wp rows."""
    nsp, nph = int(p[15]), int(p[16])
    acc = 0
    for v in st[33:33 + 4 * (nsp + nph)].tolist():
        acc = acc + v * v
    return math.sqrt(acc)


BatchESONNASMC.kernel = Kernel(_pack, _step, zero_state, _w_norm)
