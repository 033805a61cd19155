"""Case 1 of section 5: the S-shaped curve x = t, y = sin(0.5 x) + 0.5 x + 1, phi' = 0 (phi = 0)."""

from __future__ import annotations

import math

from mwov_hil.trajectories.base import Trajectory


class SCurve(Trajectory):
    name = "s-curve"
    default_duration_s = 30.0

    def __init__(self, speed_m_s: float = 1.0, phi_rad: float = 0.0) -> None:
        self.v = float(speed_m_s)  # x = v t; the paper has v = 1
        self.phi = float(phi_rad)

    def sample(self, t: float):
        v = self.v
        x = v * t
        y = math.sin(0.5 * x) + 0.5 * x + 1.0
        dy = (0.5 * math.cos(0.5 * x) + 0.5) * v
        ddy = -0.25 * math.sin(0.5 * x) * v * v
        return (x, y, self.phi), (v, dy, 0.0), (0.0, ddy, 0.0)
