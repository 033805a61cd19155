"""Batched control.nnasmc.NNASMC, the paper's eq (14)-(21) as control/nnasmc.py implements it.

Both layouts and both laws. The network's products go through the same numpy kernels as the scalar
class (matmul for the exponents of eq (16), vecdot for W^T h), one call for the whole batch.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from mwov_hil.control.base import InnerController
import mwov_hil.libm as libm
from mwov_hil.control.batch.base import Arr, BatchInner, matvec4, register
from mwov_hil.control.batch.jit import (
    Kernel,
    KernelUnavailable,
    fma,
    jit,
    matmul_mode,
    rows,
    vecdot_mode,
)
from mwov_hil.control.batch.jit import matvec4 as matvec4_k
from mwov_hil.control.batch.pymath import py_sgn


@register("nnasmc")
class BatchNNASMC(BatchInner):
    has_nn = True

    def __init__(self, members: Sequence[InnerController]) -> None:
        super().__init__(members)
        self.layout = self.same(members, "layout")
        self.law = self.same(members, "law")
        for name in ("k1", "k2", "lam", "gamma"):
            self.shared(name, [getattr(m, name) for m in members])
        ks = [m.rbf.k for m in members]  # type: ignore[attr-defined]
        if any(k.shape != ks[0].shape or not np.array_equal(k, ks[0]) for k in ks):
            raise ValueError("members of one nnasmc batch must share the RBF centres and width")
        self.k = ks[0]
        p = self.k.shape[1]
        rows = 4 if self.layout == "per-wheel" else 1
        self.state(axis=0, w=np.zeros((self.n, 4, p)), h=np.zeros((self.n, rows, p)))
        self.state(s_prev=np.zeros((4, self.n)), has_prev=np.zeros(self.n, dtype=bool))
        self._inv = 1.0 / self.dt

    @classmethod
    def group_key(cls, member: InnerController) -> object:
        return (member.layout, member.law, member.rbf.k.shape, member.rbf.k.tobytes())  # type: ignore[attr-defined]

    def reset(self, mask: Arr | None = None) -> None:
        super().reset(mask)
        sel = self._sel(mask)
        self.w[sel] = 0.0
        self.has_prev[sel] = False

    def nn_active(self) -> Arr:
        return self.h.max(axis=(1, 2)) > 0.01

    def update(self, q: Arr, qdot: Arr, q_d: Arr, qd_dot: Arr, qd_ddot: Arr) -> Arr:
        s = qd_dot - qdot + self.lam * (q_d - q)
        sd = np.where(self.has_prev, (s - self.s_prev) * self._inv, 0.0)
        self.s_prev = s
        self.has_prev[:] = True
        n = self.n
        if self.layout == "per-wheel":
            xa = np.empty((n, 4, 6))
            xa[:, :, 0] = s.T
            xa[:, :, 1] = sd.T
            xa[:, :, 2] = q.T
            xa[:, :, 3] = qdot.T
            xa[:, :, 4] = 1.0
            xa[:, :, 5] = (s * s + sd * sd + q * q + qdot * qdot).T
            h = libm.exp(np.matmul(xa.reshape(4 * n, 6), self.k)).reshape(n, 4, -1)
            f = np.vecdot(self.w, h)  # (N, 4): row i of W against wheel i's h
            dw = h * (self.dt * self.gamma * s).T[:, :, None]  # eq (21), explicit Euler
        else:
            x = np.concatenate([s, sd, q, qdot])  # (16, N), the order of the scalar list
            acc = x[0] * x[0]
            for i in range(1, 16):  # Python's sum() of floats, left to right (CPython 3.11)
                acc = acc + x[i] * x[i]
            xa = np.empty((n, 18))
            xa[:, :16] = x.T
            xa[:, 16] = 1.0
            xa[:, 17] = acc
            hj = libm.exp(np.matmul(xa, self.k))  # (N, 7)
            h = hj[:, None, :]
            f = np.matmul(self.w, hj[:, :, None])[:, :, 0]
            dw = (self.dt * self.gamma * s).T[:, :, None] * h
        self.h = h
        self.w = self.w + dw
        f = f.T  # (4, N)
        self.s, self.f_hat = s, f
        k1, k2 = self.k1, self.k2
        if self.law == "eq19":  # u = M0 (k1 s + k2 s') + f^, as printed
            return matvec4(self.m0, k1 * s + k2 * sd) + f
        return matvec4(self.m0, k1 * s + k2 * py_sgn(s) + f)


# --- compiled kernel: one member, the scalar NNASMC.update line by line ---
# p: [k1, k2, lam, gamma, dt, 1/dt, joint (0/1), eq19 (0/1), n_in + 2, p_rbf, exponent fused (0/1),
#     W^T h fused (0/1), M0 (16), K ((n_in+2) x p_rbf)]
# s: [W (4 x p_rbf), s_prev (4), has_prev, h (rows x p_rbf)]
# The scalar class's products are numpy's (matmul, vecdot: possibly BLAS); jit.matmul_mode tells
# whether they are plain or fused sums here, and the kernel does the same.
_P0 = 12 + 16


def _pack(members: Sequence[InnerController]) -> tuple[Arr, Arr]:
    if members[0].layout == "joint":  # type: ignore[attr-defined]
        # (1, 18) @ K and W @ h go through numpy's matrix-vector kernels, whose summation order
        # is neither of the two a kernel reproduces here (jit.probe_matvec)
        raise KernelUnavailable("the joint NN layout has no compiled kernel (numpy's gemv order)")
    k0 = members[0].rbf.k  # type: ignore[attr-defined]
    mm, dot = matmul_mode(k0, 4), vecdot_mode(k0.shape[1])

    def one(m: InnerController) -> list[float]:
        k = m.rbf.k  # type: ignore[attr-defined]
        return [m.k1, m.k2, m.lam, m.gamma, m.dt, 1.0 / m.dt, float(m.layout == "joint"),  # type: ignore[attr-defined]
                float(m.law == "eq19"), float(k.shape[0]), float(k.shape[1]), mm, dot,  # type: ignore[attr-defined]
                *[v for r in m._m0 for v in r], *k.ravel().tolist()]

    p = rows(members, one)
    pr = members[0].rbf.k.shape[1]  # type: ignore[attr-defined]
    rows_h = 1 if members[0].layout == "joint" else 4  # type: ignore[attr-defined]
    return p, np.zeros((len(members), 4 * pr + 5 + rows_h * pr))


@jit
def _step(p: Arr, st: Arr, q: Arr, qdot: Arr, q_d: Arr, qd_dot: Arr, qd_ddot: Arr, u: Arr, sf: Arr,
          tmp: Arr) -> bool:
    k1, k2, lam, gamma, dt, inv = p[0], p[1], p[2], p[3], p[4], p[5]
    joint, eq19 = p[6] == 1.0, p[7] == 1.0
    nk, pr = int(p[8]), int(p[9])
    mm_fused, dot_fused = p[10] == 1.0, p[11] == 1.0
    ko = _P0  # K row-major (nk x pr)
    wo, so, ho = 0, 4 * pr, 4 * pr + 5
    s, sd = tmp[0:4], tmp[4:8]
    sd[:] = 0.0
    for i in range(4):
        s[i] = qd_dot[i] - qdot[i] + lam * (q_d[i] - q[i])
    if st[so + 4] == 1.0:
        for i in range(4):
            sd[i] = (s[i] - st[so + i]) * inv
    for i in range(4):
        st[so + i] = s[i]
    st[so + 4] = 1.0
    f = tmp[8:12]
    f[:] = 0.0
    kk = dt * gamma
    active = False
    if not joint:  # (pack refuses the joint layout)
        xa = tmp[12:18]
        for i in range(4):
            xa[0], xa[1], xa[2], xa[3], xa[4] = s[i], sd[i], q[i], qdot[i], 1.0
            xa[5] = s[i] * s[i] + sd[i] * sd[i] + q[i] * q[i] + qdot[i] * qdot[i]
            acc_f = 0.0
            for j in range(pr):
                e = 0.0
                for r in range(nk):
                    e = fma(xa[r], p[ko + r * pr + j], e) if mm_fused else e + xa[r] * p[ko + r * pr + j]
                hj = math.exp(e)
                st[ho + i * pr + j] = hj
                if hj > 0.01:
                    active = True
                wv = st[wo + i * pr + j]
                acc_f = fma(wv, hj, acc_f) if dot_fused else acc_f + wv * hj
            f[i] = acc_f
        for i in range(4):  # eq (21), explicit Euler: W_i += dt * gamma * h_i * s_i
            sc = kk * s[i]
            for j in range(pr):
                st[wo + i * pr + j] = st[wo + i * pr + j] + st[ho + i * pr + j] * sc
    a = tmp[18:22]
    if eq19:  # u = M0 (k1 s + k2 s') + f^, as printed
        for i in range(4):
            a[i] = k1 * s[i] + k2 * sd[i]
        matvec4_k(p, 12, a, u)
        for i in range(4):
            u[i] = u[i] + f[i]
    else:
        for i in range(4):
            a[i] = k1 * s[i] + k2 * (1.0 if s[i] > 0 else (-1.0 if s[i] < 0 else 0.0)) + f[i]
        matvec4_k(p, 12, a, u)
    for i in range(4):
        sf[i] = s[i]
        sf[4 + i] = f[i]
    return active


@jit
def _reset(p: Arr, st: Arr) -> None:
    pr = int(p[9])
    for i in range(4 * pr):
        st[i] = 0.0
    st[4 * pr + 4] = 0.0  # no s_prev: s' = 0 on the next step


def _w_norm(p: Arr, st: Arr) -> float:
    """The scalar w_norm: sqrt(np.vdot(W, W)) over the (4, width) weight matrix, in the same call."""
    pw = int(p[9])
    return math.sqrt(float(np.vdot(st[: 4 * pw].reshape(4, pw), st[: 4 * pw].reshape(4, pw))))


BatchNNASMC.kernel = Kernel(_pack, _step, _reset, _w_norm)
