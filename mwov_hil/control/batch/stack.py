"""Batched control.stack.ControlStack: odometry -> outer PID -> inner controller -> torque guard.

Built from N ordinary ControlStack objects (each made by scenarios.build.build_stack), so gains,
limits and the inner controllers' parameters are exactly the single run's. The reference comes from
a trajectories.batch.BatchReference over the members' trajectories.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

import mwov_hil.libm as libm
from mwov_hil.control.batch import make_batch_inner
from mwov_hil.control.batch.base import Arr, Batched
from mwov_hil.control.batch.odometry import BatchOdometry
from mwov_hil.control.batch.outer_pid import BatchOuterPID
from mwov_hil.control.batch.pymath import py_clamp
from mwov_hil.control.stack import ControlStack
from mwov_hil.trajectories.batch import BatchReference


class BatchStack(Batched):
    """Member j equals `stacks[j]` stepped with member j's measurements.

    Raises ValueError when the stacks cannot share a batch (different inner controller kinds or
    control periods) or NoBatchedController when the inner controller has no batched twin.
    """

    def __init__(self, stacks: Sequence[ControlStack]) -> None:
        names = {s.inner.name for s in stacks}
        if len(names) != 1:
            raise ValueError(f"members of one batch must use one controller, got {sorted(names)}")
        dts = {s.dt for s in stacks}
        if len(dts) != 1:
            raise ValueError(f"members of one batch must share the control period, got {sorted(dts)}")
        self.n = len(stacks)
        self.dt = stacks[0].dt
        self.name = stacks[0].inner.name
        self.inner = make_batch_inner(self.name, [s.inner for s in stacks])
        self.outer = BatchOuterPID([s.outer for s in stacks])
        self.odom = BatchOdometry([s.odom for s in stacks])
        self.ref = BatchReference([s.traj for s in stacks], self.dt)
        self.shared("r4", [s._r4 for s in stacks])
        self.shared("r4k", [s._r4k for s in stacks])
        self.shared("limit", [s.guard.limit for s in stacks])
        self.state(q_d=np.zeros((4, self.n)), qd_dot=np.zeros((4, self.n)), qd_ddot=np.zeros((4, self.n)),
                   faults=np.zeros(self.n, dtype=np.int64))
        self.first = True
        self.pose: tuple[Arr, Arr, Arr] = (self.odom.x, self.odom.y, self.odom.phi)
        self.r: tuple = ((0.0, 0.0, 0.0),) * 3

    def take(self, idx: Arr) -> None:
        super().take(idx)
        for part in (self.inner, self.outer, self.odom, self.ref):
            part.take(idx)

    def step(self, k: int, q: Arr, qdot: Arr) -> Arr:
        """Control period k (t = k dt): measured (4, N) wheel angles and speeds -> (4, N) torques."""
        t = k * self.dt
        pose = self.odom.update(q)
        self.pose = pose
        w1, w2, w3, w4 = qdot
        r4 = self.r4
        bx, by = r4 * (-w1 + w2 - w3 + w4), r4 * (w1 + w2 + w3 + w4)
        c, s = libm.cos(pose[2]), libm.sin(pose[2])
        vel_w = (c * bx - s * by, s * bx + c * by, self.r4k * (-w1 - w2 + w3 + w4))
        ref = self.ref.sample(k, t)
        self.r = ref
        wd, ad = self.outer.update(ref, pose, vel_w)  # type: ignore[arg-type]
        if self.first:
            self.q_d = q.copy()
            self.first = False
        else:
            h = 0.5 * self.dt  # trapezoid: q_d integrates the commanded wheel speed
            self.q_d = self.q_d + h * (self.qd_dot + wd)
        self.qd_dot, self.qd_ddot = wd, ad
        u = self.inner.update(q, qdot, self.q_d, wd, ad)
        # control.guard.TorqueGuard: any non-finite wheel zeroes the whole command and restarts the
        # inner controller; otherwise clamp to +-limit
        bad = ~np.isfinite(u).all(axis=0)
        lim = self.limit
        u = py_clamp(u, -lim, lim)
        if bad.any():
            u = np.where(bad, 0.0, u)
            self.faults = self.faults + bad
            self.inner.reset(bad)
        return u
