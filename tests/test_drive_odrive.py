"""The ODrive CANSimple drive: host side against its device twin over a python-can `virtual`
bus in one process, its codec, health and gating, options and bad input, and the twin's firmware
behaviours that trip users (IDLE at boot, POSITION mode by default, torque roll-off above the velocity
limit, overspeed, the watchdog, 0.6's INITIALIZING bit, 0.5's invalid-estimate 0.0).

The DBC conformance test (cantools with the official DBC) is tests/test_odrive_dbc.py.

Real-time tests run the emulator in a thread; they use a 100 ms watchdog where the test is not about
the watchdog (this VM freezes 20-44 ms), and bound times loosely: they are not benchmarks.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import struct
import sys
import threading
import time
import uuid

import can
import numpy as np
import pytest

from mwov_hil.drives import DriveConfigError, DriveError, FrameIO, WheelHealth, build_config
from mwov_hil.drives.odrive import (
    CMD_GET_ENCODER_ESTIMATES,
    CMD_HEARTBEAT,
    CMD_SET_INPUT_TORQUE,
    OdriveDrive,
    can_id,
    fit_report,
)
from mwov_hil.drives.registry import add_drive_arguments, config_from_args
from mwov_hil.model.sensing import quantise
from mwov_hil.protocol.busload import bus_load
from mwov_hil.scenarios import load_scenario
from mwov_hil.scenarios.faults import FaultConfig
from plant_emulator import EmulatorConfig, PlantEmulator
from plant_emulator.devices import DeviceLimits, get_device_class
from plant_emulator.devices.odrive import Axis, OdriveDevices

DT = 0.001


def cfg(**opts):
    ids = opts.pop("ids", None)
    sign = opts.pop("sign", None)
    gear = opts.pop("gear_ratio", None)
    return build_config("odrive", ids=ids, sign=sign, gear_ratio=gear, options=opts)


class Rig:
    """Host drive + emulated robot (PlantEmulator over OdriveDevices) on one virtual bus."""

    def __init__(self, host_cfg, twin_cfg=None, *, lockstep=False, cmd_timeout_s=0.1, faults=None,
                 scenario="case2", sniff=False, disturbance=True):
        self.sc = load_scenario(scenario)
        if not disturbance:
            p = self.sc.plant
            self.sc = dataclasses.replace(self.sc, plant=dataclasses.replace(
                p, disturbance=dataclasses.replace(p.disturbance, amplitude_nm=0.0)))
        if faults:
            self.sc = dataclasses.replace(self.sc, faults=FaultConfig(**faults))
        ch = f"odrive-{uuid.uuid4().hex}"
        self.eb = can.Bus(interface="virtual", channel=ch)
        self.hb = can.Bus(interface="virtual", channel=ch)
        self.sb = can.Bus(interface="virtual", channel=ch) if sniff else None
        self.events: list[tuple[str, str]] = []
        self.emu_events: list[str] = []
        self._switch = sys.getswitchinterval()
        sys.setswitchinterval(0.0005)  # two 1 kHz loops share this process's GIL (as tests/drive_rig.py)
        self.emu = PlantEmulator(self.eb, self.sc, EmulatorConfig(drives=twin_cfg or host_cfg, lockstep=lockstep,
                                                                  cmd_timeout_s=cmd_timeout_s, truth_id=None),
                                 on_event=self.emu_events.append)
        self.th = threading.Thread(target=self.emu.run, daemon=True)
        self.th.start()
        self.drive = OdriveDrive(FrameIO(self.hb), host_cfg, self.sc.dt, lockstep=lockstep,
                                 on_event=lambda lvl, t: self.events.append((lvl, t)))
        self.cycle = 0

    @property
    def twin(self) -> OdriveDevices:
        return self.emu.devices  # type: ignore[return-value]

    def start(self):
        self.drive.configure(3.0)
        self.drive.activate(3.0)

    def run(self, n, torque=lambda ws: [0.0] * 4, on_cycle=None, write=True):
        """n real-time control periods: poll until the deadline, read, write."""
        d, dt = self.drive, self.drive.dt
        nxt = time.perf_counter()
        for _ in range(n):
            self.cycle += 1
            k = self.cycle
            nxt += dt
            d.poll(max(0.0, nxt - time.perf_counter()), k)
            ws = d.read(k)
            if on_cycle is not None and on_cycle(k, ws):
                return k
            if write:
                d.write(torque(ws))
            d.consume()
            s = nxt - time.perf_counter()
            if s > 0:
                time.sleep(s)
        return None

    def close(self):
        self.drive.deactivate()
        self.emu.stop()
        self.th.join(3)
        for b in (self.eb, self.hb, self.sb):
            if b is not None:
                b.shutdown()
        sys.setswitchinterval(self._switch)


@pytest.fixture
def rigs():
    made = []

    def make(*a, **k):
        r = Rig(*a, **k)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


# -- options and bad input ------------------------------------------------------------------------
def test_defaults_and_sample_interval_from_the_encoder_rate():
    c = cfg()
    assert c.wheels.ids == (0, 1, 2, 3) and c.opt("firmware") == "0.6" and c.opt("torque_dlc") == 8
    assert OdriveDrive(None, c, 0.001).sample_interval_cycles == 1
    assert OdriveDrive(None, cfg(encoder_rate_ms=10), 0.001).sample_interval_cycles == 10  # the ODrive default
    assert OdriveDrive(None, cfg(encoder_rate_ms=2.5), 0.001).sample_interval_cycles == 3
    assert OdriveDrive(None, cfg(encoder_rate_ms=1), 0.002).sample_interval_cycles == 1


def test_node_id_range_depends_on_the_firmware():
    with pytest.raises(DriveConfigError, match=r"0\.\.62 on firmware 0\.6 \(0x3F is the broadcast ID"):
        cfg(ids=(0, 1, 2, 63))
    assert cfg(ids=(0, 1, 2, 63), firmware="0.5").wheels.ids == (0, 1, 2, 63)
    for fw in ("0.5", "0.6"):
        with pytest.raises(DriveConfigError, match="node IDs must be 0"):
            cfg(ids=(0, 1, 2, 64), firmware=fw)
        with pytest.raises(DriveConfigError, match="node IDs must be 0"):
            cfg(ids=(-1, 1, 2, 3), firmware=fw)


@pytest.mark.parametrize("argv, msg", [
    (["--odrive-firmware", "0.7"], r"odrive\.firmware must be one of 0\.6, 0\.5, got '0\.7'"),
    (["--odrive-torque-dlc", "5"], r"odrive\.torque_dlc must be one of 8, 4"),
    (["--odrive-encoder-rate-ms", "-1"], r"odrive\.encoder_rate_ms: must be a finite number > 0"),
    (["--odrive-encoder-rate-ms", "fast"], r"odrive\.encoder_rate_ms: not a valid value: 'fast'"),
    (["--odrive-watchdog", "maybe"], r"odrive\.watchdog: not a valid value"),
    (["--drive-ids", "0,1,2,63"], r"0\.\.62 on firmware 0\.6"),
    (["--drive-ids", "0,1,1,2"], r"ids must be 4 distinct"),
    (["--drive-sign", "1,1,0,1"], r"sign must be \+1 or -1"),
    (["--gear-ratio", "0"], r"gear_ratio must be > 0"),
])
def test_bad_command_line_gives_one_line(argv, msg):
    p = argparse.ArgumentParser()
    add_drive_arguments(p)
    with pytest.raises(DriveConfigError, match=msg) as e:
        config_from_args(p.parse_args(["--drives", "odrive", *argv]))
    assert "\n" not in str(e.value) and e.value.exit_code == 2


def test_command_line_round_trip_and_unknown_option():
    p = argparse.ArgumentParser()
    add_drive_arguments(p)
    c = config_from_args(p.parse_args(["--drives", "odrive", "--drive-ids", "4,5,6,7", "--drive-sign", "1,-1,1,-1",
                                       "--gear-ratio", "9.5", "--odrive-firmware", "0.5", "--odrive-torque-dlc", "4",
                                       "--odrive-encoder-rate-ms", "2"]))
    assert c.wheels.sign == (1, -1, 1, -1) and c.wheels.gear_ratio == (9.5,) * 4
    assert c.opt("firmware") == "0.5" and c.opt("torque_dlc") == 4 and c.opt("encoder_rate_ms") == 2.0
    assert config_from_args(p.parse_args(c.to_args())) == c  # what the emulator child is given
    with pytest.raises(DriveConfigError, match="has no option 'node_ids'"):
        build_config("odrive", {"odrive": {"node_ids": [1, 2, 3, 4]}})
    with pytest.raises(DriveConfigError, match="is an option of drive 'odrive', but this run uses 'native'"):
        config_from_args(p.parse_args(["--odrive-firmware", "0.5"]))


# -- codec, units, gating, health (a scripted ODrive on the bus) -------------------------------------
class Wire:
    """The host drive and a raw bus end standing in for the ODrives."""

    def __init__(self, c, lockstep=True, stamps=False):
        ch = f"odw-{uuid.uuid4().hex}"
        # stamps: the frames keep the `timestamp=` the test gives them (the bus time a drive reads)
        self.hb = can.Bus(interface="virtual", channel=ch)
        self.ob = can.Bus(interface="virtual", channel=ch, preserve_timestamps=stamps)
        self.events = []
        self.drive = OdriveDrive(
            FrameIO(self.hb), c, DT, lockstep=lockstep, on_event=lambda _level, t: self.events.append(t)
        )

    def send(self, node, cmd, data, **kw):
        self.ob.send(can.Message(arbitration_id=can_id(node, cmd), data=data, is_extended_id=False, **kw))

    def heartbeat(self, node, err=0, state=8, b5=0, b6=0, b7=0, **kw):
        self.send(node, CMD_HEARTBEAT, struct.pack("<IBBBB", err, state, b5, b6, b7), **kw)

    def estimate(self, node, pos, vel, **kw):
        self.send(node, CMD_GET_ENCODER_ESTIMATES, struct.pack("<ff", pos, vel), **kw)

    def pump(self, cycle=1):
        n = 0
        for _ in range(5):
            n += self.drive.poll(0.02, cycle)
        return n

    def sent(self):
        out = []
        while (m := self.ob.recv(0.05)) is not None:
            out.append(m)
        return out

    def close(self):
        self.hb.shutdown()
        self.ob.shutdown()


@pytest.fixture
def wire():
    made = []

    def make(c, **k):
        w = Wire(c, **k)
        made.append(w)
        return w

    yield make
    for w in made:
        w.close()


def test_torque_frames_are_motor_side_float32_dlc8_with_sign_and_gear(wire):
    w = wire(cfg(ids=(10, 11, 12, 13), sign=(1, -1, 1, -1), gear_ratio=(2.0, 2.0, 4.0, 1.0), torque_limit_nm=20.0))
    w.drive.write([1.0, 1.0, 3.0, -0.7])
    w.drive.write([50.0, float("nan"), -50.0, float("inf")])
    fr = w.sent()
    assert [m.arbitration_id for m in fr] == [can_id(n, CMD_SET_INPUT_TORQUE) for n in (10, 11, 12, 13)] * 2
    assert all(m.dlc == 8 and bytes(m.data[4:]) == b"\0\0\0\0" and not m.is_remote_frame for m in fr)
    got = [struct.unpack_from("<f", m.data)[0] for m in fr]
    assert got == pytest.approx([0.5, -0.5, 0.75, 0.7, 10.0, 0.0, -5.0, 0.0])
    c = w.drive.extra_counters()
    assert c["clamped"] == 2 and c["non_finite_commands"] == 2


def test_torque_dlc4_opt_in(wire):
    w = wire(cfg(torque_dlc=4))
    w.drive.write([1.0, 2.0, 3.0, 4.0])
    fr = w.sent()
    assert [m.dlc for m in fr] == [4] * 4 and struct.unpack("<f", fr[3].data)[0] == 4.0


def test_estimates_turns_to_wheel_rad_gated_on_closed_loop_heartbeat(wire):
    w = wire(cfg(ids=(5, 6, 7, 8), sign=(1, -1, 1, 1), gear_ratio=(1.0, 2.0, 10.0, 1.0)))
    d = w.drive
    for n in (5, 6, 7, 8):
        w.estimate(n, 1.0, 0.5)  # no heartbeat yet: gated
    w.pump()
    assert d.extra_counters()["estimates_gated"] == 4 and all(x.samples == 0 for x in d.wheels)
    for n in (5, 6, 7, 8):
        w.heartbeat(n, state=1)  # IDLE: still gated (0.5 sends an invalid estimate as 0.0)
        w.estimate(n, 0.0, 0.0)
    w.pump()
    assert d.extra_counters()["estimates_gated"] == 8 and all(x.samples == 0 for x in d.wheels)
    for n in (5, 6, 7, 8):
        w.heartbeat(n, state=8)
        w.estimate(n, 1.0, 0.5)
    w.pump(7)
    angles = [x.angle_rad for x in d.wheels]
    speeds = [x.velocity_rad_s for x in d.wheels]
    assert angles == pytest.approx([2 * math.pi, -math.pi, 2 * math.pi / 10, 2 * math.pi])
    assert speeds == pytest.approx([math.pi, -math.pi / 2, math.pi / 10, math.pi])
    assert all(x.last_cycle == 7 and x.fresh and x.health == WheelHealth.OK for x in d.wheels)
    # an error in the newest heartbeat closes the gate again
    w.heartbeat(5, err=0x1000000, state=1)
    w.estimate(5, 3.0, 0.0)
    w.pump(8)
    assert d.wheels[0].angle_rad == pytest.approx(2 * math.pi) and d.wheels[0].last_cycle == 7
    # wrong DLC and non-finite floats are rejected and counted
    w.send(6, CMD_GET_ENCODER_ESTIMATES, b"\0\0\0\0")
    w.estimate(6, float("nan"), 0.0)
    w.send(6, CMD_HEARTBEAT, b"\0" * 5)
    w.pump(9)
    assert d.extra_counters()["rejected_by"] == {"wrong DLC": 2, "non-finite": 1, "unknown ID": 0}
    assert d.extra_counters()["frames_lost"] is None


@pytest.mark.parametrize("fw, err, state, bytes_after, health, detail", [
    ("0.6", 0x1000000, 1, (0, 1, 0), WheelHealth.CMD_TIMEOUT, "WATCHDOG_TIMER_EXPIRED"),
    ("0.6", 0x1, 1, (0, 1, 0), WheelHealth.INACTIVE, "initializing"),  # boot: not a fault
    ("0.6", 0x1 | 0x20, 1, (0, 1, 0), WheelHealth.FAULT, "INITIALIZING, DRV_FAULT"),
    ("0.6", 0x8000, 1, (0, 1, 0), WheelHealth.FAULT, "VELOCITY_LIMIT_VIOLATION"),
    ("0.6", 0, 1, (0, 1, 0), WheelHealth.INACTIVE, "IDLE"),
    ("0.6", 0, 8, (3, 1, 0), WheelHealth.OK, ""),  # procedure result in byte 5 is not an error flag on 0.6
    ("0.5", 0x800, 1, (0, 0, 0x80), WheelHealth.CMD_TIMEOUT, "WATCHDOG_TIMER_EXPIRED"),
    ("0.5", 0x200, 1, (0, 0, 0x81), WheelHealth.FAULT, "CONTROLLER_FAILED, controller error flag"),
    ("0.5", 0x1, 8, (0, 0, 0x80), WheelHealth.FAULT, "INVALID_STATE"),  # 0.5 has no INITIALIZING
    ("0.5", 0, 8, (1, 0, 0x80), WheelHealth.FAULT, "motor error flag"),
    ("0.5", 0x40000000, 8, (0, 0, 0), WheelHealth.FAULT, "0x40000000"),
    ("0.5", 0, 8, (0, 0, 0x80), WheelHealth.OK, ""),
])
def test_heartbeat_layouts_and_health(wire, fw, err, state, bytes_after, health, detail):
    w = wire(cfg(firmware=fw))
    w.heartbeat(2, err, state, *bytes_after)
    w.pump()
    wh = w.drive.wheels[2]
    assert wh.health == health and detail in wh.detail and wh.code & 0xFFFFFFFF == err


def test_an_implausible_jump_closes_the_gate_until_the_next_heartbeat(wire):
    """A rebooted ODrive restarts its position at 0 and keeps sending estimates before its first
    heartbeat says IDLE: after a jump the plausibility filter rejects, take nothing until a heartbeat."""
    w = wire(cfg())
    d = w.drive
    for n in range(4):
        w.heartbeat(n, state=8)
    w.estimate(0, 10.0, 0.0)
    w.pump(1)
    w.estimate(0, 0.0, 0.0)  # the jump (10 turns in 1 ms)
    w.estimate(0, 0.0, 0.0)
    w.estimate(0, 0.0, 0.0)
    w.estimate(0, 0.0, 0.0)  # the filter alone would take this one as real (max_run 3)
    w.pump(2)
    assert d.wheels[0].angle_rad == pytest.approx(20 * math.pi) and d.wheels[0].last_cycle == 1
    assert d.plausible[0].rejected == 1 and d.extra_counters()["estimates_gated"] == 3
    w.heartbeat(0, state=1)  # the rebooted axis says IDLE: inactive, and still no estimates
    w.estimate(0, 0.0, 0.0)
    w.pump(3)
    assert d.wheels[0].health == WheelHealth.INACTIVE and d.wheels[0].last_cycle == 1
    w.heartbeat(0, state=8)  # closed loop again, but the position is 9.5 turns from the last good one:
    w.estimate(0, 0.5, 0.0)  # a heartbeat says nothing about the position, the filter still judges it
    w.pump(4)
    assert d.wheels[0].angle_rad == pytest.approx(20 * math.pi) and d.plausible[0].rejected == 2
    for k in (5, 6):  # the same position, again and again: taken as the axis's new reference, loudly
        w.heartbeat(0, state=8)
        w.estimate(0, 0.5, 0.0)
        w.pump(k)
    assert d.wheels[0].angle_rad == pytest.approx(math.pi) and d.wheels[0].last_cycle == 6
    assert d.plausible[0].resyncs == 1 and d.counters()["position_resyncs"] == [1, 0, 0, 0]
    assert "wheel 1: the position jumped -59.690 rad in 5.0 ms" in w.events[-1], w.events


def _moving(w, node, cycles, v_rad_s, t0, *, offset_rad=0.0, every=1):
    """Estimates of a wheel turning at v_rad_s (gear 1), one per `every` cycles, each stamped with its
    cycle's bus time t0 + cycle * DT; each polled in its own cycle unless `cycles` is one burst."""
    turns = 1 / (2 * math.pi)
    for k in cycles:
        if k % every == 0:
            w.estimate(node, (v_rad_s * k * DT + offset_rad) * turns, v_rad_s * turns, timestamp=t0 + k * DT)


