"""The controller cycle's written-out paths against the general code they stand for: the same answers, frames,
log records and counts.

- `Supervisor.assess` (the four wheels' ages inline, the common answer returned early) against the rule as
  written before, over random wheel states and cycles, with the announcements and counters;
- `NativeDrive.read`'s early answer when every heartbeat is recent against the per-wheel loop;
- the recorder's wheel feedback record by values (`ProcessRunLogger.wheel_feedback_values`) against
  `wheel_feedback` of tuples.
"""

from __future__ import annotations

from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st

from mwov_hil.drives.base import WheelHealth, WheelState
from mwov_hil.drives.config import DriveConfig, WheelMap
from mwov_hil.drives.native import NativeDrive
from mwov_hil.log.process_logger import ProcessRunLogger
from mwov_hil.log.ring import Ring
from mwov_hil.runtime.supervisor import Supervisor, SupervisorConfig, Verdict


# -- the supervisor --------------------------------------------------------------------------------------------
def _assess_as_written(sup: Supervisor, wheels: list[WheelState], k: int) -> tuple[Verdict, str]:
    """Supervisor.assess as it read before its fast path (the rule, ages by WheelState.age)."""
    ok = WheelHealth.OK
    if any(w.health != ok for w in wheels[:4]):
        return Verdict.FAULT, sup.describe(wheels)
    ages = [w.age(k) for w in wheels]
    worst = max(ages)
    if worst > sup.limit:
        stale = ",".join(str(w.wheel) for w, a in zip(wheels, ages) if a > sup.limit)
        why = f"stale feedback from wheel(s) {stale}"
        if not sup.holding:
            sup.holding, sup.hold_since = True, k
            sup.hold_events += 1
            sup.announce("warning", f"holding zero torque at t = {k * sup.dt:.3f} s: {why}")
        elif (k - sup.hold_since) * sup.dt > sup.cfg.max_hold_s:
            return Verdict.FAULT, f"{why} for more than {sup.cfg.max_hold_s:g} s"
        sup.hold_cycles += 1
        sup.last_reason = why
        return Verdict.HOLD, why
    if sup.holding:
        sup.holding = False
        sup.announce("info", f"resumed control at t = {k * sup.dt:.3f} s")
    if worst > sup.expected:
        sup.ride_through_cycles += 1
        return Verdict.RIDE_THROUGH, ""
    return Verdict.CONTROL, ""


# (mostly fresh and healthy, as a run is: ages around the ride-through and hold limits, now and then none or a fault)
_lag = st.sampled_from([0, 0, 0, 0, 1, 1, 2, 3, 4, 5, 6, 12, None])
_wheel_step = st.tuples(st.lists(_lag, min_size=4, max_size=4),
                        st.lists(st.sampled_from([WheelHealth.OK] * 40 + list(WheelHealth)), min_size=4, max_size=4))


@settings(max_examples=150, deadline=None)
@given(st.integers(1, 4), st.integers(1, 3), st.lists(_wheel_step, min_size=1, max_size=60))
def test_supervisor_assess_answers_as_the_rule_as_written(stale: int, interval: int, steps: list[Any]) -> None:
    said: list[list[tuple[str, str]]] = [[], []]
    sups = [Supervisor(SupervisorConfig(stale, 0.02), 0.001, interval,
                       announce=lambda level, text, i=i: said[i].append((level, text))) for i in (0, 1)]
    k = 1000
    for lags, health in steps:
        k += 1 + (lags[0] or 0) % 3  # (cycles go on at uneven steps: ages of 0 up to beyond the limits)
        wheels = [WheelState(i + 1, last_cycle=None if lag is None else k - lag, health=h)
                  for i, (lag, h) in enumerate(zip(lags, health))]
        assert sups[1].assess(wheels, k) == _assess_as_written(sups[0], wheels, k)
        a, b = sups
        assert (a.holding, a.hold_since, a.hold_cycles, a.hold_events, a.ride_through_cycles, a.last_reason) == (
            b.holding, b.hold_since, b.hold_cycles, b.hold_events, b.ride_through_cycles, b.last_reason)
    assert said[0] == said[1]


