"""The whole controller of fig. 3 as one pure object: odometry -> outer PID -> inner loop -> guard.

`ControlStack.step(t, q, q')` is all the runtime calls each period; it sees numbers only. The offline
simulation, the HIL controller node and a replay of a log build the same stack and feed it the same
numbers, which is why a lockstep HIL run reproduces the simulation.

Two things for a robot's first motion, both pure arithmetic on the stack's own step count:
- `frozen` (an operator stop): `step` still runs the odometry and the outer loop's error, but every
  integrator holds (the outer PID's, the inner controller's: InnerController.frozen), the wheel
  reference q_d follows the measured wheels, and the command is zero. On resume nothing has wound up
  and the inner loop starts from zero wheel-angle error; the outer loop takes up what the pose
  error is then.
- `soft_start_s`: the torque limit ramps linearly from limit/N to the full limit over the first N =
  soft_start_s / dt steps, and again after `restart_soft_start()` (the operator's reset).
- `retime_from(t, ramp_s)` (the resume after a stop): the robot is at rest but the reference, frozen
  mid-motion, is not; so from t on the reference's own time tau runs at a rate alpha that rises
  smoothly from 0 to 1 over ramp_s (alpha = 3u^2 - 2u^3, u = s / ramp_s): tau = t + T (u^3 - u^4 / 2),
  r' = alpha v(tau), r'' = alpha^2 a(tau) + alpha' v(tau), alpha' = 0 at both ends. The reference
  starts at rest and is back on its own schedule, T / 2 late, after the ramp (`trajectory_lag_s`).
"""

from __future__ import annotations

import math
from typing import Any

from mwov_hil.control.base import InnerController
from mwov_hil.control.guard import TorqueGuard
from mwov_hil.control.outer_pid import OuterGains, OuterPID
from mwov_hil.model.kinematics import Odometry
from mwov_hil.model.params import VehicleParams
from mwov_hil.trajectories.base import Trajectory


def _pose(p: "tuple[float, float, float] | list[float]") -> tuple[float, float, float]:
    x, y, phi = p
    return float(x), float(y), float(phi)


