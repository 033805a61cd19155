"""The references of N batched runs at one time: (r, r', r'') with each component a float (when
all members follow the same trajectory) or an (N,) array.

Members that share a trajectory (same kind and parameters) get one scalar `sample(t)` per step.
Members of the analytic kinds with different parameters are evaluated together as arrays, with the
scalar classes' expressions in their order (numpy's sin/cos are libm's, as math's are), so member
j's reference equals its own trajectory's bit for bit. Other kinds fall back to one scalar call per
distinct trajectory per step.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np

import mwov_hil.libm as libm
from mwov_hil.trajectories.base import Trajectory
from mwov_hil.trajectories.circle_spin import CircleSpin
from mwov_hil.trajectories.lemniscate import Lemniscate
from mwov_hil.trajectories.s_curve import SCurve

Arr = np.ndarray


def _lemniscate(p: dict[str, Arr], t: float) -> list[Any]:
    ax, ay, w, phi = p["ax"], p["ay"], p["w"], p["phi"]
    s1, c1 = libm.sin(w * t), libm.cos(w * t)
    s2, c2 = libm.sin(2 * w * t), libm.cos(2 * w * t)
    return [ax * s1, ay * s2, phi, ax * w * c1, 2 * ay * w * c2, 0.0, -ax * w * w * s1, -4 * ay * w * w * s2, 0.0]


def _s_curve(p: dict[str, Arr], t: float) -> list[Any]:
    v, phi = p["v"], p["phi"]
    x = v * t
    y = libm.sin(0.5 * x) + 0.5 * x + 1.0
    dy = (0.5 * libm.cos(0.5 * x) + 0.5) * v
    ddy = -0.25 * libm.sin(0.5 * x) * v * v
    return [x, y, phi, v, dy, 0.0, 0.0, ddy, 0.0]


def _circle_spin(p: dict[str, Arr], t: float) -> list[Any]:
    r, w, pr = p["r"], p["w"], p["pr"]
    s, c = libm.sin(w * t), libm.cos(w * t)
    return [r * s, r * (1.0 - c), pr * t, r * w * c, r * w * s, pr, -r * w * w * s, r * w * w * c, 0.0]


#: trajectory class -> (its parameter attributes, the array form of its `sample`)
VECTORISED: dict[type, tuple[tuple[str, ...], Callable[[dict[str, Arr], float], list[Any]]]] = {
    Lemniscate: (("ax", "ay", "w", "phi"), _lemniscate),
    SCurve: (("v", "phi"), _s_curve),
    CircleSpin: (("r", "w", "pr"), _circle_spin),
}


def _key(tr: Trajectory) -> str:
    return f"{type(tr).__module__}.{type(tr).__qualname__}:{sorted(vars(tr).items())!r}"


class BatchReference:
    """`sample(k, t)` -> ((x, y, phi), (x', y', phi'), (x'', y'', phi'')) for all members at t = k dt."""

    def __init__(self, trajectories: Sequence[Trajectory], dt: float) -> None:
        self.dt = dt
        self._trajs = list(trajectories)
        self._plan()

    def _plan(self) -> None:
        trs = self._trajs
        self.n = len(trs)
        keys = [_key(t) for t in trs]
        uniq = dict.fromkeys(keys)
        self.single = trs[0] if len(uniq) == 1 else None
        self.vector: list[tuple[Arr, Callable, dict[str, Arr]]] = []
        self.groups: list[tuple[Arr, Trajectory]] = []
        if self.single is not None:
            return
        done = np.zeros(self.n, dtype=bool)
        for cls, (attrs, fn) in VECTORISED.items():
            idx = np.array([j for j, t in enumerate(trs) if type(t) is cls], dtype=np.int64)
            if idx.size:
                params = {a: np.array([getattr(trs[j], a) for j in idx], dtype=float) for a in attrs}
                self.vector.append((idx, fn, params))
                done[idx] = True
        for key in uniq:
            idx = np.array([j for j, k in enumerate(keys) if k == key and not done[j]], dtype=np.int64)
            if idx.size:
                self.groups.append((idx, trs[int(idx[0])]))

    def take(self, idx: Arr) -> None:
        self._trajs = [self._trajs[int(j)] for j in idx]
        self._plan()

    def sample(self, k: int, t: float) -> tuple[tuple[Any, Any, Any], ...]:
        if self.single is not None:
            (a, b, c), (d, e, f), (g, h, i) = self.single.sample(t)
            return (a, b, c), (d, e, f), (g, h, i)
        out = np.empty((9, self.n))
        for idx, fn, params in self.vector:
            vals = fn(params, t)
            for row, v in enumerate(vals):
                out[row, idx] = v
        for idx, tr in self.groups:
            r = tr.sample(t)
            out[:, idx] = np.array([*r[0], *r[1], *r[2]], dtype=float)[:, None]
        return (out[0], out[1], out[2]), (out[3], out[4], out[5]), (out[6], out[7], out[8])