def test_a_confirmed_estimate_is_judged_against_the_last_good_one_not_taken_blind(wire):
    """After a rejected jump the next closed-loop heartbeat confirms the axis, not its position: the
    estimate it releases is judged over the time since the last good sample (cycles and bus stamps),
    as any other. (It was taken blind, the filter reset: a reading 0.70 rad off, 4 ms after the last
    good one at 5 rad/s, became the wheel's angle.) Offline: explicit cycles, stamps and host clock."""
    w = wire(cfg(), lockstep=False, stamps=True)
    d = w.drive
    d.clock = lambda: 50.0  # the host clock stands still: the heartbeats stay live
    t0, v = 1000.0, 5.0
    for n in range(4):
        w.heartbeat(n, state=8, timestamp=t0)
    d.poll(0.05, 0)
    for k in range(1, 11):
        _moving(w, 0, [k], v, t0)
        d.poll(0.05, k)
    good = d.wheels[0].angle_rad
    assert d.wheels[0].samples == 10 and good == pytest.approx(v * 10 * DT, abs=1e-6)
    for k in range(11, 15):  # the axis reports a position 0.70 rad off the wheel's
        _moving(w, 0, [k], v, t0, offset_rad=0.70)
        d.poll(0.05, k)
    assert d.plausible[0].rejected == 1 and d.wheels[0].samples == 10
    w.heartbeat(0, state=8, timestamp=t0 + 15 * DT)
    d.poll(0.05, 15)
    # 0.70 rad in 4 ms: no wheel does that (the fastest moves 0.28 rad, + 0.05 margin); the angle stays
    assert d.wheels[0].angle_rad == good and d.wheels[0].samples == 10 and d.plausible[0].rejected == 2
    for k in range(16, 20):  # the true position again: held for the next heartbeat, then judged and taken
        _moving(w, 0, [k], v, t0)
        d.poll(0.05, k)
    w.heartbeat(0, state=8, timestamp=t0 + 20 * DT)
    d.poll(0.05, 20)
    assert d.wheels[0].angle_rad == pytest.approx(v * 19 * DT, abs=1e-6)
    assert d.wheels[0].samples == 11 and d.wheels[0].last_cycle == 19  # the cycle it arrived in
    assert d.plausible[0].resyncs == 0



