"""The controller's view of the four drivers: newest valid feedback per wheel and each driver's status.

Encoder plausibility: a frame can pass its CRC and still carry a wild value (an encoder glitch, a
bad ADC read). A sample is rejected as a glitch when the angle moved more than the fastest possible
wheel could in the time since the last accepted sample, or the speed changed more than the largest
possible acceleration allows; the previous sample is kept (ride through). `max_glitches` rejections
in a row are taken as real (re-synchronise) so a genuine jump cannot lock a wheel out for ever.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from mwov_hil.protocol import AngleUnwrapper, DriverState, DriverStatus, FeedbackStatus, WheelFeedback

MAX_SPEED_RAD_S = 70.0  # above the protocol's +-65.5 rad/s range: any larger apparent speed is a glitch
MAX_ACCEL_RAD_S2 = 5000.0  # ~5x what the torque limit and the paper's disturbance can produce
MARGIN_RAD = 0.05
MARGIN_RAD_S = 1.0


@dataclass
class WheelInput:
    node: int
    dt: float = 1e-3
    unwrap: AngleUnwrapper = field(default_factory=AngleUnwrapper)
    angle_rad: float = 0.0
    velocity_rad_s: float = 0.0
    status: FeedbackStatus = FeedbackStatus(0)
    counter: int = -1
    last_cycle: int | None = None  # control cycle in which the newest accepted frame arrived
    fresh: bool = False  # a frame arrived since the last control update consumed it
    frames: int = 0
    glitches: int = 0
    max_glitches: int = 3
    _run: int = 0

    def update(self, fb: WheelFeedback, cycle: int) -> bool:
        """Accept a decoded feedback frame; returns False if it was rejected as a glitch."""
        angle = self.unwrap.peek(fb.angle_rad)
        v = fb.velocity_rad_s
        if self.last_cycle is not None and self._run < self.max_glitches:
            elapsed = max(cycle - self.last_cycle, 1) * self.dt
            if (abs(angle - self.angle_rad) > MAX_SPEED_RAD_S * elapsed + MARGIN_RAD
                    or abs(v - self.velocity_rad_s) > MAX_ACCEL_RAD_S2 * elapsed + MARGIN_RAD_S):
                self.glitches += 1
                self._run += 1
                return False  # the unwrapper stays on the last good sample
        self._run = 0
        self.unwrap.update(fb.angle_rad)
        self.angle_rad = angle
        self.velocity_rad_s = v
        self.status = fb.status
        self.counter = fb.counter
        self.last_cycle = cycle
        self.fresh = True
        self.frames += 1
        return True

    def age(self, cycle: int) -> int:
        """Control periods since the newest accepted frame (a large number if none ever came)."""
        return 1 << 30 if self.last_cycle is None else cycle - self.last_cycle


@dataclass
class DriverView:
    node: int
    status: DriverStatus | None = None
    heartbeats: int = 0

    def update(self, st: DriverStatus) -> None:
        self.status = st
        self.heartbeats += 1

    @property
    def enabled(self) -> bool:
        return self.status is not None and int(self.status.state) == DriverState.ENABLED

    @property
    def state_name(self) -> str:
        if self.status is None:
            return "silent"
        try:
            return DriverState(int(self.status.state)).name.lower()
        except ValueError:
            return f"state {int(self.status.state)}"

    def fault_text(self) -> str:
        from mwov_hil.protocol import DriverFault

        if self.status is None:
            return ""
        bits = DriverFault(int(self.status.faults))
        return ", ".join(b.name.lower() for b in DriverFault if b in bits)
