"""The set-up shared by the learning SMC + ESO controllers (nnasmc_eso.py, nnasmc_ripple.py): per-wheel
lattices of triangular basis functions on the roller phase theta = per_rev q, taught by a signal
high-passed with two first-order sections, and an observer that holds while the loop is frozen."""

from __future__ import annotations

import math

from mwov_hil.control.base import Vec4
from mwov_hil.control.smc_eso import SMCESO

TWO_PI = 2.0 * math.pi


class PhaseLatticeSMCESO(SMCESO):
    """SMCESO plus a network whose state `_init_network()` (re)creates; `reset()` also resets it."""

    has_nn = True

    def _setup_phase(self, per_rev: int, n_knots: int, learn_hp_rad_s: float) -> float:
        """Check and keep the roller count, set the high-pass coefficient (exp(-w_c dt), 0 for no
        high-pass) and return the scale from wheel angle to lattice coordinate (mod n_knots)."""
        if isinstance(per_rev, bool) or not (isinstance(per_rev, int) and per_rev >= 1):
            raise ValueError(f"need an integer per_rev >= 1 (rollers per revolution), got {per_rev!r}")
        self.per_rev = per_rev
        self._hp_a = math.exp(-float(learn_hp_rad_s) * self.dt) if learn_hp_rad_s > 0 else 0.0
        return per_rev * n_knots / TWO_PI

    def _init_network(self) -> None:
        raise NotImplementedError

    def step_finite(self, q: Vec4, qdot: Vec4, q_d: Vec4, qd_dot: Vec4, qd_ddot: Vec4) -> list[float]:
        """`update` for finite angles and speeds."""
        raise NotImplementedError

    def update(self, q: Vec4, qdot: Vec4, q_d: Vec4, qd_dot: Vec4, qd_ddot: Vec4) -> list[float]:
        try:
            return self.step_finite(q, qdot, q_d, qd_dot, qd_ddot)
        except (ValueError, OverflowError):
            # a non-finite angle or speed has no knot on the lattice (math.floor and int raise): the
            # command is non-finite, so the torque guard zeroes it and restarts the controller
            # (control/stack.py), as for every other controller's NaN. (The state it left half-stepped
            # is reset by that restart.)
            return [math.nan] * 4

    def reset(self) -> None:
        super().reset()
        self._init_network()

    @property
    def nn_active(self) -> bool:
        return True  # two triangular basis functions of a lattice are non-zero at every angle

    def held(self, qdot: Vec4) -> tuple[list[float], list[float]]:
        """While frozen (base.py): the observer's speed follows the wheel, its disturbance states hold;
        returns (speed used by the law, disturbance for the coming period)."""
        self.eso.track(qdot)
        return self.estimates(qdot)
