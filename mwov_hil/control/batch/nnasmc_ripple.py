"""Batched control.nnasmc_ripple.RippleNNASMC: SMC + ESO plus each wheel's learned roller-phase lattice
and Coulomb coefficient, taught by the model's one-period torque residual (high-passed).

The same IEEE operations in the same order as the scalar update (its comments say why each is there);
the scalar `frozen` flag is a HIL hold and has no batched form, as for every batched controller."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from mwov_hil.control.base import InnerController
from mwov_hil.control.batch.base import Arr, matvec4, register
from mwov_hil.control.batch.eso import applied_accel, applied_accel_k, eso_params, eso_step, nonfinite_out
from mwov_hil.control.batch.jit import Kernel, jit, rows, zero_state
from mwov_hil.control.batch.jit import matvec4 as matvec4_k
from mwov_hil.control.batch.pymath import py_clamp, py_tanh
from mwov_hil.control.batch.smc_eso import BatchSMCESO


@register("nnasmc-ripple")
class BatchRippleNNASMC(BatchSMCESO):
    has_nn = True

    def __init__(self, members: Sequence[InnerController]) -> None:
        super().__init__(members)
        nk = self.same(members, "n_knots")
        self.nk = nk
        for name in ("gamma", "gamma_c", "w_max", "c_max", "learn_speed", "_scale", "_hp_a", "inv_vc"):
            self.shared(name.lstrip("_"), [getattr(m, name) for m in members])
        z = np.zeros((4, self.n))
        self.state(axis=0, wq=np.zeros((self.n, 4, nk)))
        self.state(wsum=z.copy(), c=z.copy(), hc=z.copy(), bj=np.zeros((4, self.n), dtype=np.int64), bal=z.copy(),
                   y_prev=z.copy(), have_prev=np.zeros(self.n, dtype=bool), r1=z.copy(), r2=z.copy(), c1=z.copy(),
                   c2=z.copy())

    @classmethod
    def group_key(cls, member: InnerController) -> object:
        return (member.eso.n_ext, member.n_knots)  # type: ignore[attr-defined]

    def reset(self, mask: Arr | None = None) -> None:
        super().reset(mask)
        sel = self._sel(mask)
        self.wq[sel] = 0.0
        for name in ("wsum", "c", "hc", "bj", "bal", "y_prev", "r1", "r2", "c1", "c2"):
            arr: Arr = getattr(self, name)
            arr[:, sel] = 0
        self.have_prev[sel] = False

    def nn_active(self) -> Arr:
        return np.ones(self.n, dtype=bool)  # two triangular basis functions are non-zero at every angle

    def _get(self, idx: Arr) -> Arr:
        return np.take_along_axis(self.wq, idx.T[:, :, None], axis=2)[:, :, 0].T

    def _put(self, idx: Arr, where: Arr, new: Arr) -> None:
        v = np.where(where, new, self._get(idx))
        np.put_along_axis(self.wq, idx.T[:, :, None], v.T[:, :, None], axis=2)

    def update(self, q: Arr, qdot: Arr, q_d: Arr, qd_dot: Arr, qd_ddot: Arr) -> Arr:
        A = self.a_prev
        w, d = self.observe(qdot, A)
        nk = self.nk
        learn = self.have_prev
        if learn.any():
            # the torque the network still owes over the last period, e = -M0 (q'' - a), high-passed
            b = (qdot - self.y_prev) * (1.0 / self.dt) - A
            r = -matvec4(self.m0, b)
            ha = self.hp_a
            hb = 1.0 - ha
            l1 = ha * self.r1 + hb * r
            x1 = r - l1
            l2 = ha * self.r2 + hb * x1
            e = x1 - l2
            hcv = self.hc
            m1 = ha * self.c1 + hb * hcv
            y1 = hcv - m1
            m2 = ha * self.c2 + hb * y1
            cmax = self.c_max
            cn = py_clamp(self.c + self.dt * self.gamma_c * (y1 - m2) * e, -cmax, cmax)
            for name, new in (("r1", l1), ("r2", l2), ("c1", m1), ("c2", m2), ("c", cn)):
                setattr(self, name, np.where(learn, new, getattr(self, name)))
            kq = self.dt * self.gamma
            vmin = self.learn_speed
            gate = learn & (kq > 0.0) & ((qdot >= vmin) | (qdot <= -vmin))
            if gate.any():
                j, al = self.bj, self.bal
                jn = np.where(j + 1 < nk, j + 1, 0)
                g = kq * e
                wj, wjn = self._get(j), self._get(jn)
                old = wj + wjn
                wm = self.w_max
                nj = py_clamp(wj + g * (1.0 - al), -wm, wm)
                njn = py_clamp(wjn + g * al, -wm, wm)
                self.wsum = np.where(gate, self.wsum + (nj + njn - old), self.wsum)
                self._put(j, gate, nj)
                self._put(jn, gate, njn)
        a = self.law(q, qdot, q_d, qd_dot, qd_ddot, w, d)
        # the network for the coming period, at its middle: angle q + q' dt / 2
        th = (q + (0.5 * self.dt) * qdot) * self.scale
        fl = np.floor(th)
        al = th - fl
        j = np.mod(fl.astype(np.int64), nk)
        self.bj, self.bal = j, al
        hcv = py_tanh(qd_dot * self.inv_vc)
        self.hc = hcv
        f = (1.0 - al) * self._get(j) + al * self._get(np.where(j + 1 < nk, j + 1, 0)) - self.wsum * (1.0 / nk) \
            + self.c * hcv
        self.y_prev = qdot.copy()
        self.have_prev = np.ones(self.n, dtype=bool)
        self.f_hat = f
        u = matvec4(self.m0, a) + self.d0 * qdot
        u = u + f
        self.a_prev = applied_accel(self.m0inv, a, u, self.torque_limit_nm)
        return u


# --- compiled kernel: one member, RippleNNASMC.update (not frozen) ---
# p: [k1, k2, lam, inv_phi, h_pred, limit, use_hat, d0, gamma, gamma_c, dt, w_max, c_max, learn_speed, scale,
#     hp_a, inv_vc, n_knots, M0 (16), M0^-1 (16), n_ext, dt, c (4), g (4)]
# s: [z (16), started, a_prev (4), y_prev (4), have_prev, wsum (4), c (4), hc (4), knot (4), its weight (4),
#     r1, r2, c1, c2 (4 each), wq (4 n_knots)]
_M0 = 18
_ESO = _M0 + 32
_WQ = 62


def _pack(members: Sequence[InnerController]) -> tuple[Arr, Arr]:
    p = rows(members, lambda m: [m.k1, m.k2, m.lam, m.inv_phi, m.h_pred, m.torque_limit_nm,
                                 float(m.observer_speed), m.d0, m.gamma, m.gamma_c, m.dt, m.w_max, m.c_max,
                                 m.learn_speed, m._scale, m._hp_a, m.inv_vc, float(m.n_knots),
                                 *[v for r in m._m0 for v in r], *[v for r in m._m0inv for v in r],
                                 *eso_params(m.eso)])
    n_knots: int = members[0].n_knots  # type: ignore[attr-defined]
    return p, np.zeros((len(members), _WQ + 4 * n_knots))


@jit
def _step(p: Arr, st: Arr, q: Arr, qdot: Arr, q_d: Arr, qd_dot: Arr, qd_ddot: Arr, u: Arr, sf: Arr,
          tmp: Arr) -> bool:
    if nonfinite_out(q, qdot, u):
        return True
    k1, k2, lam, inv_phi, hp, lim, use_hat, d0 = p[0], p[1], p[2], p[3], p[4], p[5], p[6] == 1.0, p[7]
    gamma, gamma_c, dt, wmax, cmax, vmin, sc, ha, inv_vc = p[8], p[9], p[10], p[11], p[12], p[13], p[14], p[15], p[16]
    n = int(p[17])
    n_ext = int(p[_ESO])
    z, a_prev, y_prev = st[0:16], st[17:21], st[21:25]
    WS, C, HC, BJ, BA = st[26:30], st[30:34], st[34:38], st[38:42], st[42:46]
    R1, R2, C1, C2 = st[46:50], st[50:54], st[54:58], st[58:62]
    WQ = st[_WQ:_WQ + 4 * n]
    rt = tmp[8:12]
    learn = st[25] == 1.0
    if learn:
        inv_dt = 1.0 / dt
        b0 = (qdot[0] - y_prev[0]) * inv_dt - a_prev[0]
        b1 = (qdot[1] - y_prev[1]) * inv_dt - a_prev[1]
        b2 = (qdot[2] - y_prev[2]) * inv_dt - a_prev[2]
        b3 = (qdot[3] - y_prev[3]) * inv_dt - a_prev[3]
        for i in range(4):
            o = _M0 + 4 * i
            rt[i] = p[o] * b0 + p[o + 1] * b1 + p[o + 2] * b2 + p[o + 3] * b3
    eso_step(n_ext, p[_ESO + 1], p[_ESO + 2:_ESO + 6], p[_ESO + 6:_ESO + 10], z, st[16:17], qdot, a_prev, tmp[40:48])
    hb = 1.0 - ha
    kq, kc = dt * gamma, dt * gamma_c
    inv_n = 1.0 / n
    h = 0.5 * dt
    a = tmp[0:4]
    f = tmp[4:8]
    for i in range(4):
        o = i * n
        if learn:
            r = -rt[i]
            l1 = ha * R1[i] + hb * r
            x1 = r - l1
            l2 = ha * R2[i] + hb * x1
            R1[i], R2[i] = l1, l2
            e = x1 - l2
            hcv = HC[i]
            m1 = ha * C1[i] + hb * hcv
            y1 = hcv - m1
            m2 = ha * C2[i] + hb * y1
            C1[i], C2[i] = m1, m2
            v = C[i] + kc * (y1 - m2) * e
            C[i] = cmax if v > cmax else (-cmax if v < -cmax else v)
            if kq > 0.0 and (qdot[i] >= vmin or qdot[i] <= -vmin):
                j = int(BJ[i])
                al = BA[i]
                jn = j + 1 if j + 1 < n else 0
                g = kq * e
                old = WQ[o + j] + WQ[o + jn]
                v = WQ[o + j] + g * (1.0 - al)
                WQ[o + j] = wmax if v > wmax else (-wmax if v < -wmax else v)
                v = WQ[o + jn] + g * al
                WQ[o + jn] = wmax if v > wmax else (-wmax if v < -wmax else v)
                WS[i] += WQ[o + j] + WQ[o + jn] - old
        di = z[4 + i] + hp * z[8 + i] if (n_ext >= 2 and hp != 0.0) else z[4 + i]
        de = qd_dot[i] - (z[i] if use_hat else qdot[i])
        th = (q[i] + h * qdot[i]) * sc
        fl = math.floor(th)
        al = th - fl
        j = int(fl) % n
        jn = j + 1 if j + 1 < n else 0
        BJ[i], BA[i] = float(j), al
        hcv = math.tanh(qd_dot[i] * inv_vc)
        HC[i] = hcv
        f[i] = (1.0 - al) * WQ[o + j] + al * WQ[o + jn] - WS[i] * inv_n + C[i] * hcv
        sf[4 + i] = f[i]
        si = de + lam * (q_d[i] - q[i])
        sf[i] = si
        zz = si * inv_phi
        sat = 1.0 if zz > 1.0 else (-1.0 if zz < -1.0 else zz)
        a[i] = k1 * si + k2 * sat + lam * de + qd_ddot[i] - di
    for i in range(4):
        y_prev[i] = qdot[i]
    st[25] = 1.0
    matvec4_k(p, _M0, a, u)
    for i in range(4):
        u[i] = u[i] + d0 * qdot[i] + f[i]
    applied_accel_k(p[_M0 + 16:_M0 + 32], a, u, lim, a_prev)
    return True


def _w_norm(p: Arr, st: Arr) -> float:
    """RippleNNASMC.w_norm from a state row, in its order (Python's sum from 0 over each wheel's knots)."""
    n = int(p[17])
    wq = st[_WQ:_WQ + 4 * n].tolist()
    ws, c = st[26:30].tolist(), st[30:34].tolist()
    tot = 0.0
    for i in range(4):
        m = ws[i] / n
        tot += sum((v - m) ** 2 for v in wq[i * n:(i + 1) * n]) + c[i] ** 2
    return math.sqrt(tot)


BatchRippleNNASMC.kernel = Kernel(_pack, _step, zero_state, _w_norm)
