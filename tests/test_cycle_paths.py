"""The controller cycle's written-out paths against the general code they stand for: the same answers, frames,
log records and counts.

- `Supervisor.assess` (the four wheels' ages inline, the common answer returned early) against the rule as
  written before, over random wheel states and cycles, with the announcements and counters;
- `NativeDrive.write` (the command through `FrameIO.classic_sender`, the slot order and signs bound once) against
  `FrameIO.send` of `encode_torque_command`'s bytes: the frames on a loopback bus, the ring's log records, the
  counters, clamp counts, a replaced `on_frame`, a failing log sink;
- `NativeDrive.read`'s early answer when every heartbeat is recent against the per-wheel loop;
- `Ring.rows_writer` against `Ring.writer` one row at a time (the same slots, the same drops).
"""

from __future__ import annotations

import math
import struct
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mwov_hil.drives.base import WheelHealth, WheelState
from mwov_hil.drives.config import DriveConfig, WheelMap
from mwov_hil.drives.io import FrameIO
from mwov_hil.drives.native import NativeDrive
from mwov_hil.log.process_logger import F_CAN, F_CMD, T_CAN, ProcessRunLogger
from mwov_hil.log.ring import Ring
from mwov_hil.protocol import WHEEL_TORQUE_CMD_ID, ClampStats, TorqueCommand
from mwov_hil.protocol.codec import encode_torque_command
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


# -- the native drive's command --------------------------------------------------------------------------------
TORQUES = [0.0, -0.0, 0.1234, -1.25, 31.9921875, 32.0, -32.0, -32.00390625, 1e9, -math.inf, math.inf, math.nan,
           0.001953125, -0.005859375, 7]


def _records(ring: Ring) -> list[tuple[int, tuple[Any, ...]]]:
    out = []
    for t, off in ring.take():
        fmt = F_CAN if t == T_CAN else F_CMD
        out.append((t, fmt.unpack_from(ring.mm, off)[1:]))  # (but the host time)
    ring.release()
    return out


@pytest.mark.parametrize("ids,sign", [((1, 2, 3, 4), (1, 1, 1, 1)), ((3, 1, 4, 2), (-1, 1, 1, -1)),
                                      ((4, 3, 2, 1), (-1, -1, -1, -1))])
def test_native_write_sends_and_logs_what_io_send_of_the_encoded_command_did(tmp_path, ids, sign) -> None:
    """Over a loopback bus with the run log's ProcessRunLogger: the same frames on the wire, the same ring records,
    counters, rolling counter and clamp counts as `FrameIO.send(0x100, encode_torque_command(...))` with the
    torques in the wheel map's slots and signs."""
    base = str(tmp_path)
    peer = can.Bus(interface="loopback", channel="cmd", base_dir=base)
    buses = [can.Bus(interface="loopback", channel="cmd", base_dir=base) for _ in range(2)]
    rings = [Ring.create(), Ring.create()]
    try:
        logs = [ProcessRunLogger(None, r, None) for r in rings]  # type: ignore[arg-type]  # (the put side only)
        ios = [FrameIO(b, on_frame=lg.can) for b, lg in zip(buses, logs)]
        cfg = DriveConfig("native", WheelMap(ids=ids, sign=sign), {"check_protocol": True, "liveness_s": 0.5})
        drive = NativeDrive(ios[1], cfg, 0.001)
        stats = ClampStats()
        cases = [[TORQUES[(i + j) % len(TORQUES)] for j in range(4)] for i in range(2 * len(TORQUES))]
        for c, u in enumerate(cases):
            drive.write(u)
            t = [0.0] * 4
            for i in range(4):
                t[ids[i] - 1] = sign[i] * u[i]
            assert ios[0].send(WHEEL_TORQUE_CMD_ID, encode_torque_command(TorqueCommand(tuple(t), c % 16), stats))
            assert drive.last_cmd_counter == c % 16
        frames = []
        while (m := peer.recv(0.2)) is not None:
            frames.append(m)
        assert len(frames) == 2 * len(cases)
        got = [(m.arbitration_id, bytes(m.data)) for m in frames]
        assert got[0::2] == got[1::2]  # (each cycle: the drive's frame, then the one sent the way before)
        assert drive.clamp.clamped == stats.clamped and drive.clamp.non_finite == stats.non_finite
        assert ios[1].counters() == ios[0].counters()
        rec = [_records(r) for r in rings]
        assert rec[1] == rec[0] and len(rec[0]) == len(cases)
        # a sink replaced since (drives/streams.py wraps on_frame) is called, as send calls it
        calls: list[tuple[Any, ...]] = []
        ios[1].on_frame = lambda *a: calls.append(a)
        drive.write([0.5, 0.0, 0.0, 0.0])
        assert len(calls) == 1 and calls[0][1:] == (WHEEL_TORQUE_CMD_ID, calls[0][2], True, None, 0, 8, ios[1].bus_name)
        assert _records(rings[1]) == []

        def broken(*a: Any) -> None:
            raise RuntimeError("a broken log")

        ios[1].on_frame = broken  # the frame still goes out; the failure is counted
        before = ios[1].frames_tx
        drive.write([0.0] * 4)
        assert ios[1].frames_tx == before + 1 and ios[1].log_errors == 1
    finally:
        for b in (peer, *buses):
            b.shutdown()
        for r in rings:
            r.close()


