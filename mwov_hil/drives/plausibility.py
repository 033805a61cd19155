"""Encoder plausibility, the same for every drive: reject a sample no real wheel could produce.

A frame can pass every check its protocol has (CAN's CRC-15, our CRC-8) and still carry a wild value:
an encoder glitch, a bad ADC read, a position reference the drive restarted. A sample is rejected
when the angle moved more than the fastest possible wheel could in the time `T` since the last
accepted sample (|dtheta| > MAX_SPEED * T + MARGIN), or the speed changed more than the largest
possible acceleration allows (|dv| > MAX_ACCEL * T + MARGIN); the previous sample is kept (ride
through). (The reported speed is not used to tighten the angle bound: a drive's speed estimate lags
or is averaged, and a drive whose speed is mis-scaled would then lose every sample.)

`T` is counted in control cycles, so lockstep and real time judge alike; in real time a drive that
knows when a sample can have been measured also gives that window, and `T` is at least the time from
the earliest the last accepted sample can have been taken to the latest this one can: a moteus reply
(after its command was sent, before it was read: a host stalled between a query and its reply, the
cycle count standing still while the wheel moves, is not a glitch), an ODrive estimate (its bus
timestamp: a host stall delivers the stall's frames in one poll, in one cycle, 10 ms apart by their
stamps). So after a stall the first sample is judged over the whole stall. The drives whose frames carry no
time they can use (native, CiA 402, DJI C620) give their filters the time between two polls beyond their cycles'
(drives/base.py `credit_freeze`): a host that froze between the pacer's wake-up and the poll does not make the
wheels' motion in the freeze a glitch.

Nothing is accepted because the filter forgot its last sample: `max_run` rejections in a row are
taken as real (re-synchronise, so a genuine jump cannot lock a wheel out for ever), and that is
counted (`resyncs`) and reported by the drive, with the size of the jump.
"""

from __future__ import annotations

from dataclasses import dataclass

MAX_SPEED_RAD_S = 70.0  # above the native protocol's +-65.5 rad/s range: any larger apparent speed is a glitch
MAX_ACCEL_RAD_S2 = 5000.0  # ~5x what the torque limit and the paper's disturbance can produce
MARGIN_RAD = 0.05
MARGIN_RAD_S = 1.0


@dataclass
class Plausibility:
    """One wheel's filter. `check(angle, velocity, cycle, window_s)` -> True to accept the sample."""

    dt: float = 1e-3
    max_speed_rad_s: float = MAX_SPEED_RAD_S
    max_accel_rad_s2: float = MAX_ACCEL_RAD_S2
    max_run: int = 3
    rejected: int = 0
    resyncs: int = 0
    #: the jump (rad) and the time it was judged over (s) of the newest re-synchronisation
    last_resync: tuple[float, float] = (0.0, 0.0)
    _angle: float = 0.0
    _velocity: float = 0.0
    _cycle: int | None = None
    _run: int = 0
    _earliest_s: float | None = None

    def elapsed(self, cycle: int, window_s: tuple[float, float] | None) -> float:
        """Seconds since the last accepted sample: the longer of the cycle clock and the windows."""
        assert self._cycle is not None
        e = max(cycle - self._cycle, 1) * self.dt
        if window_s is not None and self._earliest_s is not None:
            e = max(e, window_s[1] - self._earliest_s)
        return e

    def check(self, angle_rad: float, velocity_rad_s: float, cycle: int,
              window_s: tuple[float, float] | None = None) -> bool:
        """:param window_s: (earliest, latest) time the sample can have been measured, on one clock of
            the drive's choosing (real time only; None: judge by cycles alone)."""
        if self._cycle is not None:
            if window_s is None:  # (elapsed() written out for the common case: this runs for every sample)
                d = cycle - self._cycle
                e = (d if d > 1 else 1) * self.dt
            else:
                e = self.elapsed(cycle, window_s)
            bad = (abs(angle_rad - self._angle) > self.max_speed_rad_s * e + MARGIN_RAD
                   or abs(velocity_rad_s - self._velocity) > self.max_accel_rad_s2 * e + MARGIN_RAD_S)
            if bad and self._run < self.max_run:
                self.rejected += 1
                self._run += 1
                return False
            if bad:
                self.resyncs += 1
                self.last_resync = (angle_rad - self._angle, e)
        self._run = 0
        self._angle, self._velocity, self._cycle = angle_rad, velocity_rad_s, cycle
        self._earliest_s = None if window_s is None else window_s[0]
        return True