def _closed_loop_at(w, t0: float = 1000.0, v: float = 20.0):
    """The real-time drive on wire `w` with its clock at 50 s, every axis's heartbeat (closed loop) stamped t0 and
    taken in cycle 0; returns (the drive, t0, the test wheel's speed v in rad/s)."""
    d = w.drive
    d.clock = lambda: 50.0
    for n in range(4):
        w.heartbeat(n, state=8, timestamp=t0)
    d.poll(0.05, 0)
    return d, t0, v

def test_after_a_host_stall_the_bus_stamps_say_how_long_it_was(wire):
    """An ODrive as shipped sends estimates every 10 ms. A host that stalls takes the stall's frames in
    one poll, in one control cycle, so the cycle clock says they came 1 ms apart; their bus stamps
    say 10 ms. Each is judged over the longer: a wheel at 20 rad/s is taken on every frame (0.2 rad
    per frame; no wheel moves that far in 1 ms, so the second frame of the burst was rejected, the
    wheel held, and the rest taken blind at the heartbeat), and a 3 rad jump in 10 ms (the fastest
    wheel: 0.7 rad) is still not."""
    w = wire(cfg(encoder_rate_ms=10), lockstep=False, stamps=True)
    d, t0, v = _closed_loop_at(w)
    for k in range(10, 51, 10):
        _moving(w, 0, [k], v, t0)
        d.poll(0.05, k)
    assert d.wheels[0].samples == 5
    # the host stalls from cycle 50 to 110 (the pacer skips to the newest deadline): six estimates
    # and a heartbeat wait in the bus's queue, all taken in cycle 110
    _moving(w, 0, range(51, 111), v, t0, every=10)
    w.heartbeat(0, state=8, timestamp=t0 + 110 * DT)
    d.poll(0.05, 110)
    assert d.plausible[0].rejected == 0 and w.events == [] and d.wheels[0].samples == 11
    assert d.wheels[0].angle_rad == pytest.approx(v * 110 * DT, abs=1e-5)
    # positive control: the same burst clock judges a jump no wheel can make in 10 ms
    _moving(w, 0, [120], v, t0, offset_rad=3.0)
    d.poll(0.05, 111)
    assert d.plausible[0].rejected == 1 and d.wheels[0].samples == 11