class ControlStack:
    def __init__(
        self,
        trajectory: Trajectory,
        inner: InnerController,
        nominal: VehicleParams,
        dt: float,
        pose0: tuple[float, float, float] = (0.0, 0.0, 0.0),
        outer_gains: OuterGains | None = None,
        torque_limit_nm: float = 30.0,
        soft_start_s: float = 0.0,
    ) -> None:
        self.traj = trajectory
        self.inner = inner
        self.p = nominal
        self.dt = float(dt)
        self.pose0 = _pose(pose0)
        self.outer = OuterPID(nominal, dt, outer_gains)
        self.guard = TorqueGuard(torque_limit_nm)
        self.torque_limit_nm = self.guard.limit
        inner.torque_limit_nm = self.guard.limit
        if not (math.isfinite(soft_start_s) and soft_start_s >= 0):
            raise ValueError(f"soft start must be >= 0 s, got {soft_start_s!r}")
        self.soft_start_steps = int(round(soft_start_s / self.dt))
        self._frozen = False
        self.odom = Odometry(nominal, self.pose0)
        self._r4 = nominal.wheel_radius_m / 4.0
        self._r4k = self._r4 / nominal.lw_m
        #: the compiled step (control/compiled_stack.py, set by control.compiled.compile_stack), or None
        self.compiled: Any = None
        self.reset()

    def reset(self, pose0: tuple[float, float, float] | None = None) -> None:
        if pose0 is not None:
            self.pose0 = _pose(pose0)
        self.odom.reset(self.pose0)
        self.outer.reset()
        self.inner.reset()
        self.q_d: list[float] | None = None
        self.qd_dot = [0.0] * 4
        self.qd_ddot = [0.0] * 4
        self.ref = (self.pose0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        self.pose = self.pose0
        self.u = [0.0] * 4
        self.faults = 0
        self.frozen = False
        self.restart_soft_start()
        self._lag = 0.0  # trajectory time behind the caller's time, from finished resume ramps
        self._ramp: tuple[float, float, float] | None = None  # (t0, tau0, T) of the resume ramp in progress
        if self.compiled is not None:
            self.compiled.push()

    def _tau(self, t: float) -> tuple[float, float, float]:
        """(trajectory time, alpha, alpha') at the caller's time t (retime_from)."""
        rp = self._ramp
        if rp is None:
            return t - self._lag, 1.0, 0.0
        t0, tau0, T = rp
        u = (t - t0) / T
        if u >= 1.0:
            self._lag = t0 - tau0 + 0.5 * T
            self._ramp = None
            return t - self._lag, 1.0, 0.0
        if u <= 0.0:
            return tau0, 0.0, 0.0
        return tau0 + T * (u ** 3 - 0.5 * u ** 4), u * u * (3.0 - 2.0 * u), 6.0 * u * (1.0 - u) / T

    def retime_from(self, t: float, ramp_s: float) -> None:
        """From the caller's time t on, the reference speeds up from rest over ramp_s (module docstring)."""
        tau, _, _ = self._tau(t)
        if ramp_s > 0:
            self._ramp = (t, tau, float(ramp_s))
        else:
            self._lag, self._ramp = t - tau, None

    @property
    def trajectory_lag_s(self) -> float:
        """How far the reference's time will be behind the caller's once the ramp in progress ends."""
        rp = self._ramp
        return self._lag if rp is None else rp[0] - rp[1] + 0.5 * rp[2]

    def _sample(self, t: float):
        if self._ramp is None and self._lag == 0.0:
            return self.traj.sample(t)
        tau, a, da = self._tau(t)
        r, v, acc = self.traj.sample(tau)
        if a == 1.0:
            return r, v, acc
        a2 = a * a
        return (r, (a * v[0], a * v[1], a * v[2]),
                (a2 * acc[0] + da * v[0], a2 * acc[1] + da * v[1], a2 * acc[2] + da * v[2]))

    @property
    def frozen(self) -> bool:
        """While True (an operator stop) nothing integrates and `step` commands zero (module docstring)."""
        return self._frozen

    @frozen.setter
    def frozen(self, value: bool) -> None:
        self._frozen = bool(value)
        self.outer.frozen = self._frozen
        self.inner.frozen = self._frozen

    def restart_soft_start(self) -> None:
        """Ramp the torque limit up again from the next step on (the start, an operator's reset)."""
        self._ramp_k = 0
        self._set_limit(self.torque_limit_nm / self.soft_start_steps if self.soft_start_steps else self.torque_limit_nm)

    def _set_limit(self, lim: float) -> None:
        self.guard.limit = lim
        self.inner.torque_limit_nm = lim  # the observers are fed the torque really applied

    @property
    def torque_limit_now_nm(self) -> float:
        return self.guard.limit

    def step(self, t: float, q, qdot) -> list[float]:
        """One control period: measured wheel angles q (rad) and speeds q' (rad/s) -> torques (N*m)."""
        if self.compiled is not None:
            return self.compiled.step(t, q, qdot)
        return self.step_python(t, q, qdot)

    def step_python(self, t: float, q, qdot) -> list[float]:
        """`step` in Python: the reference of the compiled step (and what it runs while frozen)."""
        pose = self.odom.update(q)
        self.pose = pose
        w1, w2, w3, w4 = qdot[0], qdot[1], qdot[2], qdot[3]
        r4 = self._r4
        bx, by = r4 * (-w1 + w2 - w3 + w4), r4 * (w1 + w2 + w3 + w4)
        c, s = math.cos(pose[2]), math.sin(pose[2])
        vel_w = (c * bx - s * by, s * bx + c * by, self._r4k * (-w1 - w2 + w3 + w4))
        ref = self._sample(t)
        self.ref = ref
        wd, ad = self.outer.update(ref, pose, vel_w)
        if self._frozen:
            # an operator stop: the reference of each wheel is where it is, at rest; the inner controller
            # sees that (its measurement-tracking states follow the wheels), its integrators hold
            z4 = [0.0, 0.0, 0.0, 0.0]
            self.q_d = [q[0], q[1], q[2], q[3]]
            self.qd_dot, self.qd_ddot = z4, [0.0, 0.0, 0.0, 0.0]
            self.inner.update(q, qdot, self.q_d, z4, self.qd_ddot)
            self.u = [0.0, 0.0, 0.0, 0.0]
            return self.u
        n = self.soft_start_steps
        if self._ramp_k < n:  # soft start: limit (k+1)/N of the full one at the k-th step
            self._ramp_k += 1
            self._set_limit(self.torque_limit_nm * self._ramp_k / n)
        if self.q_d is None:
            self.q_d = [q[0], q[1], q[2], q[3]]
        else:
            h = 0.5 * self.dt  # trapezoid: q_d integrates the commanded wheel speed
            old = self.qd_dot
            self.q_d = [self.q_d[i] + h * (old[i] + wd[i]) for i in range(4)]
        self.qd_dot, self.qd_ddot = wd, ad
        u, ok = self.guard.apply(self.inner.update(q, qdot, self.q_d, wd, ad))
        if not ok:
            # Non-finite output: the controller's internal state cannot be trusted; start it afresh.
            self.faults += 1
            self.inner.reset()
        self.u = u
        return u

    def safe_stop(self) -> list[float]:
        """The command to send when stopping for any reason."""
        self.u = [0.0, 0.0, 0.0, 0.0]
        return self.u
