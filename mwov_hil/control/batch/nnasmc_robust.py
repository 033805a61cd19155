"""Batched control.nnasmc_robust.RobustNNASMC: residual RBF learning, sigma-modification and
projection, boundary layer (the four changes listed in control/nnasmc_robust.py)."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from mwov_hil.control.base import InnerController
from mwov_hil.control.batch.base import Arr, BatchInner, matvec4, member_first, register
import mwov_hil.libm as libm
from mwov_hil.control.batch.fastmath import fexp_into, ftanh_into
from mwov_hil.control.batch.jit import Kernel, fma, jit, matmul_mode, rows, vecdot_mode
from mwov_hil.control.batch.jit import matvec4 as matvec4_k
from mwov_hil.control.batch.pymath import py_clamp, py_tanh


@register("nnasmc-robust")
class BatchRobustNNASMC(BatchInner):
    has_nn = True

    def __init__(self, members: Sequence[InnerController]) -> None:
        super().__init__(members)
        for name in ("k1", "k2", "lam", "inv_phi", "gamma", "sigma", "w_max", "inv_s", "inv_w", "_leak"):
            self.shared(name.lstrip("_"), [getattr(m, name) for m in members])
        ks = [m.rbf.k for m in members]  # type: ignore[attr-defined]
        if any(k.shape != ks[0].shape or not np.array_equal(k, ks[0]) for k in ks):
            raise ValueError("members of one nnasmc-robust batch must share the RBF grid and width")
        self.k = ks[0]
        p = self.k.shape[1]
        self.state(axis=0, w=np.zeros((self.n, 4, p)), h=np.zeros((self.n, 4, p)))
        self._xa = np.empty((self.n, 4, 4))

    def take(self, idx: Arr) -> None:
        super().take(idx)
        self._xa = np.empty((self.n, 4, 4))

    @classmethod
    def group_key(cls, member: InnerController) -> object:
        return (member.rbf.k.shape, member.rbf.k.tobytes())  # type: ignore[attr-defined]

    def reset(self, mask: Arr | None = None) -> None:
        super().reset(mask)
        self.w[self._sel(mask)] = 0.0

    def nn_active(self) -> Arr:
        return self.h[:, :, :-1].max(axis=(1, 2)) > 0.01  # the bias unit does not count

    def update(self, q: Arr, qdot: Arr, q_d: Arr, qd_dot: Arr, qd_ddot: Arr) -> Arr:
        lam, n = self.lam, self.n
        de = qd_dot - qdot
        s = de + lam * (q_d - q)
        z0, z1 = py_tanh(s * self.inv_s), py_tanh(qdot * self.inv_w)
        xa = self._xa
        xa[:, :, 0] = z0.T
        xa[:, :, 1] = z1.T
        xa[:, :, 2] = 1.0
        xa[:, :, 3] = (z0 * z0 + z1 * z1).T
        h = libm.exp(np.matmul(xa.reshape(4 * n, 4), self.k)).reshape(n, 4, -1)  # 9 RBFs + bias
        self.h = h
        f = np.vecdot(self.w, h).T  # (4, N)
        # sigma-modification, explicit Euler:  W_i += dt * gamma * (h_i s_i - sigma W_i)
        k = self.dt * self.gamma
        dw = h * (k * s).T[:, :, None]
        w = self.w * member_first(self.leak, 2)
        w += dw
        # projection onto |W_i| <= w_max
        n2 = np.vecdot(w, w)  # (N, 4)
        wm = member_first(self.w_max, 1)
        over = n2 > wm * wm
        if over.any():
            with np.errstate(divide="ignore", invalid="ignore"):
                w = np.where(over[:, :, None], w * (wm / np.sqrt(n2))[:, :, None], w)  # (wm/sqrt) per row
        self.w = w
        sat = py_clamp(s * self.inv_phi, -1.0, 1.0)
        a = self.k1 * s + self.k2 * sat + lam * de + qd_ddot + f
        self.s, self.f_hat = s, f
        return matvec4(self.m0, a) + self.d0 * qdot


# --- compiled kernel: one member, the scalar RobustNNASMC.update line by line ---
# p: [k1, k2, lam, inv_phi, gamma, sigma, w_max, inv_s, inv_w, leak, dt, d0, width, exponent fused,
#     vecdot fused, M0 (16), K (4 x width)]   (fused: see jit.matmul_mode)
# s: [W (4 x width), h (4 x width)]
_P0 = 15 + 16


def _pack(members: Sequence[InnerController]) -> tuple[Arr, Arr]:
    k0 = members[0].rbf.k  # type: ignore[attr-defined]
    mm, dot = matmul_mode(k0, 4), vecdot_mode(k0.shape[1])

    def one(m: InnerController) -> list[float]:
        k = m.rbf.k  # type: ignore[attr-defined]
        return [m.k1, m.k2, m.lam, m.inv_phi, m.gamma, m.sigma, m.w_max, m.inv_s, m.inv_w,  # type: ignore[attr-defined]
                m._leak, m.dt, m.d0, float(k.shape[1]), mm, dot,  # type: ignore[attr-defined]
                *[v for r in m._m0 for v in r], *k.ravel().tolist()]

    p = rows(members, one)
    width = members[0].rbf.k.shape[1]  # type: ignore[attr-defined]
    return p, np.zeros((len(members), 8 * width))


@jit
def _step(p: Arr, st: Arr, q: Arr, qdot: Arr, q_d: Arr, qd_dot: Arr, qd_ddot: Arr, u: Arr, sf: Arr,
          tmp: Arr) -> bool:
    lam, a_s, a_w = p[2], p[7], p[8]  # the rest of p: _learn_out
    pw = int(p[12])
    mm_fused, dot_fused = p[13] == 1.0, p[14] == 1.0
    ko, ho = _P0, 4 * pw
    de, s, f, xa = tmp[0:4], tmp[4:8], tmp[8:12], tmp[12:16]
    active = False
    for i in range(4):
        de[i] = qd_dot[i] - qdot[i]
        s[i] = de[i] + lam * (q_d[i] - q[i])
    for i in range(4):
        z0, z1 = math.tanh(s[i] * a_s), math.tanh(qdot[i] * a_w)
        xa[0], xa[1], xa[2], xa[3] = z0, z1, 1.0, z0 * z0 + z1 * z1
        acc_f = 0.0
        for j in range(pw):  # h = exp([z, 1, |z|^2] @ K): 9 RBFs + the bias unit (control/rbf.py)
            e = 0.0
            for r in range(4):
                e = fma(xa[r], p[ko + r * pw + j], e) if mm_fused else e + xa[r] * p[ko + r * pw + j]
            hj = math.exp(e)
            st[ho + i * pw + j] = hj
            if j < pw - 1 and hj > 0.01:
                active = True
            wv = st[i * pw + j]
            acc_f = fma(wv, hj, acc_f) if dot_fused else acc_f + wv * hj
        f[i] = acc_f
    _learn_out(p, st, qdot, qd_ddot, u, sf, tmp)
    return active


@jit
def _learn_out(p: Arr, st: Arr, qdot: Arr, qd_ddot: Arr, u: Arr, sf: Arr, tmp: Arr) -> None:
    """The step after h and f: the weights' update and projection, the torques (both steps)."""
    k1, k2, lam, inv_phi, gamma, wm = p[0], p[1], p[2], p[3], p[4], p[6]  # p[5] sigma: in leak
    leak, dt, d0 = p[9], p[10], p[11]
    pw = int(p[12])
    dot_fused = p[14] == 1.0
    ho = 4 * pw
    de, s, f = tmp[0:4], tmp[4:8], tmp[8:12]
    # sigma-modification, explicit Euler:  W_i += dt * gamma * (h_i s_i - sigma W_i)
    k = dt * gamma
    n2 = tmp[16:20]
    big = False
    for i in range(4):
        sc = k * s[i]
        acc = 0.0
        for j in range(pw):
            v = st[i * pw + j] * leak + st[ho + i * pw + j] * sc
            st[i * pw + j] = v
            acc = fma(v, v, acc) if dot_fused else acc + v * v
        n2[i] = acc
        if acc > wm * wm:
            big = True
    if big:  # projection onto |W_i| <= w_max
        for i in range(4):
            if n2[i] > wm * wm:
                g = wm / math.sqrt(n2[i])
                for j in range(pw):
                    st[i * pw + j] = st[i * pw + j] * g
    a = tmp[20:24]
    for i in range(4):
        z = s[i] * inv_phi
        sat = 1.0 if z > 1.0 else (-1.0 if z < -1.0 else z)
        a[i] = k1 * s[i] + k2 * sat + lam * de[i] + qd_ddot[i] + f[i]
    matvec4_k(p, 15, a, u)
    for i in range(4):
        u[i] = u[i] + d0 * qdot[i]
        sf[i] = s[i]
        sf[4 + i] = f[i]