@pytest.mark.parametrize("stamps", [True, False], ids=["bus-stamps", "stamps-without-the-freeze"])
def test_after_a_whole_host_freeze_the_bus_stamps_say_how_long_it_was(wire, stamps):
    """A freeze between the pacer's wake-up and the poll (a VM's whole-host stall) moves the cycle count by one
    while the wheel moves on: the estimate after it is stamped 25 ms after the one before, and judged over that
    (so this drive needs no freeze credit: drives/base.py `credit_freeze` is for the drives whose frames carry
    no such time). Stamps that do not show the freeze (taken as the test sends them, microseconds apart) leave
    the cycle count, and the same estimate is rejected."""
    w = wire(cfg(encoder_rate_ms=1), lockstep=False, stamps=stamps)
    d, t0, v = _closed_loop_at(w)
    for k in range(1, 21):
        _moving(w, 0, [k], v, t0)
        d.poll(0.05, k)
    _moving(w, 0, [46], v, t0)  # 25 ms frozen before cycle 21's poll: 0.5 rad, more than 70 rad/s x 1 ms
    d.poll(0.05, 21)
    if stamps:
        assert d.plausible[0].rejected == 0 and w.events == [] and d.wheels[0].samples == 21
        assert d.wheels[0].angle_rad == pytest.approx(v * 46 * DT, abs=1e-5)
    else:
        assert d.plausible[0].rejected == 1 and d.wheels[0].samples == 20


