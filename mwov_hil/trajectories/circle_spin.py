"""A circle driven while the heading turns at a constant rate: translation and rotation together.

x = r sin(w t), y = r (1 - cos(w t)), phi = phi_rate t. It exercises the body-frame rotation of the
outer loop and the Coriolis term of the plant, which the paper's trajectories (phi = 0) never do.
"""

from __future__ import annotations

import math

from mwov_hil.trajectories.base import Trajectory


class CircleSpin(Trajectory):
    name = "circle-spin"
    default_duration_s = 20.0

    def __init__(self, radius_m: float = 1.0, omega_rad_s: float = 0.5, phi_rate_rad_s: float = 0.6) -> None:
        self.r, self.w, self.pr = float(radius_m), float(omega_rad_s), float(phi_rate_rad_s)

    def sample(self, t: float):
        r, w = self.r, self.w
        s, c = math.sin(w * t), math.cos(w * t)
        return (
            (r * s, r * (1.0 - c), self.pr * t),
            (r * w * c, r * w * s, self.pr),
            (-r * w * w * s, r * w * w * c, 0.0),
        )
