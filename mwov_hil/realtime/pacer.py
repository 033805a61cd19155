"""Pacing policies for the controller node: when the next control cycle starts (ros2_control's
controller manager picks a sleep policy the same way; the loop body does not branch on it).

- `RealTimePacer`: absolute deadlines on the wall clock (`RateLoop`); after each wake-up it takes in
  the frames that arrived. Overruns skip to the newest deadline and are counted.
- `LockstepPacer`: no clock; the next cycle starts when every wheel has a fresh sample (the emulator
  advances one period per command), so plant and controller move together, deterministically.
- `FreeRunPacer`: no clock, no waiting (simulated time, for node-logic tests over the fake drive).

Both take the drive's `poll(timeout_s, cycle)` and `all_fresh()` as plain callables, so this room
does not depend on the drives.
"""

from __future__ import annotations

import time
from typing import Callable, Protocol

from mwov_hil.errors import MwovHilError

from mwov_hil.realtime.loop import RateLoop

PollFn = Callable[[float, int], int]
ReadyFn = Callable[[], bool]
StopFn = Callable[[], bool]


class PacerTimeout(MwovHilError):
    """Lockstep: no fresh sample from every wheel within the timeout (the message says which cycle)."""


class Pacer(Protocol):
    # read-only for the node: RealTimePacer exposes its RateLoop's counters as properties
    @property
    def overruns(self) -> int: ...

    @property
    def skipped(self) -> int: ...

    @property
    def last_skipped(self) -> int: ...

    def start(self) -> None: ...

    def wait(self, k: int) -> tuple[int, float]:
        """Block until cycle k (or a later one, after an overrun) may start: (cycle, lateness s)."""
        ...


class RealTimePacer:
    def __init__(self, period_s: float, poll: PollFn, spin_s: float = 50e-6,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.loop = RateLoop(period_s, spin_s, clock)
        self.poll = poll

    @property
    def overruns(self) -> int:
        return self.loop.overruns

    @property
    def skipped(self) -> int:
        return self.loop.skipped

    @property
    def last_skipped(self) -> int:
        return self.loop.last_skipped

    def start(self) -> None:
        self.loop.start()

    def wait(self, k: int) -> tuple[int, float]:
        k, lateness = self.loop.wait()
        self.poll(0.0, k)
        return k, lateness


class LockstepPacer:
    """:param timeout_s: how long to wait for the four fresh samples before giving up (PacerTimeout).
    :param stop: returns True when the run was asked to stop (the wait returns at once)."""

    overruns = 0
    skipped = 0
    last_skipped = 0

    def __init__(self, poll: PollFn, ready: ReadyFn, timeout_s: float = 2.0, stop: StopFn | None = None,
                 missing: Callable[[], str] | None = None) -> None:
        self.poll, self.ready, self.timeout = poll, ready, float(timeout_s)
        self.stop = stop or (lambda: False)
        self.missing = missing or (lambda: "some wheels")

    def start(self) -> None:
        return None

    def wait(self, k: int) -> tuple[int, float]:
        clock = time.monotonic
        end = clock() + self.timeout
        while not self.ready():
            if self.stop():
                return k, 0.0
            left = end - clock()
            if left <= 0:
                raise PacerTimeout(f"lockstep: no feedback from {self.missing()} for {self.timeout:g} s at cycle {k}")
            self.poll(min(left, 0.05), k)
        return k, 0.0


class FreeRunPacer:
    """No clock and no freshness requirement: each cycle starts as soon as the last one ended, after
    one non-blocking poll (simulated time: node-logic tests over the in-process fake drive)."""

    overruns = 0
    skipped = 0
    last_skipped = 0

    def __init__(self, poll: PollFn) -> None:
        self.poll = poll

    def start(self) -> None:
        return None

    def wait(self, k: int) -> tuple[int, float]:
        self.poll(0.0, k)
        return k, 0.0
