"""Batched model.kinematics.Odometry: dead reckoning from wheel-angle increments (eq 2)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

import mwov_hil.libm as libm
from mwov_hil.control.batch.base import Arr, Batched
from mwov_hil.model.kinematics import Odometry


class BatchOdometry(Batched):
    """Member j equals `Odometry` j. All members start together, so the first call latches all."""

    def __init__(self, members: Sequence[Odometry]) -> None:
        self.n = len(members)
        self.shared("r4", [m._r4 for m in members])
        self.shared("k", [m._k for m in members])
        self.state(x=np.array([m.x for m in members]), y=np.array([m.y for m in members]),
                   phi=np.array([m.phi for m in members]), q_prev=np.zeros((4, self.n)))
        self.latched = False

    def update(self, q: Arr) -> tuple[Arr, Arr, Arr]:
        if not self.latched:
            self.q_prev = q.copy()
            self.latched = True
            return self.x, self.y, self.phi
        d = q - self.q_prev
        self.q_prev = q.copy()
        d1, d2, d3, d4 = d
        r4 = self.r4
        dx_b = r4 * (-d1 + d2 - d3 + d4)
        dy_b = r4 * (d1 + d2 + d3 + d4)
        dphi = r4 * self.k * (-d1 - d2 + d3 + d4)
        half = 0.5 * dphi
        with np.errstate(invalid="ignore", divide="ignore"):
            # sinc(half); the series below 1e-4 rad where the quotient loses digits
            kk = np.where(np.abs(half) < 1e-4, 1.0 - half * half / 6.0, libm.sin(half) / half)
        mid = self.phi + half
        c, s = kk * libm.cos(mid), kk * libm.sin(mid)
        self.x = self.x + (c * dx_b - s * dy_b)
        self.y = self.y + (s * dx_b + c * dy_b)
        self.phi = self.phi + dphi
        return self.x, self.y, self.phi