def test_an_estimate_after_a_late_heartbeat_is_held_for_the_next_one(wire):
    w = wire(cfg(heartbeat_timeout_s=0.05))
    d = w.drive
    for n in range(4):
        w.heartbeat(n, state=8)
    w.pump(1)
    time.sleep(0.1)  # the heartbeats are now older than the timeout
    w.estimate(1, 0.25, 0.0)
    w.pump(2)
    assert d.wheels[1].samples == 0 and d.extra_counters()["estimates_gated"] == 1
    w.heartbeat(1, state=8)
    w.pump(3)
    # taken as it arrived: in cycle 2 (its age counts from there), judged over the time from cycle 1
    assert (
        d.wheels[1].samples == 1 and d.wheels[1].last_cycle == 2 and d.wheels[1].angle_rad == pytest.approx(math.pi / 2)
    )
    time.sleep(0.1)
    w.estimate(1, 0.5, 0.0)
    w.heartbeat(1, state=1)  # ... but not when that heartbeat says the axis left closed loop
    w.pump(4)
    assert d.wheels[1].samples == 1


def test_foreign_heartbeat_is_reported_not_taken(wire):
    w = wire(cfg())
    w.heartbeat(9, state=8)
    w.estimate(9, 1.0, 1.0)
    w.pump()
    c = w.drive.extra_counters()
    assert c["foreign_heartbeat_nodes"] == {9: 1} and c["rejected_by"]["unknown ID"] == 1
    assert any("heartbeat from ODrive node 9, which no wheel uses" in e for e in w.events)


def test_e2e_claims_hold_on_the_wire(wire):
    """What `e2e` says: no counter/CRC, so a duplicate or a late old frame is taken as a new sample;
    only arrival time tells staleness (each sample's age in control periods)."""
    assert "duplicated, replayed or reordered frame cannot be detected" in OdriveDrive.e2e
    w = wire(cfg())
    d = w.drive
    for n in range(4):
        w.heartbeat(n, state=8)
    w.pump(1)
    w.estimate(0, 1.0, 0.0)
    w.estimate(0, 1.0, 0.0)  # duplicate
    w.pump(2)
    assert d.wheels[0].samples == 2  # both taken: a duplicate cannot be detected
    w.estimate(0, 1.01, 0.0)
    w.estimate(0, 1.0, 0.0)  # an older frame arriving late (reordered) becomes the newest sample
    w.pump(3)
    assert d.wheels[0].samples == 4 and d.wheels[0].angle_rad == pytest.approx(2 * math.pi)
    c = d.extra_counters()
    assert c["frames_rejected"] == 0 and c["frames_lost"] is None
    # staleness from arrival time only: no new estimate -> the age in control periods grows
    assert d.wheels[0].age(3) == 0 and d.wheels[0].age(53) == 50 and d.wheels[1].age(3) > 1 << 20


def test_sensing_is_the_float32_spacing_at_the_wheel():
    c = cfg(gear_ratio=(1.0, 1.0, 4.0, 4.0))
    s = OdriveDrive.sensing(c)
    # 128 motor turns: float32 spacing 2^-16 turn; at gear 1 that is 2*pi*2^-16 rad at the wheel
    assert s.angle_lsb_rad == pytest.approx(2 * math.pi * 2.0 ** -16)
    # 70 rad/s at the wheel = 11.1 turn/s (gear 1) -> spacing 2^-20 turn/s; 44.6 turn/s (gear 4) -> 2^-18 / 4
    assert s.speed_lsb_rad_s == pytest.approx(2 * math.pi * 2.0 ** -20)
    # 30 N*m at the wheel = 30 N*m at the motor (gear 1) -> 2^-19; 7.5 N*m (gear 4) -> 2^-21 * 4
    assert s.torque_lsb_nm == pytest.approx(2.0 ** -19)
    # the real wire's rounding never exceeds half of these within the stated ranges
    rng = np.random.default_rng(1)
    for lsb, hi, scale in ((s.angle_lsb_rad, 128.0, 2 * math.pi), (s.speed_lsb_rad_s, 70 / (2 * math.pi), 2 * math.pi),
                           (s.torque_lsb_nm, 30.0, 1.0)):
        x = rng.uniform(-hi, hi, 20000)
        err = np.abs(x.astype(np.float32).astype(np.float64) - x) * scale
        assert err.max() <= lsb / 2 + 1e-18
        assert quantise(1.0, lsb) == pytest.approx(1.0, abs=lsb)


# -- bus load ---------------------------------------------------------------------------------------
def test_bus_load_of_four_odrives():
    def worst(c, rate):
        return bus_load(rate, 1_000_000, OdriveDrive.schedule(c, rate))

    full = worst(cfg(), 1000.0)
    assert round(full.load_worst_pct, 1) == 108.5 and round(full.load_nominal_pct, 1) == 89.2
    assert round(worst(cfg(torque_dlc=4), 1000.0).load_worst_pct, 1) == 92.5
    assert round(worst(cfg(encoder_rate_ms=2.0), 500.0).load_worst_pct, 1) == 54.5
    assert round(worst(cfg(encoder_rate_ms=10.0), 1000.0).load_worst_pct, 1) == 59.9
    lines = fit_report(cfg(), 1000.0)
    print("\n".join(lines))
    assert lines[0].startswith("DOES NOT FIT: four ODrives need 108.5 %")
    assert any("two buses" in ln and "54.3 %" in ln for ln in lines)
    assert fit_report(cfg(encoder_rate_ms=2.0), 500.0)[0] == "fits: 54.5 % worst case of 1 Mbit/s"


