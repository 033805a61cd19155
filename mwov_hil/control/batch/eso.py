"""Batched control.eso: the wheel LESO and the applied-acceleration anti-windup, for N members.

Numpy (BatchESO, applied_accel) and the compiled kernels' helpers (eso_step, applied_accel_k),
each the scalar code's arithmetic in its order. All members of a batch share the number of
extended states (the controllers' group_key).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from mwov_hil.control.batch.base import Arr, Batched, shared_matrix
from mwov_hil.control.batch.jit import jit
from mwov_hil.control.batch.pymath import py_clamp
from mwov_hil.control.eso import WheelESO


class BatchESO(Batched):
    """Member j equals WheelESO j. `z` is (n, 4, N): z[0] speeds, z[1] disturbances, z[2] d'."""

    def __init__(self, esos: Sequence[WheelESO]) -> None:
        ns = {e.n_ext for e in esos}
        if len(ns) != 1:
            raise ValueError(f"members of one batch must share the ESO order, got {sorted(ns)}")
        self.n = len(esos)
        self.n_ext = ns.pop()
        self.nz = self.n_ext + 1
        self.shared("dt", [e.dt for e in esos])
        for k in range(self.nz):
            self.shared(f"c{k}", [e.c[k] for e in esos])
            self.shared(f"g{k}", [e.gain[k] for e in esos])
        self.state(axis=-1, z=np.zeros((self.nz, 4, self.n)), started=np.zeros(self.n, dtype=bool))

    def reset(self, mask: Arr | None = None) -> None:
        sel = self._sel(mask)
        self.z[..., sel] = 0.0
        self.started[sel] = False

    def update(self, y: Arr, a_prev: Arr) -> None:
        """WheelESO.update: the first call of a member latches z[0] = y; later ones predict and correct."""
        z = self.z
        new = np.zeros((self.nz, 4, self.n))
        if self.n_ext == 2:
            w, d, dd = z
            wp = w + self.dt * (d + a_prev) + self.c2 * dd
            dp = d + self.dt * dd
            r = y - wp
            new[0], new[1], new[2] = wp + self.g0 * r, dp + self.g1 * r, dd + self.g2 * r
        elif self.n_ext == 1:
            w, d = z
            wp = w + self.dt * (d + a_prev)
            r = y - wp
            new[0], new[1] = wp + self.g0 * r, d + self.g1 * r
        else:
            c = [getattr(self, f"c{k}") for k in range(self.nz)]
            xp = []
            for j in range(self.nz):
                acc: Any = 0.0  # Python's sum() from 0
                for k in range(j, self.nz):
                    acc = acc + c[k - j] * z[k]
                xp.append(acc)
            xp[0] = xp[0] + self.dt * a_prev
            r = y - xp[0]
            for j in range(self.nz):
                new[j] = xp[j] + getattr(self, f"g{j}") * r
        st = self.started
        first = np.zeros((self.nz, 4, self.n))
        first[0] = y
        first[1:] = z[1:]
        self.z = np.where(st, new, first)
        self.started = np.ones(self.n, dtype=bool)


def m0inv_matrix(members: Sequence[Any]) -> Arr:
    return shared_matrix([m._m0inv for m in members])


def applied_accel(m0inv: Arr, a: Arr, u: Arr, limit: Any) -> Arr:
    """eso.applied_accel for (4, N): a where no wheel of a member saturates, else a + M0^-1 (clamp(u) - u),
    the product summed as Python's sum() does (from 0, left to right)."""
    inside = ((u >= -limit) & (u <= limit)).all(axis=0)
    if inside.all():
        return a
    du = py_clamp(u, -limit, limit) - u
    rows = []
    for i in range(4):
        acc: Any = 0.0
        for j in range(4):
            mij = m0inv[i, j] if m0inv.ndim == 2 else m0inv[i, j, :]
            acc = acc + mij * du[j]
        rows.append(a[i] + acc)
    return np.where(inside, a, np.stack(rows))


# --- kernel helpers (compiled with the controllers' kernels) ---

@jit
def eso_step(n_ext: int, dt: float, c: np.ndarray, g: np.ndarray, z: np.ndarray, started: np.ndarray,
             y: np.ndarray, a_prev: np.ndarray, tmp: np.ndarray) -> None:
    """WheelESO.update on one member's state z (n_ext + 1 rows of 4, flattened) and started[0]."""
    n = n_ext + 1
    if started[0] == 0.0:
        started[0] = 1.0
        for i in range(4):
            z[i] = y[i]
        return
    if n_ext == 2:
        c2, g0, g1, g2 = c[2], g[0], g[1], g[2]
        for i in range(4):
            wp = z[i] + dt * (z[4 + i] + a_prev[i]) + c2 * z[8 + i]
            dp = z[4 + i] + dt * z[8 + i]
            r = y[i] - wp
            z[i] = wp + g0 * r
            z[4 + i] = dp + g1 * r
            z[8 + i] = z[8 + i] + g2 * r
        return
    if n_ext == 1:
        g0, g1 = g[0], g[1]
        for i in range(4):
            wp = z[i] + dt * (z[4 + i] + a_prev[i])
            r = y[i] - wp
            z[i] = wp + g0 * r
            z[4 + i] = z[4 + i] + g1 * r
        return
    for i in range(4):
        for j in range(n):
            acc = 0.0
            for k in range(j, n):
                acc = acc + c[k - j] * z[4 * k + i]
            tmp[j] = acc
        tmp[0] = tmp[0] + dt * a_prev[i]
        r = y[i] - tmp[0]
        for j in range(n):
            z[4 * j + i] = tmp[j] + g[j] * r


@jit
def applied_accel_k(m0inv: np.ndarray, a: np.ndarray, u: np.ndarray, limit: float, out: np.ndarray) -> None:
    """eso.applied_accel for one member; m0inv the 16 floats row-major."""
    inside = True
    for i in range(4):
        if not (-limit <= u[i] <= limit):
            inside = False
    if inside:
        for i in range(4):
            out[i] = a[i]
        return
    du0 = (limit if u[0] > limit else -limit if u[0] < -limit else u[0]) - u[0]
    du1 = (limit if u[1] > limit else -limit if u[1] < -limit else u[1]) - u[1]
    du2 = (limit if u[2] > limit else -limit if u[2] < -limit else u[2]) - u[2]
    du3 = (limit if u[3] > limit else -limit if u[3] < -limit else u[3]) - u[3]
    for i in range(4):
        o = 4 * i
        out[i] = a[i] + (0.0 + m0inv[o] * du0 + m0inv[o + 1] * du1 + m0inv[o + 2] * du2 + m0inv[o + 3] * du3)


@jit
def nonfinite_out(q: np.ndarray, qdot: np.ndarray, u: np.ndarray) -> bool:
    """The lattice controllers' answer to a non-finite angle or speed (control/phase_lattice.py): a
    non-finite command, so that the guard restarts the controller. True when it was written (the
    kernel then returns at once: a knot index of a NaN would read outside the weights)."""
    for i in range(4):
        if not (math.isfinite(q[i]) and math.isfinite(qdot[i])):
            for j in range(4):
                u[j] = math.nan
            return True
    return False


def eso_params(e: WheelESO) -> list[float]:
    """[n_ext, dt, c (4, zero-padded), gains (4, zero-padded)] for a kernel's parameter row."""
    c = list(e.c) + [0.0] * (4 - len(e.c))
    g = list(e.gain) + [0.0] * (4 - len(e.gain))
    return [float(e.n_ext), e.dt, *c, *g]
