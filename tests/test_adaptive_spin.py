"""RateLoop's adaptive spin (realtime/loop.py): the margin before each deadline learned from the loop's own sleeps.
A deterministic fake clock whose sleeps wake a chosen time late: no wall clock, so the fast lane runs it."""

import pytest

from mwov_hil.realtime.loop import RateLoop

from fake_clock import FakeClock


class OvershootClock(FakeClock):
    """A sleep wakes `late(i)` seconds after it was asked to (the i-th sleep)."""

    def __init__(self, late) -> None:
        super().__init__()
        self.late, self.i = late, 0

    def sleep(self, s: float) -> None:
        self.t += s + self.late(self.i)
        self.i += 1


def _run(loop: RateLoop, c: FakeClock, n: int) -> list[float]:
    loop.start()
    out = []
    for _ in range(n):
        out.append(loop.wait()[1])
        c.t += 3e-4  # work
    return out


def test_adaptive_spin_learns_the_timers_overshoot_and_keeps_every_deadline():
    c = OvershootClock(lambda i: 12e-6)
    loop = RateLoop(1e-3, spin_s=50e-6, clock=c, sleep=c.sleep, adaptive_spin=True)
    late = _run(loop, c, 999)
    assert loop.margin == 50e-6  # until a window of sleeps is seen: the fixed spin
    late += _run(loop, c, 1001)[1:]
    assert loop.margin == pytest.approx(17e-6, abs=0.5e-6)  # 12 us + the 5 us guard: ~33 us less spinning per cycle
    assert max(late) < 1e-6  # no deadline missed meanwhile


def test_adaptive_spin_stays_at_spin_s_where_the_timer_is_often_late():
    c = OvershootClock(lambda i: 80e-6 if i % 100 == 7 else 12e-6)  # 1 sleep in 100 wakes 80 us late
    loop = RateLoop(1e-3, spin_s=50e-6, clock=c, sleep=c.sleep, adaptive_spin=True)
    _run(loop, c, 3000)
    assert loop.margin == 50e-6  # the 5th latest of 1000 sleeps is 80 us: never below spin_s


def test_adaptive_spin_lets_only_the_rare_late_sleep_be_late():
    c = OvershootClock(lambda i: 80e-6 if i % 2500 == 7 else 12e-6)  # 1 sleep in 2500 wakes 80 us late
    loop = RateLoop(1e-3, spin_s=50e-6, clock=c, sleep=c.sleep, adaptive_spin=True)
    late = _run(loop, c, 10000)
    c2 = OvershootClock(lambda i: 80e-6 if i % 2500 == 7 else 12e-6)
    fixed = _run(RateLoop(1e-3, spin_s=50e-6, clock=c2, sleep=c2.sleep), c2, 10000)
    # the 4 sleeps that wake 80 us late miss their deadline with the fixed 50 us spin too; no other cycle is late
    assert [i for i, x in enumerate(late) if x > 1e-6] == [i for i, x in enumerate(fixed) if x > 1e-6]
    assert sum(x > 1e-6 for x in late) == 4
    assert loop.margin == pytest.approx(17e-6, abs=0.5e-6)


def test_fixed_spin_is_the_default():
    c = OvershootClock(lambda i: 12e-6)
    loop = RateLoop(1e-3, spin_s=50e-6, clock=c, sleep=c.sleep)
    _run(loop, c, 3000)
    assert loop.margin == 50e-6 and not loop.adaptive


def test_a_late_sleep_puts_the_margin_back_at_once_and_holds_it():
    """The timer's lateness comes in bursts: after a quiet spell (margin learned low) a burst of 40 us wake-ups
    makes one cycle late, not the burst's; the margin stays at spin_s for a whole window after it."""
    burst = range(2500, 2600)
    c = OvershootClock(lambda i: 40e-6 if i in burst else 12e-6)
    loop = RateLoop(1e-3, spin_s=50e-6, clock=c, sleep=c.sleep, adaptive_spin=True)
    late = _run(loop, c, 2500)
    assert loop.margin == pytest.approx(17e-6, abs=0.5e-6)
    late += _run(loop, c, 1000)[1:]
    assert sum(x > 1e-6 for x in late) == 1  # the burst's first sleep only
    assert loop.margin == 50e-6  # held for a window after the late one
    _run(loop, c, 1100)
    assert loop.margin == pytest.approx(17e-6, abs=0.5e-6)  # and learned again once the window is quiet