# -- the twin's firmware behaviour (one axis, deterministic) ----------------------------------------
def test_twin_axis_position_mode_holds_position_and_torque_mode_rolls_off():
    ax = Axis(0, "0.5", 1.0 / 6.0)
    ax.power_on(0.0)
    assert ax.state == 1 and ax.control_mode == 3  # boots IDLE, POSITION_CONTROL
    assert ax.torque(0.0, 0.0, DT, 30.0) == 0.0  # IDLE: no torque
    ax.request_state(8, 0.0, 0.0)
    ax.input_torque = 1.0
    # POSITION mode: input torque is a feed-forward; 0.1 turn off the hold point pulls back
    # (pos_gain 20 * 0.1 turn = 2 turn/s, the vel_limit; * vel_gain 1/6 = 0.333 N*m)
    t = ax.torque(0.1, 0.0, DT, 30.0)
    assert t == pytest.approx(1.0 - 2.0 / 6.0, rel=1e-3)
    # TORQUE mode: limitVel clamps to vel_gain * (vel_limit - vel): 0.0167 N*m at 1.9 turn/s
    ax.control_mode = 1
    ax.input_torque = 5.0
    assert ax.torque(0.0, 1.9, DT, 30.0) == pytest.approx((2.0 - 1.9) / 6.0)
    assert ax.torque(0.0, 2.1, DT, 30.0) == pytest.approx(-0.1 / 6.0)  # brakes above the limit
    ax.vel_limit = 1000.0  # what Set_Limits sends by default
    assert ax.torque(0.0, 1.9, DT, 30.0) == 5.0
    # overspeed: |vel| > 1.2 * vel_limit disarms with CONTROLLER_FAILED (0.5)
    ax.vel_limit = 2.0
    assert ax.torque(0.0, 2.5, DT, 30.0) == 0.0 and ax.state == 1 and ax.error == 0x200 and ax.controller_flag
    assert ax.request_state(8, 0.0, 0.0) is None  # refused while an error is latched


def test_twin_torque_ramp_input_mode_is_slow():
    ax = Axis(0, "0.6", 1.0 / 6.0)
    ax.power_on(0.0)
    ax.error = 0  # past INITIALIZING
    ax.request_state(8, 0.0, 0.0)
    ax.control_mode, ax.input_mode, ax.vel_limit, ax.input_torque = 1, 6, 1000.0, 5.0
    for _ in range(1000):
        t = ax.torque(0.0, 0.0, DT, 30.0)
    assert t == pytest.approx(0.01)  # TORQUE_RAMP at the default 0.01 N*m/s: 10 mN*m after 1 s


def test_twin_frames_and_requests():
    sent = []
    c = cfg(firmware="0.5", ids=(1, 2, 3, 4))
    dev = get_device_class("odrive")(c, DT, DeviceLimits(30.0, 0.02, 10.0), lambda i, d: sent.append((i, d)))
    assert dev.accepts_remote and can_id(1, 0x1F) in dev.ids() and 0x300 not in dev.ids()
    dev.send_feedback([1.0, 2.0, 3.0, 4.0], [0.1, 0.2, 0.3, 0.4], 0)
    assert sent[0] == (can_id(1, 9), struct.pack("<ff", 0.0, 0.0))  # 0.5: not valid until closed loop -> 0.0
    sent.clear()
    dev.handle(can.Message(arbitration_id=can_id(2, 0), is_remote_frame=True, dlc=8), 0.0)
    assert sent == []  # 0.5: 0x000 is CANopen NMT, no Get_Version
    dev.handle(can.Message(arbitration_id=can_id(2, 9), data=b""), 0.0)  # 0.5: a 0-length 0x009 is a request
    dev.handle(can.Message(arbitration_id=can_id(2, 1), is_remote_frame=True, dlc=8), 0.0)
    assert [i for i, _ in sent] == [can_id(2, 9)]  # 0.5 ignores a heartbeat request (can_simple.cpp)
    sent.clear()
    dev.tick(0.0, 0)  # (real time)
    dev.send_status()  # the cyclic heartbeat: axis0 of each board now, axis1 2 ms later
    assert [i for i, _ in sent] == [can_id(1, 1), can_id(3, 1)]
    assert sent[0][1] == struct.pack("<IBBBB", 0, 1, 0, 0, 0x00)  # 0.5 heartbeat: IDLE, byte 7 0x00 as real frames
    dev.tick(0.0015, 1)
    assert len(sent) == 2
    dev.tick(0.0021, 2)
    assert [i for i, _ in sent[2:]] == [can_id(2, 1), can_id(4, 1)]
    # a short torque frame is refused and counted; a 4-byte one is read (0.5 has no length check)
    dev.handle(can.Message(arbitration_id=can_id(3, 0xE), data=b"\0\0"), 0.0)
    dev.handle(can.Message(arbitration_id=can_id(3, 0xE), data=struct.pack("<f", 1.5)), 0.0)
    assert dev.rx_rejected == 1 and dev.axes[2].input_torque == 1.5


# -- host <-> twin, real time -----------------------------------------------------------------------
@pytest.mark.realtime  # real-time host against the twin: load makes it late
def test_configure_activate_track_deactivate(rigs):
    r = rigs(cfg(ids=(3, 7, 12, 40), sign=(1, -1, 1, -1), gear_ratio=(1.0, 2.0, 3.0, 1.5)))
    r.start()
    d, twin = r.drive, r.twin
    assert [a.state for a in twin.axes] == [8] * 4 and [a.control_mode for a in twin.axes] == [1] * 4
    assert [a.vel_limit for a in twin.axes] == [1000.0] * 4
    assert all(w.health == WheelHealth.OK for w in d.wheels)
    ages, err = [], []

    def check(k, ws):
        ages.append(max(w.age(k) for w in ws))
        q = r.emu.plant.state[0:4]
        err.append(max(abs(ws[i].angle_rad - q[i]) for i in range(4)))
        return False

    # a speed loop on the measured wheel speeds: the torque reaches the plant through the twin
    r.run(400, torque=lambda ws: [4.0 * (2.0 - w.velocity_rad_s) for w in ws], on_cycle=check)
    assert all(w.health == WheelHealth.OK for w in d.read(r.cycle))
    print("sample age p50/p90/p99", np.percentile(ages, [50, 90, 99]), "samples", [w.samples for w in d.wheels])
    # host and emulator share one process (one GIL): on a loaded VM the emulator thread is starved for
    # several periods at a time (ages 0,1,2,3,4,0,...), so the age is printed, not asserted (a timing)
    assert all(w.samples >= 100 for w in d.wheels)
    assert np.median(err) < 0.05  # the measured angle follows the plant (within the age of a sample)
    t_in = [twin.axes[i].input_torque for i in range(4)]
    assert all(abs(t) > 0 for t in t_in)
    assert d.counters()["frames_rejected"] == 0 and twin.rx_rejected == 0
    tx = d.io.frames_tx
    sent: list[int] = []
    d.io.on_frame = lambda t, cid, data, is_tx, *rest: sent.append(cid) if is_tx and data else None
    d.deactivate()
    assert [a.state for a in twin.axes] == [1] * 4
    assert all(w.health == WheelHealth.INACTIVE and w.detail == "IDLE" for w in d.read(r.cycle)), r.emu_events[-6:]
    assert d.not_safe == []  # every axis confirmed IDLE by a heartbeat after the request
    n = d.io.frames_tx
    # 4 zero torques + 4 Set_Axis_State(IDLE) (+ the heartbeat requests, empty); repeated if unconfirmed
    assert len(sent) in (8, 16) and sorted(sent[:8]) == sorted(
        [can_id(n_, c) for n_ in (3, 7, 12, 40) for c in (0xE, 0x7)]
    )
    assert n > tx
    d.deactivate()  # idempotent: nothing more on the bus
    assert d.io.frames_tx == n