def test_native_write_on_a_bus_without_the_short_send_takes_frameio_send() -> None:
    """Any other bus (python-can's virtual one): FrameIO.send, Message and all."""
    a = can.Bus(interface="virtual", channel="cmd-virtual", receive_own_messages=False)
    b = can.Bus(interface="virtual", channel="cmd-virtual")
    try:
        logged: list[tuple[Any, ...]] = []
        io_ = FrameIO(a, on_frame=lambda *x: logged.append(x))
        cfg = DriveConfig("native", WheelMap(ids=(1, 2, 3, 4)), {"check_protocol": True, "liveness_s": 0.5})
        drive = NativeDrive(io_, cfg, 0.001)
        drive.write([0.25, -0.25, 1.0, -1.0])
        m = b.recv(1.0)
        assert m is not None and m.arbitration_id == WHEEL_TORQUE_CMD_ID
        assert bytes(m.data) == encode_torque_command(TorqueCommand((0.25, -0.25, 1.0, -1.0), 0), ClampStats())
        assert io_.frames_tx == 1 and len(logged) == 1 and logged[0][3] is True
    finally:
        a.shutdown()
        b.shutdown()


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


# -- the ring's rows in one call -------------------------------------------------------------------------------
F = struct.Struct("<qId8s")


def _slots(r: Ring) -> bytes:
    return bytes(r.mm[64:64 + r.slot * r.n])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(st.tuples(st.integers(-5, 5), st.integers(-1, 3), st.floats(allow_nan=True),
                                   st.binary(max_size=9)), max_size=5), max_size=8),
       st.lists(st.integers(0, 4), max_size=8))
def test_ring_rows_writer_writes_the_slots_writer_writes_and_drops_alike(batches: list[Any], takes: list[int]) -> None:
    """Batches of rows, some not packable (a negative unsigned field), the consumer taking some between batches
    and the ring running full: the same slot bytes, sequence, drops and unpackable counts as one put per row."""
    a, b = Ring.create(slot_size=64, slots=8), Ring.create(slot_size=64, slots=8)
    try:
        put, put_rows = a.writer(3, F), b.rows_writer(3, F)
        for j, rows in enumerate(batches):
            lost = sum(not put(*r) for r in rows)
            assert put_rows(rows) == lost
            assert _slots(a) == _slots(b)
            assert (a.q[3], a.dropped, a.bad) == (b.q[3], b.dropped, b.bad)
            n = takes[j] if j < len(takes) else 0
            for r in (a, b):
                got = r.take(n) if n else []
                r.release()
                assert len(got) <= n
    finally:
        a.close()
        b.close()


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
