"""Host side: wrapped encoder counts -> continuous multi-turn angle.

``WheelFeedback.Angle`` is sent modulo 2^24 counts of 1e-4 rad (±838.86 rad), like an encoder
register. The unwrapper keeps an integer count, so there is no floating-point drift however long
the run. Between two samples the angle must change by less than half the range: for the native
protocol 838 rad, i.e. up to 838 / (65.5 rad/s) ≈ 12.8 s of lost feedback at top speed. The same
class unwraps other encoders (e.g. DJI's 13-bit rotor angle) with other ``bits``/``lsb_rad``.
"""

from __future__ import annotations

__all__ = ["AngleUnwrapper", "ANGLE_LSB_RAD", "ANGLE_BITS"]

#: LSB of WheelFeedback.Angle, rad (DBC scale).
ANGLE_LSB_RAD: float = 1e-4
#: Width of WheelFeedback.Angle, bits.
ANGLE_BITS: int = 24


class AngleUnwrapper:
    """One per wheel. ``update(wrapped_angle_rad)`` returns the multi-turn angle, rad.

    The first sample is taken as the absolute angle (interpreted as signed, so the native ±838 rad
    range covers a robot that starts near zero); later samples add the shortest signed difference
    modulo 2^bits counts.
    """

    __slots__ = ("_last", "_total", "_span", "_half", "lsb_rad")

    def __init__(self, bits: int = ANGLE_BITS, lsb_rad: float = ANGLE_LSB_RAD) -> None:
        if bits < 2 or not lsb_rad > 0:
            raise ValueError("need bits >= 2 and lsb_rad > 0")
        self._span = 1 << bits
        self._half = 1 << (bits - 1)
        self.lsb_rad = lsb_rad
        self._last: int | None = None
        self._total = 0  # counts of lsb_rad

    def update_counts(self, counts: int) -> float:
        """Feed a raw wrapped count (signed or unsigned, any int); return the multi-turn angle, rad."""
        span, half = self._span, self._half
        counts &= span - 1
        if self._last is None:
            self._total = counts - span if counts >= half else counts
        else:
            self._total += ((counts - self._last + half) & (span - 1)) - half
        self._last = counts
        return self._total * self.lsb_rad

    def peek(self, wrapped_angle_rad: float) -> float:
        """The multi-turn angle `update` would return, without changing any state (for a receiver
        that wants to check a sample's plausibility before it accepts it)."""
        counts = round(wrapped_angle_rad / self.lsb_rad) & (self._span - 1)
        if self._last is None:
            total = counts - self._span if counts >= self._half else counts
        else:
            total = self._total + ((counts - self._last + self._half) & (self._span - 1)) - self._half
        return total * self.lsb_rad

    def update(self, wrapped_angle_rad: float) -> float:
        """Feed a decoded wrapped angle (``raw * lsb_rad``); return the multi-turn angle, rad."""
        # The decoded angle is raw * lsb exactly, so rounding recovers the raw count exactly.
        return self.update_counts(round(wrapped_angle_rad / self.lsb_rad))

    @property
    def angle_rad(self) -> float | None:
        """Last multi-turn angle, rad (None before the first sample)."""
        return None if self._last is None else self._total * self.lsb_rad

    @property
    def counts(self) -> int:
        """Last multi-turn angle in counts of ``lsb_rad``."""
        return self._total

    def reset(self) -> None:
        """Forget history: the next sample is taken as absolute again."""
        self._last = None
        self._total = 0
