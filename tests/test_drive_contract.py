"""The drive contract, written once and run against every drive (python-can's back2back_test is the
model): the in-process fake, and each drive kind against its device twin in the plant emulator.

present -> activate -> track -> hold on silence -> fault stop on the watchdog -> deactivate, plus the
failure paths a user meets first (no drives on the bus, NaN torques, deactivate twice or after the
bus is gone). The per-drive files test what is specific to a protocol.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from drive_rig import Rig, emulated_kinds
from mwov_hil.drives import DriveError, WheelHealth
from mwov_hil.records import CYCLE_INDEX as CI
from mwov_hil.scenarios import load_scenario
from mwov_hil.sim import simulate

KINDS = ["fake", *emulated_kinds()]
assert "native" in KINDS  # the suite must never silently run against nothing


@pytest.fixture(params=KINDS)
def kind(request) -> str:
    return request.param


def test_present_then_activate_makes_every_wheel_ok(kind):
    with Rig(kind) as rig:
        node = rig.node()
        d = node.drive
        assert d.lifecycle == "unconfigured"
        d.configure(5.0)
        assert d.lifecycle == "inactive"
        assert all(w.health != WheelHealth.OK for w in d.wheels)  # not producing torque before activate
        d.activate(2.0)
        assert d.lifecycle == "active"
        assert [w.health for w in d.read(0)] == [WheelHealth.OK] * 4, d.health_text()
        node.shutdown()


def test_no_drives_on_the_bus_is_one_clear_error(kind):
    opts = {"present": False} if kind == "fake" else None
    with Rig(kind, emulator=False, drive_options=opts) as rig:
        node = rig.node(startup_timeout_s=0.3)
        with pytest.raises(DriveError) as e:
            node.startup()
        msg = str(e.value)
        assert "\n" not in msg and len(msg) < 300
        node.shutdown()  # nothing was enabled: still safe


def test_track_a_lockstep_run_like_the_simulation(kind):
    """1 s of case 2 in lockstep: the run completes with no hold, every cycle fed by fresh samples, and
    the estimate follows the simulation with the drive's own sensing (the per-drive tests state the
    exact tolerance; here: the same motion within 1 mm)."""
    sc = dataclasses.replace(load_scenario("case2"), duration_s=1.0)
    with Rig(kind, sc) as rig:
        sc = rig.sc  # at the drive's control rate (a CiA 402 run's is its SYNC rate)
        node = rig.node()
        node.startup()
        res = node.run()
    assert res.stopped_by == "end" and len(res.cycles) == sc.steps
    assert res.counters["hold_cycles"] == 0
    cls = type(node.drive)
    sim = simulate(dataclasses.replace(sc, sensing=cls.sensing(node.drive.cfg)), "nnasmc-robust")
    est = res.cycles[:, CI["est_x"]:CI["est_x"] + 2]
    d = float(np.abs(est - sim.block("est", 3)[:, :2]).max())
    print(f"{kind}: lockstep vs sim max |est diff| {d:.2e} m")
    assert d < 1e-3


def _silence(kind: str, at_s: float, ms: float) -> dict:
    if kind == "fake":  # in plant periods
        return {"drive_options": {"silence_at": int(at_s * 1000), "silence_cycles": int(ms), "watchdog_cycles": 1000}}
    return {"faults": {"silence_at_s": at_s, "silence_ms": ms}, "cmd_timeout_ms": 1000.0}


@pytest.mark.realtime
def test_hold_on_a_short_silence_then_resume(kind):
    """60 ms without frames in either direction: the node holds zero torque, says so, resumes by
    itself when feedback is fresh again, and the run ends normally."""
    sc = dataclasses.replace(load_scenario("case2"), duration_s=1.0)
    with Rig(kind, sc, lockstep=False, **_silence(kind, 0.4, 60.0)) as rig:
        node = rig.node()
        node.startup()
        res = node.run()
    texts = [t for _, _, t in res.events]
    assert res.stopped_by == "end", res.fault
    assert res.counters["hold_events"] >= 1 and res.counters["hold_cycles"] >= 10
    assert any("holding zero torque" in t for t in texts) and any("resumed control" in t for t in texts)
    held = res.cycles[res.cycles[:, CI["hold"]] > 0.5]
    assert np.all(held[:, CI["u1"]:CI["u1"] + 4] == 0.0)  # a hold commands zero torque
    # the reference of a hold row is the trajectory at that cycle, not the one frozen when the hold began
    want = np.array([node.stack.traj.sample(t)[0] for t in held[:, CI["t_s"]]])
    np.testing.assert_allclose(held[:, CI["ref_x"]:CI["ref_x"] + 3], want, rtol=0, atol=1e-12)
    assert np.ptp(held[:, CI["ref_x"]]) > 0 or np.ptp(held[:, CI["ref_y"]]) > 0


@pytest.mark.realtime
def test_fault_stop_when_the_drives_watchdog_trips(kind):
    """300 ms of silence with a 50 ms drive watchdog: the drives stop by themselves, the node sees it
    (or loses them) and ends the run with a fault stop; the drivers produce no torque at the end."""
    sc = dataclasses.replace(load_scenario("case2"), duration_s=2.0)
    if kind == "fake":
        kw = {"drive_options": {"silence_at": 400, "silence_cycles": 300, "watchdog_cycles": 50}}
    else:
        kw = {"faults": {"silence_at_s": 0.4, "silence_ms": 300.0}, "cmd_timeout_ms": 50.0}
    with Rig(kind, sc, lockstep=False, **kw) as rig:
        node = rig.node()
        node.startup()
        res = node.run()
        if rig.emu is not None:
            assert rig.produced_torques() == [0.0] * 4
        else:
            assert not node.drive.active and node.drive.nonzero_after_stop == []
    print(f"{kind}: {res.fault}")
    assert res.stopped_by == "fault" and res.fault
    assert node.drive.lifecycle == "inactive"


def test_deactivate_is_idempotent_and_safe_without_a_bus(kind):
    with Rig(kind) as rig:
        node = rig.node()
        node.startup()
        node.drive.deactivate()
        node.drive.deactivate()
        assert all(w.health != WheelHealth.OK for w in node.drive.read(0))
        if rig.bus is not None:
            rig.bus.shutdown()
        node.drive.write([1.0, 1.0, 1.0, 1.0])  # the bus is gone: counted, never raised
        node.drive.deactivate()
        node.shutdown()


@pytest.mark.realtime
def test_nan_torques_never_reach_the_drivers(kind):
    with Rig(kind) as rig:
        node = rig.node()
        node.startup()
        d = node.drive
        d.write([math.nan, 1.0, math.inf, -math.inf])
        if rig.emu is not None:
            time.sleep(0.05)
            t = rig.produced_torques()
            assert all(math.isfinite(x) for x in t) and t[0] == 0.0
        node.shutdown()


def _fault_run(kind: str, faults: dict, fake_opts: dict, duration_s: float = 2.0):
    sc = dataclasses.replace(load_scenario("case2"), duration_s=duration_s)
    kw = {"drive_options": fake_opts} if kind == "fake" else {"faults": faults, "cmd_timeout_ms": 100.0}
    with Rig(kind, sc, lockstep=False, **kw) as rig:
        node = rig.node()
        node.startup()
        res = node.run()
        if rig.emu is None:
            return res, None, node
        assert rig.produced_torques() == [0.0] * 4
        # the twin notes "zero since" at its next plant period, which may come just after the run's
        # last frame: give it a few periods (it was read once too early here: None, a flake)
        dt = None
        for _ in range(100):
            dt = rig.emu.fault_to_zero_s(rig.emu.fault_log[0][0]) if rig.emu.fault_log else None
            if dt is not None or not rig.emu.fault_log:
                break
            time.sleep(0.005)
        return res, None if dt is None else dt * 1e3, node


@pytest.mark.realtime
def test_a_driver_reset_is_a_fault_stop(kind):
    if kind == "fake":
        pytest.skip("the fake drive has no power cycle; its scripted fault is covered below")
    res, ms, _ = _fault_run(kind, {"reset_at_s": 0.4, "reset_node": 2}, {})
    print(f"{kind}: reset of driver 2 -> all drivers at zero torque after {ms:.1f} ms ({res.fault})")
    assert res.stopped_by == "fault" and "2" in res.fault
    assert ms is not None


@pytest.mark.realtime
def test_a_scripted_drive_fault_is_a_fault_stop(kind):
    if kind != "fake":
        pytest.skip("the emulated drives' faults are injected as resets, silences and heartbeat loss")
    res, _, node = _fault_run(kind, {}, {"fault_at": 300})
    assert res.stopped_by == "fault" and "driver 1 fault" in res.fault
    assert node.drive.nonzero_after_stop == []


@pytest.mark.realtime
def test_heartbeat_loss_is_a_fault_stop_where_the_protocol_has_heartbeats(kind):
    if kind == "fake":
        pytest.skip("the fake drive has no heartbeat")
    from plant_emulator.devices import get_device_class

    res, ms, node = _fault_run(kind, {"heartbeat_loss_at_s": 0.3}, {}, duration_s=2.5)
    if not get_device_class(kind).has_heartbeat:
        assert res.stopped_by == "end", res.fault  # nothing to lose: liveness comes from the feedback itself
        return
    print(f"{kind}: heartbeat loss -> all drivers at zero torque after {ms:.1f} ms ({res.fault})")
    assert res.stopped_by == "fault" and "lost" in res.fault
