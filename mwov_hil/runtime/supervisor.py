"""The rules that decide, each cycle, whether the controller may act (docs/faults.md has the table).

They read only what every drive provides: each wheel's typed health and the age of its newest sample.

- fault stop   any wheel whose health is not OK (a driver fault, its watchdog, a driver that left its
               torque-producing state by itself, a lost driver), or a hold longer than `max_hold_s`.
               Drivers are never re-enabled within a run: that is an operator's decision.
- hold         a sample older than the ride-through limit: command zero torque (which keeps the
               drivers' own watchdogs fed) and say so; resume by itself when every wheel is fresh.
- ride through a sample 1..stale_periods periods older than expected: control on the last data.
- control      otherwise.
"Expected" age: a drive whose feedback comes every N control periods (`sample_interval_cycles`) has
samples 0..N-1 periods old in normal operation; the limits shift by N - 1.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Callable, Sequence

from mwov_hil.drives.base import WheelHealth, WheelState

MAX_STALE_PERIODS = 100  # ride-through beyond this is flying blind (it used to have no upper bound)


class Verdict(enum.Enum):
    CONTROL = "control"
    RIDE_THROUGH = "ride-through"
    HOLD = "hold"
    FAULT = "fault"


_OK = WheelHealth.OK
_CONTROL = (Verdict.CONTROL, "")  # (the common answer, built once)


@dataclass(frozen=True)
class SupervisorConfig:
    """:param stale_periods: periods of ride-through on old data before holding (1..100, and less
        than max_hold_s).
    :param max_hold_s: a hold longer than this ends the run with a fault stop.
    :raises ValueError: one line."""

    stale_periods: int = 3
    max_hold_s: float = 0.5

    def check(self, dt: float | None = None) -> None:
        if isinstance(self.stale_periods, bool) or not isinstance(self.stale_periods, int) \
                or not 1 <= self.stale_periods <= MAX_STALE_PERIODS:
            raise ValueError(f"stale_periods must be an integer in 1..{MAX_STALE_PERIODS}, got {self.stale_periods!r}")
        if not (0 < self.max_hold_s <= 10.0):
            raise ValueError(f"max_hold_s must be in (0, 10] s, got {self.max_hold_s!r}")
        if dt is not None and self.stale_periods * dt >= self.max_hold_s:
            raise ValueError(f"stale_periods x period ({self.stale_periods * dt:g} s) must be shorter than "
                             f"max_hold_s ({self.max_hold_s:g} s)")


class Supervisor:
    """One run's supervision state. `assess(wheels, k)` -> (verdict, reason); `announce` receives
    (level, text) for the transitions a user should see (hold started, control resumed)."""

    def __init__(self, cfg: SupervisorConfig, dt: float, sample_interval_cycles: int = 1,
                 describe: Callable[[Sequence[WheelState]], str] | None = None,
                 announce: Callable[[str, str], None] | None = None) -> None:
        cfg.check(dt)
        self.cfg, self.dt = cfg, dt
        n = max(1, int(sample_interval_cycles))
        self.expected = n - 1  # normal age of the newest sample, periods
        self.limit = cfg.stale_periods + n - 1
        self.describe = describe or (lambda ws: "; ".join(f"driver {w.wheel} {w.health.name.lower()}"
                                                          for w in ws if w.health != WheelHealth.OK))
        self.announce = announce or (lambda level, text: None)
        self.holding = False
        self.hold_since = 0
        self.hold_cycles = 0
        self.hold_events = 0
        self.ride_through_cycles = 0
        self.last_reason = ""

    def assess(self, wheels: Sequence[WheelState], k: int) -> tuple[Verdict, str]:
        w0, w1, w2, w3 = wheels[0], wheels[1], wheels[2], wheels[3]
        if w0.health != _OK or w1.health != _OK or w2.health != _OK or w3.health != _OK:
            return Verdict.FAULT, self.describe(wheels)
        l0, l1, l2, l3 = w0.last_cycle, w1.last_cycle, w2.last_cycle, w3.last_cycle
        if len(wheels) == 4 and l0 is not None and l1 is not None and l2 is not None and l3 is not None:
            # the four wheels' WheelState.age inline (this runs every cycle): the oldest sample is the worst age
            worst = k - min(l0, l1, l2, l3)
            if worst <= self.expected and not self.holding:
                return _CONTROL
        else:
            worst = max(w.age(k) for w in wheels)
        if worst > self.limit:
            ages = [w.age(k) for w in wheels]
            stale = ",".join(str(w.wheel) for w, a in zip(wheels, ages) if a > self.limit)
            why = f"stale feedback from wheel(s) {stale}"
            if not self.holding:
                self.holding, self.hold_since = True, k
                self.hold_events += 1
                self.announce("warning", f"holding zero torque at t = {k * self.dt:.3f} s: {why}")
            elif (k - self.hold_since) * self.dt > self.cfg.max_hold_s:
                return Verdict.FAULT, f"{why} for more than {self.cfg.max_hold_s:g} s"
            self.hold_cycles += 1
            self.last_reason = why
            return Verdict.HOLD, why
        if self.holding:
            self.holding = False
            self.announce("info", f"resumed control at t = {k * self.dt:.3f} s")
        if worst > self.expected:
            self.ride_through_cycles += 1
            return Verdict.RIDE_THROUGH, ""
        return Verdict.CONTROL, ""
