"""Kinematics of the four-Mecanum-wheel vehicle: eq (1), eq (2) and the world-frame pose update.

Wheel order and signs are exactly those of eq (1):
    w1 = (-vx + vy - (L+W) vw) / R        w2 = ( vx + vy - (L+W) vw) / R
    w3 = (-vx + vy + (L+W) vw) / R        w4 = ( vx + vy + (L+W) vw) / R
Body velocities (vx, vy, vw) are in the body frame O_r; the pose (x, y, phi) is in the fixed frame O.
"""

from __future__ import annotations

import math

import numpy as np

from mwov_hil.model.params import VehicleParams


def inverse_kinematics_matrix(p: VehicleParams) -> np.ndarray:
    """The 4x3 matrix of eq (1): wheel speeds = J1 @ [vx, vy, vw]."""
    lw = p.lw_m
    return (
        np.array(
            [
                [-1.0, 1.0, -lw],
                [1.0, 1.0, -lw],
                [-1.0, 1.0, lw],
                [1.0, 1.0, lw],
            ]
        )
        / p.wheel_radius_m
    )


def forward_kinematics_matrix(p: VehicleParams) -> np.ndarray:
    """The 3x4 matrix of eq (2): [vx, vy, vw] = J2 @ wheel speeds. J2 @ J1 = I (a left inverse)."""
    k = 1.0 / p.lw_m
    return (p.wheel_radius_m / 4.0) * np.array(
        [
            [-1.0, 1.0, -1.0, 1.0],
            [1.0, 1.0, 1.0, 1.0],
            [-k, -k, k, k],
        ]
    )


def roller_null_mode() -> np.ndarray:
    """Wheel-speed direction that eq (2) maps to zero body motion (the rollers absorb it)."""
    return np.array([1.0, -1.0, -1.0, 1.0]) / 2.0


def body_to_wheels(p: VehicleParams, v_body: np.ndarray) -> np.ndarray:
    """Eq (1)."""
    return inverse_kinematics_matrix(p) @ np.asarray(v_body, dtype=float)


def wheels_to_body(p: VehicleParams, omega: np.ndarray) -> np.ndarray:
    """Eq (2)."""
    return forward_kinematics_matrix(p) @ np.asarray(omega, dtype=float)


def body_to_world(phi: float, vx: float, vy: float) -> tuple[float, float]:
    """Rotate a body-frame planar vector into the world frame by heading phi."""
    c, s = math.cos(phi), math.sin(phi)
    return c * vx - s * vy, s * vx + c * vy


def world_to_body(phi: float, vx: float, vy: float) -> tuple[float, float]:
    """Rotate a world-frame planar vector into the body frame by heading phi."""
    c, s = math.cos(phi), math.sin(phi)
    return c * vx + s * vy, -s * vx + c * vy


def wrap_angle(a: float) -> float:
    """Wrap to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


class Odometry:
    """Dead reckoning from wheel-angle increments (eq 2) in the world frame.

    Each step applies the body displacement d = J2 dq as a constant twist: the world displacement is
    Rot(phi + dphi/2) d sinc(dphi/2), the exact arc, not the chord. Integrating angle *increments*
    (not sampled speeds) means quantised speed samples never accumulate into drift.
    """

    __slots__ = ("_r4", "_k", "x", "y", "phi", "_q_prev")

    def __init__(self, p: VehicleParams, pose0: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        self._r4 = p.wheel_radius_m / 4.0
        self._k = 1.0 / p.lw_m
        self.x, self.y, self.phi = (float(v) for v in pose0)
        self._q_prev: list[float] | None = None

    def reset(self, pose0: tuple[float, float, float], q0: "list[float] | None" = None) -> None:
        self.x, self.y, self.phi = (float(v) for v in pose0)
        self._q_prev = None if q0 is None else [float(v) for v in q0]

    def update(self, q: "list[float]") -> tuple[float, float, float]:
        """Advance with the newest wheel angles q (rad). The first call only latches q."""
        if self._q_prev is None:
            self._q_prev = [q[0], q[1], q[2], q[3]]
            return self.x, self.y, self.phi
        qp = self._q_prev
        d1, d2, d3, d4 = q[0] - qp[0], q[1] - qp[1], q[2] - qp[2], q[3] - qp[3]
        qp[0], qp[1], qp[2], qp[3] = q[0], q[1], q[2], q[3]
        r4 = self._r4
        dx_b = r4 * (-d1 + d2 - d3 + d4)
        dy_b = r4 * (d1 + d2 + d3 + d4)
        dphi = r4 * self._k * (-d1 - d2 + d3 + d4)
        half = 0.5 * dphi
        # sinc(half) = sin(half)/half; series below 1e-4 rad where the quotient loses digits
        k = 1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half
        mid = self.phi + half
        c, s = k * math.cos(mid), k * math.sin(mid)
        self.x += c * dx_b - s * dy_b
        self.y += s * dx_b + c * dy_b
        self.phi += dphi
        return self.x, self.y, self.phi