# -- the native drive's read ------------------------------------------------------------------------------------
def test_native_read_answers_as_the_per_wheel_loop() -> None:
    """A heartbeat older than liveness (only one wheel's) is lost as before; recent ones leave every wheel as it is."""
    cfg = DriveConfig("native", WheelMap(ids=(1, 2, 3, 4)), {"check_protocol": True, "liveness_s": 0.5})
    d = NativeDrive(None, cfg, 0.001)
    t = [100.0]
    d.clock = lambda: t[0]
    from mwov_hil.protocol.messages import DriverFault, DriverState, DriverStatus

    for i in range(4):
        d.status[i] = DriverStatus(i + 1, DriverState.ENABLED, DriverFault(0), 30, 24.0, 0x2910, 0)
        d.heartbeat_at[i] = 100.0
        d._judge(i)
    d.heartbeat_at[2] = 99.4
    t[0] = 100.05
    assert [w.health for w in d.read(10)] == [WheelHealth.OK, WheelHealth.OK, WheelHealth.LOST, WheelHealth.OK]
    d.heartbeat_at[2] = 100.0
    d.wheels[2].health = WheelHealth.OK
    t[0] = 100.5  # exactly at liveness: not lost
    assert all(w.health == WheelHealth.OK for w in d.read(20))


# -- the recorder's wheel feedback record ------------------------------------------------------------------------
def test_recorder_feedback_record_by_values_is_the_general_one() -> None:
    """Recorder.cycle_row hands the sink the four wheels' values one by one (ProcessRunLogger.wheel_feedback_values):
    the ring's WheelFeedback records equal those of `wheel_feedback` of tuples, over wheels with no sample yet (age
    -1), counters and status codes past a byte, and ages beyond an int32 (the general path)."""
    import dataclasses

    from mwov_hil.log.process_logger import F_FB, T_FB
    from mwov_hil.runtime.recorder import Recorder
    from mwov_hil.scenarios import load_scenario
    from mwov_hil.scenarios.build import build_stack

    sc = dataclasses.replace(load_scenario("case2"), duration_s=0.3)
    records = []
    for by_values in (True, False):
        ring = Ring.create(slot_size=512, slots=2048)
        try:
            log = ProcessRunLogger(None, ring, None)  # type: ignore[arg-type]  # (the put side only)
            if not by_values:
                log.wheel_feedback_values = None  # type: ignore[assignment,method-assign]
            stack = build_stack(sc, "nnasmc-robust")
            rec = Recorder(stack, sc.steps, log)
            assert (rec._feedback_values is not None) == by_values
            rec.recording = True
            wheels = [WheelState(wheel=i + 1) for i in range(4)]
            for k in range(300):
                for i, w in enumerate(wheels):
                    w.angle_rad, w.velocity_rad_s = 1e-4 * k * (i + 1), -0.1 * i
                    w.last_cycle = None if (k + i) % 17 == 0 else (k - (1 << 40) if k == 33 else k - i)
                    w.counter, w.code = k * (i + 3), (k << (4 * i)) | 0x80
                u = stack.step(k * sc.dt, [w.angle_rad for w in wheels], [w.velocity_rad_s for w in wheels])
                rec.cycle_row(k, wheels, u, 1e-5, 1e-4, False, k == 5)
                rec.step()
            records.append([F_FB.unpack_from(ring.mm, off)[1:] for t, off in ring.take(10_000) if t == T_FB])
        finally:
            ring.close()
    assert len(records[0]) == 300 and records[0] == records[1]
    assert any(r[16] == -1 for r in records[0]) and any(r[16] == (1 << 31) - 1 for r in records[0])
