"""Last line of defence on every torque the controllers produce: finite, and within the limit."""

from __future__ import annotations

import math


class TorqueGuard:
    """Clamp to +-limit; any non-finite component makes the whole command zero (and is counted).

    A NaN on one wheel means the controller state is unusable, so we do not send the three other
    wheels' numbers either: zero torque on all four is the safe output.
    """

    def __init__(self, limit_nm: float) -> None:
        if not (limit_nm > 0 and math.isfinite(limit_nm)):
            raise ValueError(f"torque limit must be a positive number, got {limit_nm!r}")
        self.limit = float(limit_nm)
        self.saturated = 0  # wheel-steps that hit the limit
        self.nonfinite = 0  # steps replaced by zero torque

    def apply(self, u: "list[float]") -> tuple[list[float], bool]:
        """Return (safe torque, ok). ok is False when the input had a NaN/inf and was zeroed."""
        lim = self.limit
        out = [0.0] * 4
        for i in range(4):
            v = u[i]
            if not math.isfinite(v):
                self.nonfinite += 1
                return [0.0, 0.0, 0.0, 0.0], False
            if v > lim:
                v = lim
                self.saturated += 1
            elif v < -lim:
                v = -lim
                self.saturated += 1
            out[i] = v
        return out, True