def test_activation_asks_for_the_heartbeat_instead_of_waiting_a_heartbeat_period(rigs):
    # The twin's plant (and its disturbance) runs from the first axis in closed loop, at zero torque
    # until the host is active. Waiting for the cyclic heartbeat (10 Hz here) left the robot undriven
    # for up to 100 ms: a real-time case-2 run started 11.5 mm off, as a constant error against the
    # ground truth (11.8 mm RMSE against 2.6 mm in lockstep). The host now asks each axis.
    r = rigs(cfg(ids=(3, 7, 12, 40)), sniff=True)
    r.start()
    undriven = r.emu.steps  # plant periods between the first axis in closed loop and the host active
    asked = set()
    m = r.sb.recv(0.0)
    while m is not None:
        if m.arbitration_id & 0x1F == 0x01 and (m.is_remote_frame or not m.data):
            asked.add(m.arbitration_id >> 5)
        m = r.sb.recv(0.0)
    print(f"plant periods undriven before the host was active: {undriven} (heartbeat period: 100)")
    assert asked == {3, 7, 12, 40}
    # (the undriven time is printed, not asserted: it is a timing, 4 periods here against 48 before)


def test_lockstep_handshake_and_one_step_per_torque_set(rigs):
    r = rigs(cfg(), lockstep=True)
    r.start()
    d = r.drive
    assert d.all_fresh()  # the Get_Encoder_Estimates request gave a closed-loop sample for step 0
    worst = 0.0
    for k in range(1, 201):
        d.consume()
        d.write([1.0, -1.0, 2.0, 0.5])
        end = time.monotonic() + 2.0
        while not d.all_fresh() and time.monotonic() < end:
            d.poll(0.01, k)
        assert d.all_fresh(), f"no estimates for step {k}"
        q = r.emu.plant.state[0:4]
        worst = max(worst, max(abs(d.wheels[i].angle_rad - q[i]) for i in range(4)))
    assert r.emu.steps == 200
    assert worst < 1e-5  # float32 turns at < 1 turn: < 1e-7 rad; the bound allows the plant's growth


def test_wrong_node_id_is_one_clear_line(rigs):
    r = rigs(cfg(ids=(0, 1, 2, 3)), cfg(ids=(0, 1, 2, 7)))
    with pytest.raises(DriveError) as e:
        r.drive.configure(0.6)
    msg = str(e.value)
    print(msg)
    assert "\n" not in msg
    assert "no heartbeat from ODrive node(s) 3 within 0.6 s" in msg
    assert "heartbeats seen from node(s) 0, 1, 2, 7: wrong node ID?" in msg


def test_firmware_0_5_on_a_0_6_host_is_refused(rigs):
    r = rigs(cfg(), cfg(firmware="0.5"))
    with pytest.raises(DriveError, match=r"did not answer Get_Version \(0x000\): firmware 0\.5\?") as e:
        r.drive.configure(1.0)
    assert e.value.exit_code == 2


def test_firmware_0_5_runs_and_gates_its_invalid_estimates(rigs):
    r = rigs(cfg(firmware="0.5", ids=(60, 61, 62, 63)))
    r.drive.configure(3.0)
    r.run(20, write=False)
    gated = r.drive.extra_counters()["estimates_gated"]
    assert gated > 0 and all(w.samples == 0 for w in r.drive.wheels)  # the 0.0 estimates of an IDLE 0.5 axis
    r.drive.activate(3.0)
    r.run(100, torque=lambda ws: [1.0] * 4)
    assert all(w.health == WheelHealth.OK and w.samples >= 50 for w in r.drive.wheels)
    assert r.drive.versions == [None] * 4  # no Get_Version on 0.5


def test_0_6_initializing_at_boot_is_never_a_fault(rigs):
    r = rigs(cfg())
    seen = []
    d = r.drive
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        d.poll(0.01, 0)
        seen += [(w.health, w.detail) for w in d.read(0) if w.samples == 0 and d.hb[w.wheel - 1] is not None]
    assert (WheelHealth.INACTIVE, "initializing, IDLE") in seen
    assert all(h != WheelHealth.FAULT for h, _ in seen)
    d.configure(2.0)
    d.activate(3.0)
    assert all(w.health == WheelHealth.OK for w in d.wheels)


def test_silence_is_lost_then_watchdog(rigs):
    r = rigs(cfg(), faults={"silence_at_s": 0.3, "silence_ms": 900.0})
    r.start()
    t = {}

    def watch(k, ws):
        now = time.monotonic()
        if "silent" not in t and r.emu.faults.silent(r.emu.t_s):
            t["silent"] = now
        if "silent" in t and "lost" not in t and all(w.health == WheelHealth.LOST for w in ws):
            t["lost"] = now
        if "lost" in t and all(w.health == WheelHealth.CMD_TIMEOUT for w in ws):
            t["timeout"] = now
            return True
        return False

    r.run(3000, torque=lambda ws: [0.5] * 4, on_cycle=watch)
    print({k: round(v - t["silent"], 3) for k, v in t.items()})
    assert "lost" in t and "timeout" in t, (t, [(w.health, w.detail) for w in r.drive.wheels])
    # heartbeat_timeout_s (0.5 s) after the last heartbeat, which came up to 100 ms before the silence:
    # never earlier (load can only make it later; the time is printed above, not asserted from above)
    assert t["lost"] - t["silent"] > 0.3
    assert r.twin.watchdog_trips == 4  # the host's frames did not reach the axes either
    assert "WATCHDOG_TIMER_EXPIRED" in r.drive.wheels[0].detail


