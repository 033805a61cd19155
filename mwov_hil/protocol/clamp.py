"""Counting of values the encoder had to change before they fit a signal.

cantools raises on out-of-range values (``EncodeError`` strict, ``OverflowError`` non-strict); a
1 kHz control loop must never raise on a torque spike, so the codec saturates instead and counts
every saturation here, per ``"Message.Signal"``, for the run log and the health monitor.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

__all__ = ["ClampStats", "DEFAULT_CLAMP_STATS"]


@dataclass
class ClampStats:
    """How many values were clamped to a signal's range, and how many NaN/inf were replaced by 0.

    Keys are ``"Message.Signal"``, e.g. ``"WheelTorqueCmd.Torque2"``. ``clamped`` counts finite or
    infinite values outside the DBC ``[minimum, maximum]`` that were set to the nearest limit;
    ``non_finite`` counts NaN (any signal), and ±inf or values too large to divide by the LSB on
    wrapping signals (angle, heading); all are sent as 0 because none has a meaningful nearest value.
    """

    clamped: Counter[str] = field(default_factory=Counter)
    non_finite: Counter[str] = field(default_factory=Counter)

    @property
    def total_clamped(self) -> int:
        """Sum of :attr:`clamped` over all signals."""
        return sum(self.clamped.values())

    @property
    def total_non_finite(self) -> int:
        """Sum of :attr:`non_finite` over all signals."""
        return sum(self.non_finite.values())

    def reset(self) -> None:
        """Forget all counts."""
        self.clamped.clear()
        self.non_finite.clear()


#: Used by the ``encode_*`` functions when the caller passes no ``stats`` object.
DEFAULT_CLAMP_STATS = ClampStats()