# --- `--math fast` (fastmath.py): the RBF layer as factorised Gaussians ---
# On a uniform product grid of centres (a_m, b_n) = (a_0 + m da, b_0 + n db) with one width b,
#   exp(-|z - c_mn|^2 / 2b^2) = G * E0^m * E1^n * C_mn,
#   G = exp((-|z|^2 / 2 + a_0 z0 + b_0 z1) / b^2), E0 = exp(da z0 / b^2), E1 = exp(db z1 / b^2),
#   C_mn = exp(-(a_m^2 + b_n^2) / 2b^2)   (a constant of the grid),
# so a wheel's 9 Gaussians of eq (16) cost 3 exponentials and 9 products instead of 9 exponentials,
# and those 12 exponentials and the 8 tanh of the inputs run through fexp_into's vector loop.
# Pack layout after K: [factorised, G0, G1, 1/b^2, a_0, da, b_0, db, C (G0 G1)]


def _factors(m: InnerController) -> list[float]:
    c = np.asarray(m.rbf.c, dtype=np.float64)  # type: ignore[attr-defined]
    k = m.rbf.k  # type: ignore[attr-defined]
    p = c.shape[0]
    scale = k[-1, :p]  # -1 / (2 b_j^2) per centre
    a, b = np.unique(c[:, 0]), np.unique(c[:, 1])
    grid = np.array([(x, y) for x in a for y in b])
    ok = (
        c.shape[1] == 2
        and len(a) * len(b) == p
        and grid.shape == c.shape
        and np.array_equal(grid, c)
        and np.all(scale == scale[0])
        and len(a) > 1
        and len(b) > 1
        and np.allclose(np.diff(a), a[1] - a[0], rtol=0, atol=1e-15)
        and np.allclose(np.diff(b), b[1] - b[0], rtol=0, atol=1e-15)
    )
    if not ok:
        return [0.0] * (8 + p)
    ib2 = -2.0 * float(scale[0])  # 1 / b^2
    cc = [math.exp(-(x * x + y * y) * ib2 * 0.5) for x, y in c]
    return [
        1.0,
        float(len(a)),
        float(len(b)),
        ib2,
        float(a[0]),
        float(a[1] - a[0]),
        float(b[0]),
        float(b[1] - b[0]),
        *cc,
    ]


