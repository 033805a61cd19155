"""A fixed-rate loop on absolute deadlines: sleep to just before the deadline, then spin.

Measured on a 2-vCPU VM (docs/performance.md): an absolute-deadline `time.sleep` alone wakes 73 us late at
the median and 180 us at p99; sleeping to deadline - 200 us and spinning the rest gives ~0.1 us at the
median. Most of that lateness is the kernel's default 50 us timer slack: `start()` sets the thread's
slack to 1 ns (sched.set_timer_slack), after which a plain sleep wakes 15 / 33 us late at p50 / p99,
so a 50 us spin suffices (5 % of a core at 1 kHz instead of 20 %). With `adaptive_spin` the loop learns how late
its own sleeps wake (the overshoot, measured each wake-up) and sleeps to deadline - margin, where margin is the
5th largest overshoot of the last 1000 sleeps + 5 us (at least 10 us, at most `spin_s`). A sleep that wakes
later than margin - 5 us puts the margin back to spin_s at once and holds it there for the next 1000 sleeps:
the timer's lateness comes in bursts (another process's load), and a margin lowered for a quiet spell would
otherwise make the burst's cycles late until the window caught up (measured: lateness p99 3 -> 140 us); the
margin is worked out where half a period is left before the deadline, never between wake-up and deadline. Where
the timer is good (SCHED_FIFO, quiet: 12 / 24 us at p50 / p99 here) the spin is ~15 us instead of ~38; until
1000 sleeps are seen, and wherever the timer is worse, the margin is spin_s: no worse than without it.
Deadlines are k * period from the start, so the
loop never drifts. On an overrun (woken past a
later deadline) it skips to the next future deadline, never bursts to catch up, and counts the
deadlines it skipped.
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass

import numpy as np


#: adaptive spin (module docstring): the window of sleeps, which of its largest overshoots sets the margin, the
#: guard added to it, the smallest margin, and how often (in sleeps) the margin is recomputed
ADAPT_WINDOW, ADAPT_RANK, ADAPT_GUARD_S, ADAPT_MIN_S, ADAPT_EVERY = 1000, 5, 5e-6, 10e-6, 100


class RateLoop:
    def __init__(self, period_s: float, spin_s: float = 200e-6, clock=time.perf_counter, sleep=time.sleep,
                 adaptive_spin: bool = False) -> None:
        if not period_s > 0:
            raise ValueError(f"loop period must be > 0, got {period_s}")
        self.period = float(period_s)
        self.spin = max(0.0, min(float(spin_s), self.period))
        #: how long before a deadline the loop wakes to spin: `spin`, or learned (adaptive_spin)
        self.margin = self.spin
        self.adaptive = bool(adaptive_spin) and self.spin > ADAPT_MIN_S
        self._over: list[float] = []  # the latest ADAPT_WINDOW sleep overshoots (s), a ring
        self._over_n = 0
        self._hold_until = ADAPT_WINDOW  # no margin below spin_s before this many sleeps
        self._due = False
        self.lowered = 0  # times the margin was set below spin_s (adaptive_spin)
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

    def _learn(self, overshoot_s: float) -> None:
        """One sleep's overshoot; every ADAPT_EVERY sleeps (once the window is full) the margin is set again."""
        over, n = self._over, self._over_n
        if len(over) < ADAPT_WINDOW:
            over.append(overshoot_s)
        else:
            over[n % ADAPT_WINDOW] = overshoot_s
        n += 1
        self._over_n = n
        if overshoot_s + ADAPT_GUARD_S > self.margin and self.margin < self.spin:
            # late, or nearly: the timer got worse (load came back); the full spin at once, and for a whole
            # window of sleeps, so that a burst of late wake-ups costs one late cycle, not a hundred
            self.margin = self.spin
            self._hold_until = n + ADAPT_WINDOW
        elif n >= self._hold_until and n % ADAPT_EVERY == 0:
            self._due = True  # (worked out at the next wait's start, in the slack, not between wake-up and deadline)

    def _relearn(self) -> None:
        self._due = False
        if self._over_n >= self._hold_until:  # (no late sleep since it was asked for)
            q = heapq.nlargest(ADAPT_RANK, self._over)[-1]
            self.margin = min(self.spin, max(ADAPT_MIN_S, q + ADAPT_GUARD_S))
            self.lowered += self.margin < self.spin

    def deadline(self, k: int | None = None) -> float:
        return self.t0 + (self.k if k is None else k) * self.period

    def wait(self) -> tuple[int, float]:
        """Wait for the next deadline. Returns (cycle index k, lateness in s of this wake-up)."""
        clock, period = self.clock, self.period
        target = self.t0 + self.k * period
        now = clock()
        if self._due and target - now > 0.5 * period:
            # (~50 us on a loaded host: only where half a period is left, or it would make this cycle late, and
            # every 100th cycle is the p99; else at a later wait)
            self._relearn()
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
            remaining = target - now - self.margin
            woke = 0.0
            if remaining > 0:
                self.sleep(remaining)
                woke = clock()
            while clock() < target:
                pass
            if woke and self.adaptive:  # (after the deadline: nothing runs between the wake-up and the deadline)
                late = clock() - target
                self._learn(woke - now - remaining)
                k = self.k
                self.k += 1
                return k, late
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
