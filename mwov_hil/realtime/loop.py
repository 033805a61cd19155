"""A fixed-rate loop on absolute deadlines: sleep to just before the deadline, then spin.

Measured on a 2-vCPU VM (docs/performance.md): an absolute-deadline `time.sleep` alone wakes 73 us late at
the median and 180 us at p99; sleeping to deadline - 200 us and spinning the rest gives ~0.1 us at the
median. Most of that lateness is the kernel's default 50 us timer slack: `start()` sets the thread's
slack to 1 ns (sched.set_timer_slack), after which a plain sleep wakes 15 / 33 us late at p50 / p99,
so a 50 us spin suffices (5 % of a core at 1 kHz instead of 20 %). Deadlines are k * period from the start, so the
loop never drifts. On an overrun (woken past a
later deadline) it skips to the next future deadline, never bursts to catch up, and counts the
deadlines it skipped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np


class RateLoop:
    def __init__(self, period_s: float, spin_s: float = 200e-6, clock=time.perf_counter, sleep=time.sleep) -> None:
        if not period_s > 0:
            raise ValueError(f"loop period must be > 0, got {period_s}")
        self.period = float(period_s)
        self.spin = max(0.0, min(float(spin_s), self.period))
        self.clock = clock
        self.sleep = sleep
        self.t0 = 0.0
        self.k = 0  # index of the next deadline
        self.overruns = 0  # cycles that started after a later deadline had already passed
        self.skipped = 0  # deadlines skipped because of overruns
        self.last_skipped = 0  # deadlines skipped by the latest wait()

    def start(self, t0: float | None = None) -> float:
        """Anchor deadline 0 at t0 (default: now). Returns t0."""
        from mwov_hil.realtime.sched import set_timer_slack

        set_timer_slack(1)
        self.t0 = self.clock() if t0 is None else t0
        self.k = 0
        return self.t0

    def deadline(self, k: int | None = None) -> float:
        return self.t0 + (self.k if k is None else k) * self.period

    def wait(self) -> tuple[int, float]:
        """Wait for the next deadline. Returns (cycle index k, lateness in s of this wake-up)."""
        clock, period = self.clock, self.period
        target = self.t0 + self.k * period
        now = clock()
        self.last_skipped = 0
        if now > target + period:
            # We are past the *next* deadline too: skip to the newest deadline, do not burst.
            missed = int((now - target) // period)
            self.k += missed
            self.skipped += missed
            self.last_skipped = missed
            self.overruns += 1
            target = self.t0 + self.k * period
        else:
            remaining = target - now - self.spin
            if remaining > 0:
                self.sleep(remaining)
            while clock() < target:
                pass
        k = self.k
        self.k += 1
        return k, clock() - target


class NaiveLoop:
    """The baseline every benchmark compares against: `time.sleep(period)` after the work."""

    def __init__(self, period_s: float, clock=time.perf_counter) -> None:
        self.period = period_s
        self.clock = clock
        self.k = 0

    def start(self, t0: float | None = None) -> float:
        self.k = 0
        return self.clock()

    def wait(self) -> tuple[int, float]:
        if self.k:
            time.sleep(self.period)
        k = self.k
        self.k += 1
        return k, 0.0


@dataclass
class TimingStats:
    """Summary of a loop's cycle starts: period error = |actual period - nominal|."""

    cycles: int
    period_error_p50_us: float
    period_error_p99_us: float
    period_error_max_us: float
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_max_us: float
    compute_p50_us: float
    compute_p99_us: float
    overruns: int
    skipped: int

    @classmethod
    def from_samples(cls, starts_s: np.ndarray, period_s: float, lateness_s: np.ndarray, compute_s: np.ndarray,
                     overruns: int, skipped: int) -> "TimingStats":
        def pct(a: np.ndarray, q: float) -> float:
            return float(np.percentile(a, q)) * 1e6 if a.size else float("nan")

        err = np.abs(np.diff(starts_s) - period_s) if starts_s.size > 1 else np.zeros(0)
        return cls(
            cycles=int(starts_s.size),
            period_error_p50_us=pct(err, 50), period_error_p99_us=pct(err, 99),
            period_error_max_us=float(err.max()) * 1e6 if err.size else float("nan"),
            lateness_p50_us=pct(lateness_s, 50), lateness_p99_us=pct(lateness_s, 99),
            lateness_max_us=float(lateness_s.max()) * 1e6 if lateness_s.size else float("nan"),
            compute_p50_us=pct(compute_s, 50), compute_p99_us=pct(compute_s, 99),
            overruns=int(overruns), skipped=int(skipped),
        )

    def lines(self) -> list[str]:
        return [
            f"period error p50/p99/max {self.period_error_p50_us:8.1f} / {self.period_error_p99_us:8.1f} / "
            f"{self.period_error_max_us:8.1f} us",
            f"wake-up lateness p50/p99/max {self.lateness_p50_us:6.1f} / {self.lateness_p99_us:8.1f} / "
            f"{self.lateness_max_us:8.1f} us",
            f"compute p50/p99 {self.compute_p50_us:6.1f} / {self.compute_p99_us:6.1f} us",
            f"overruns {self.overruns} ({self.skipped} deadlines skipped) in {self.cycles} cycles",
        ]