@pytest.mark.realtime  # real-time host against the twin: load makes it late
def test_driver_reset_leaves_closed_loop(rigs):
    r = rigs(cfg(), faults={"reset_at_s": 0.5, "reset_node": 2}, disturbance=False)
    r.start()
    hit = {}
    angles = []

    def watch(k, ws):
        angles.append(ws[1].angle_rad)
        if ws[1].health != WheelHealth.OK:
            hit.setdefault("first", (ws[1].health, ws[1].detail))
            if "IDLE" in ws[1].detail and "initializing" not in ws[1].detail:
                hit["idle"] = (ws[1].health, ws[1].detail, [w.health for w in ws])
                return True
        return False

    r.run(2000, torque=lambda ws: [3.0] * 4, on_cycle=watch)
    assert hit["first"] == (WheelHealth.INACTIVE, "initializing, IDLE")  # 0.6 boots with INITIALIZING
    h, detail, others = hit["idle"]
    assert h == WheelHealth.INACTIVE and detail == "left closed loop: IDLE"
    assert others[0] == others[2] == others[3] == WheelHealth.OK
    twin = r.twin.axes[1]
    assert twin.control_mode == 3 and twin.vel_limit == 2.0  # a power cycle forgets the CAN-set config
    # the rebooted axis's position restarted at 0 turns where the wheel stood (a jump of `jump` rad
    # on the wire); the host never took that jump as a sample
    # on the wire at the reset (backwards: the wheels are driven forwards, the position restarts at 0)
    jump = abs(twin.origin_turns) * 2 * math.pi
    steps = [b - a for a, b in zip(angles, angles[1:])]
    print(f"position jump on the wire at the reset -{jump:.2f} rad; steps the host took "
          f"{min(steps):+.4f}..{max(steps):+.4f} rad")
    # (a real step per cycle is speed x period: < 0.1 rad here; after a host stall it is the stall's
    # motion, forwards, which the host takes as soon as the bus stamps show the stall's length)
    assert jump > 1.0 and min(steps) > -0.5


def test_heartbeat_loss_alone_is_lost(rigs):
    r = rigs(cfg(), faults={"heartbeat_loss_at_s": 0.2})
    r.start()
    t = {}

    def watch(k, ws):
        if "lost" not in t and r.emu.faults.heartbeats_lost(r.emu.t_s):
            t.setdefault("fault", time.monotonic())
        if "fault" in t and all(w.health == WheelHealth.LOST for w in ws):
            t["lost"] = time.monotonic()
            return True
        return False

    k = r.run(3000, torque=lambda ws: [0.3] * 4, on_cycle=watch)
    print(f"heartbeat loss -> all four LOST after {t['lost'] - t['fault']:.3f} s")
    assert k is not None and t["lost"] - t["fault"] > 0.4  # 0.5 s after the last heartbeat, never earlier
    assert "no heartbeat for" in r.drive.wheels[0].detail
    # the estimates still flow but are no longer taken: the gate needs a live heartbeat
    s = [w.samples for w in r.drive.wheels]
    g = r.drive.extra_counters()["estimates_gated"]
    # > 100 gated estimates (25 periods of four axes' 1 kHz estimates); a loaded host delivers them more
    # slowly, so the test waits for them (at most 3 s of periods) instead of counting a fixed 50 periods
    for _ in range(300):
        r.run(10, torque=lambda ws: [0.0] * 4)
        if r.drive.extra_counters()["estimates_gated"] > g + 100:
            break
    assert [w.samples for w in r.drive.wheels] == s
    assert r.drive.extra_counters()["estimates_gated"] > g + 100


def test_watchdog_trips_when_the_host_goes_quiet_and_recovers(rigs):
    r = rigs(cfg(), cmd_timeout_s=0.05)
    r.start()
    r.run(100, torque=lambda ws: [0.3] * 4)
    k = r.run(3000, write=False, on_cycle=lambda k, ws: all(w.health == WheelHealth.CMD_TIMEOUT for w in ws))
    assert k is not None, [(w.health, w.detail) for w in r.drive.wheels]
    assert r.twin.watchdog_trips >= 4 and all(a.state == 1 for a in r.twin.axes)
    assert r.drive.wheels[0].detail == "axis error WATCHDOG_TIMER_EXPIRED, IDLE"
    # recovery: Clear_Errors (configure) and Set_Axis_State(8) again
    r.drive.configure(2.0)
    r.drive.activate(3.0)
    assert all(w.health == WheelHealth.OK for w in r.drive.wheels)


def top_speed(rig, torque_nm, n=800):
    rig.start()
    top = []
    rig.run(n, torque=lambda ws: [torque_nm] * 4,
            on_cycle=lambda k, ws: top.append(max(abs(w.velocity_rad_s) for w in ws)) and False)
    return max(top), [w.health for w in rig.drive.read(rig.cycle)]


def test_without_set_limits_torque_is_rolled_off_above_2_turns_per_s(rigs):
    """The trap: with the ODrive's default vel_limit (2 turn/s) torque mode clamps torque to
    vel_gain * (2 - vel): 0.33 N*m at standstill, nothing at 2 turn/s, with every health OK."""
    r = rigs(cfg(set_limits=False), disturbance=False)
    v_default, health = top_speed(r, 10.0)
    assert any("rolls torque off above 0.0 rad/s" in t for _, t in r.events)
    assert all(a.vel_limit == 2.0 for a in r.twin.axes) and health == [WheelHealth.OK] * 4
    r2 = rigs(cfg(), disturbance=False)  # Set_Limits(vel_limit 1000 turn/s) at configure
    v_raised, _ = top_speed(r2, 10.0)
    print(f"top wheel speed after 0.8 s at 10 N*m: {v_default:.2f} rad/s (vel_limit 2 turn/s) vs "
          f"{v_raised:.2f} rad/s (Set_Limits 1000 turn/s)")
    assert v_default < 2 * 2 * math.pi * 1.01  # 12.57 rad/s at gear 1
    assert v_raised > 1.5 * v_default


def test_the_registry_finds_both_halves():
    from mwov_hil.drives import get_drive_class
    assert get_drive_class("odrive") is OdriveDrive
    assert get_device_class("odrive") is OdriveDevices

