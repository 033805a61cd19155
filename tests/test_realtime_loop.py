"""RateLoop: absolute deadlines, skip on overrun (never burst), no drift. Deterministic fake clock."""

import pytest

from mwov_hil.realtime.loop import RateLoop, TimingStats

# deadline pacing measured against the wall clock (tier: `pytest -m realtime`, in .ci/run)
pytestmark = pytest.mark.realtime


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        self.t += 1e-7  # every clock read costs a little, so spins terminate
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


def test_deadlines_are_absolute_and_do_not_drift():
    c = FakeClock()
    loop = RateLoop(1e-3, spin_s=2e-4, clock=c, sleep=c.sleep)
    t0 = loop.start()
    for i in range(1000):
        k, late = loop.wait()
        assert k == i and 0 <= late < 1e-6
        c.t += 3e-4  # work
    assert c.t - t0 == pytest.approx(1.0 - 1e-3 + 3e-4, abs=1e-5)  # 1000 deadlines, no accumulated error
    assert loop.overruns == 0 and loop.skipped == 0


def test_overrun_skips_to_the_next_deadline_without_bursting():
    c = FakeClock()
    loop = RateLoop(1e-3, clock=c, sleep=c.sleep)
    loop.start()
    assert loop.wait()[0] == 0
    c.t += 3.5e-3  # a 3.5 ms stall: deadlines 1, 2, 3 have passed
    k, late = loop.wait()
    assert k == 3 and loop.last_skipped == 2 and loop.overruns == 1 and loop.skipped == 2
    assert late == pytest.approx(0.5e-3, abs=1e-5)
    k2, late2 = loop.wait()  # the next one is on the grid again, waited for, not immediate
    assert k2 == 4 and late2 < 1e-6 and loop.last_skipped == 0


def test_timing_stats_from_samples():
    starts = [0.0, 0.001, 0.0021, 0.003, 0.004]
    import numpy as np

    st = TimingStats.from_samples(np.array(starts), 1e-3, np.zeros(5), np.full(5, 50e-6), 0, 0)
    assert st.cycles == 5 and st.period_error_max_us == pytest.approx(100.0, abs=1e-6)
    assert st.compute_p50_us == pytest.approx(50.0)
