"""Case 2 of section 5 (and experiment 2): x = a sin(w t), y = b sin(2 w t), phi = 0."""

from __future__ import annotations

import math

from mwov_hil.trajectories.base import Trajectory


class Lemniscate(Trajectory):
    name = "lemniscate"

    def __init__(self, ax_m: float = 2.0, ay_m: float = 2.0, omega_rad_s: float = 0.25, phi_rad: float = 0.0) -> None:
        self.ax, self.ay, self.w, self.phi = float(ax_m), float(ay_m), float(omega_rad_s), float(phi_rad)
        self.default_duration_s = 2.0 * math.pi / self.w  # one full figure-eight (25.1 s for the paper)

    def sample(self, t: float):
        w = self.w
        s1, c1 = math.sin(w * t), math.cos(w * t)
        s2, c2 = math.sin(2 * w * t), math.cos(2 * w * t)
        return (
            (self.ax * s1, self.ay * s2, self.phi),
            (self.ax * w * c1, 2 * self.ay * w * c2, 0.0),
            (-self.ax * w * w * s1, -4 * self.ay * w * w * s2, 0.0),
        )