def _pack_fast(members: Sequence[InnerController]) -> tuple[Arr, Arr]:
    p, s0 = _pack(members)
    return np.ascontiguousarray(np.hstack([p, rows(members, _factors)])), s0


@jit
def _step_fast(p: Arr, st: Arr, q: Arr, qdot: Arr, q_d: Arr, qd_dot: Arr, qd_ddot: Arr, u: Arr, sf: Arr,
               tmp: Arr) -> bool:
    lam, a_s, a_w = p[2], p[7], p[8]
    pw = int(p[12])
    ko, ho = _P0, 4 * pw
    fo = ko + 4 * pw
    de, s, f = tmp[0:4], tmp[4:8], tmp[8:12]
    xin, xout, e1 = tmp[32:52], tmp[52:72], tmp[72:92]
    for i in range(4):
        de[i] = qd_dot[i] - qdot[i]
        s[i] = de[i] + lam * (q_d[i] - q[i])
        xin[i] = s[i] * a_s
        xin[4 + i] = qdot[i] * a_w
    ftanh_into(xin, 8, xout, e1)  # z0 (wheels 0-3), z1 (wheels 0-3)
    active = False
    if p[fo] == 1.0:
        g0, g1, ib2 = int(p[fo + 1]), int(p[fo + 2]), p[fo + 3]
        a0, da, b0, db = p[fo + 4], p[fo + 5], p[fo + 6], p[fo + 7]
        co = fo + 8
        for i in range(4):
            z0, z1 = xout[i], xout[4 + i]
            xin[i] = (-0.5 * (z0 * z0 + z1 * z1) + a0 * z0 + b0 * z1) * ib2
            xin[4 + i] = da * z0 * ib2
            xin[8 + i] = db * z1 * ib2
        fexp_into(xin, 12, e1)
        for i in range(4):
            gm = e1[i]
            acc_f = 0.0
            for m in range(g0):
                gn = gm
                for n in range(g1):
                    j = m * g1 + n
                    hj = gn * p[co + j]
                    st[ho + i * pw + j] = hj
                    if hj > 0.01:
                        active = True
                    acc_f += st[i * pw + j] * hj
                    gn *= e1[8 + i]
                gm *= e1[4 + i]
            for j in range(g0 * g1, pw):  # the bias unit (and any further constant columns)
                st[ho + i * pw + j] = 1.0
                acc_f += st[i * pw + j]
            f[i] = acc_f
    else:  # any other layer: the exact step's exponents, libm's exp
        for i in range(4):
            z0, z1 = xout[i], xout[4 + i]
            xa3 = z0 * z0 + z1 * z1
            acc_f = 0.0
            for j in range(pw):
                hj = math.exp(z0 * p[ko + j] + z1 * p[ko + pw + j] + p[ko + 2 * pw + j] + xa3 * p[ko + 3 * pw + j])
                st[ho + i * pw + j] = hj
                if j < pw - 1 and hj > 0.01:
                    active = True
                acc_f += st[i * pw + j] * hj
            f[i] = acc_f
    _learn_out(p, st, qdot, qd_ddot, u, sf, tmp)
    return active


@jit
def _reset(p: Arr, st: Arr) -> None:
    pw = int(p[12])
    for i in range(4 * pw):
        st[i] = 0.0


def _w_norm(p: Arr, st: Arr) -> float:
    """The scalar w_norm: sqrt(np.vdot(W, W)) over the (4, width) weight matrix, in the same call."""
    w = st[: 4 * int(p[12])]  # (np.vdot flattens its arguments: the flat view is the same sum, without two reshapes)
    return math.sqrt(float(np.vdot(w, w)))


BatchRobustNNASMC.kernel = Kernel(_pack, _step, _reset, _w_norm, step_fast=_step_fast, pack_fast=_pack_fast)
