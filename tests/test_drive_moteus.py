"""moteus: the host drive built on the `moteus` package, its twin from the protocol documentation, and
moteus's own library as a client of the twin over the loopback bus in CAN FD."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import random
import struct
import threading
import time
import uuid

import can
import numpy as np
import pytest

from drive_rig import Rig
from mwov_hil.drives import DriveConfigError, build_config
from mwov_hil.drives.moteus import MoteusDrive, fd_padded
from mwov_hil.records import CYCLE_INDEX as CI
from mwov_hil.scenarios import load_scenario
from mwov_hil.sim import simulate
from plant_emulator import EmulatorConfig, PlantEmulator
from plant_emulator.devices import DeviceLimits
from plant_emulator.devices.moteus import MoteusDevices, decode_value, encode_value

moteus = pytest.importorskip("moteus")


class _Wire:
    """A twin with its frames captured (no bus)."""

    def __init__(self, lockstep: bool = False, timeout_s: float = 0.05) -> None:
        self.sent: list[tuple[int, bytes]] = []
        self.dev = MoteusDevices(build_config("moteus"), 0.001, DeviceLimits(30.0, timeout_s),
                                 lambda cid, d: self.sent.append((cid, d)))
        self.dev.lockstep_mode = lockstep

    def frame(self, cid: int, data: bytes, now: float = 0.0, fd: bool = True) -> bool:
        done = self.dev.handle(can.Message(arbitration_id=cid, data=data, is_extended_id=cid > 0x7FF, is_fd=fd,
                                           bitrate_switch=fd), now)
        if done:
            self.dev.send_feedback([0.0] * 4, [0.0] * 4, 0)
        return done


def test_the_documented_example_frame():
    """can.md's example: mode position, 3 x int16 from 0x020 (position 0x0060, velocity 0x0120,
    feed-forward 0xff50), read 4 x int16 from 0x000 and 3 x int8 from 0x00d."""
    w = _Wire()
    assert w.frame(0x8001, bytes.fromhex("01000a07206000200150ff140400130d"))
    c = w.dev.ctrl[0]
    assert c.cmd[0x020] == pytest.approx(96 * 0.0001) and c.cmd[0x021] == pytest.approx(288 * 0.00025)
    assert c.cmd[0x022] == pytest.approx(-1.76)
    assert c.cmd[0x023] == 1.0 and math.isnan(c.cmd[0x025])  # unspecified: kp scale 1, maximum torque NaN
    (cid, data), = w.sent
    assert cid == 0x100  # from 1 to 0, standard ID
    # 24 04 00: reply int16, 4 registers from 0; mode 2 (preparing: the first command from stopped)
    assert data[:3] == bytes.fromhex("240400") and data[3:5] == b"\x02\x00"
    # 24 V (0.5 V LSB), 35 C, no fault
    assert data[11:13] == bytes.fromhex("230d") and data[13:16] == bytes([48, 35, 0])
    assert len(data) == 16 and data[16:] == b""  # 16 bytes is an FD length: no padding


def test_integer_scalings_and_nan():
    assert decode_value(0x001, 1, (96).to_bytes(2, "little", signed=True)) == pytest.approx(0.0096)
    assert decode_value(0x003, 0, b"\xfd") == -1.5  # int8 torque: 0.5 N*m
    assert math.isnan(decode_value(0x020, 1, b"\x00\x80"))  # the most negative integer
    assert encode_value(0x001, 1, math.nan) == b"\x00\x80"
    assert encode_value(0x001, 1, 100.0) == (32767).to_bytes(2, "little")  # saturated, not wrapped


def test_replies_only_when_asked_and_only_to_its_id_and_prefix():
    w = _Wire()
    query = bytes.fromhex("11001f01")
    w.frame(0x0001, query)  # bit 15 clear: no reply
    w.frame(0x8005, query)  # nobody has ID 5
    w.frame(0x18001, query)  # prefix 1: not ours
    assert w.sent == []
    w.frame(0x8301, query)  # from source 3: the reply goes to 3
    assert w.sent[0][0] == 0x103
    w.sent.clear()
    w.frame(0x8001, bytes.fromhex("0103") + b"\x05" + query)  # a write to read-only register 3 -> write error
    assert w.sent[0][1][:3] == bytes.fromhex("300302")


def test_watchdog_latches_timeout_until_stopped():
    w = _Wire(timeout_s=0.05)
    cmd = bytes.fromhex("01000a") + bytes.fromhex("0c0422") + b"\x00" * 16 + bytes.fromhex("1100")
    for t in (0.0, 0.001):
        w.frame(0x8001, cmd, now=t)
    assert w.dev.ctrl[0].mode == 10
    w.dev.tick(0.040, 40)
    assert w.dev.ctrl[0].mode == 10
    w.dev.tick(0.052, 52)
    assert w.dev.ctrl[0].mode == 11 and w.dev.watchdog_trips == 1
    w.frame(0x8001, cmd, now=0.06)
    assert w.dev.ctrl[0].mode == 11  # latched: a position command does not leave it
    w.frame(0x8001, bytes.fromhex("010000"), now=0.07)
    assert w.dev.ctrl[0].mode == 0


def test_host_frames_are_moteus_s_own_builder_output():
    cfg = build_config("moteus", gear_ratio=[2.0, 2.0, 2.0, 2.0], sign=[1, -1, 1, -1])
    sent: list[tuple[int, bytes]] = []

    class _IO:
        def send(self, cid: int, data: bytes, extended: bool = False) -> bool:
            sent.append((cid, data))
            return True

    d = MoteusDrive(None, cfg, 0.001)
    d.io = _IO()  # type: ignore[assignment]
    rng = random.Random(3)
    for _ in range(50):
        t = [rng.uniform(-40, 40) for _ in range(4)]
        sent.clear()
        d.write(t)
        for i, (cid, data) in enumerate(sent):
            lim = 30.0
            tw = max(-lim, min(lim, t[i]))
            c = moteus.Controller(i + 1)
            ref = c.make_position(position=math.nan, velocity=0.0, feedforward_torque=tw * cfg.wheels.sign[i] / 2.0,
                                  kp_scale=0.0, kd_scale=0.0, maximum_torque=15.0, query=True)
            assert cid == 0x8000 | (i + 1) and data == fd_padded(ref.data)
    assert d.clamped > 0


def test_bad_configuration_is_refused():
    with pytest.raises(DriveConfigError, match="1..127"):
        build_config("moteus", ids=[0, 1, 2, 3])
    with pytest.raises(DriveConfigError, match="host ID"):
        build_config("moteus", options={"host_id": 2})


def test_bus_load_of_four_moteus_at_1_khz():
    from mwov_hil.protocol.busload import bus_load

    cfg = build_config("moteus")
    sched = MoteusDrive.schedule(cfg, 1000.0)
    assert {m.dlc for m in sched} == {48, 24} and all(m.fd and m.brs for m in sched)
    one = bus_load(1000.0, 1_000_000, sched, data_bitrate=5_000_000)
    assert 90.0 < one.load_worst_pct < 100.0  # fits one 1/5 Mbit/s FD bus, but not the 70 % budget


def _lockstep(duration_s: float) -> tuple[float, float]:
    sc = dataclasses.replace(load_scenario("case2"), duration_s=duration_s)
    with Rig("moteus", sc) as rig:
        node = rig.node()
        node.startup()
        res = node.run()
    assert res.stopped_by == "end" and res.counters["hold_cycles"] == 0
    cfg = node.drive.cfg
    sim = simulate(dataclasses.replace(sc, sensing=MoteusDrive.sensing(cfg)), "nnasmc-robust")
    ideal = simulate(sc, "nnasmc-robust")
    d = float(np.abs(res.cycles[:, CI["est_x"]:CI["est_x"] + 2] - sim.block("est", 3)[:, :2]).max())
    # the tolerance (as bench/odrive_lockstep.py derives it for the ODrive's float32 wire): the wire rounds
    # each float32 reply by at most half its spacing; `sensing()` is a uniform quantiser whose LSB is the
    # spacing at the largest magnitude a run carries, so its error is <= LSB/2 and bounds the wire's; the
    # loop answers small sensor errors linearly, so run and simulation differ by at most the response to
    # |e_wire| + |e_quantiser| <= 2 * (LSB/2): twice the quantiser's own effect D = max |sim(sensing) -
    # sim(ideal)|; a floor of 1e-9 m for the summation order of doubles
    q = float(np.abs(sim.block("est", 3)[:, :2] - ideal.block("est", 3)[:, :2]).max())
    tol = max(2.0 * q, 1e-9)
    return d, tol


def test_lockstep_reproduces_the_simulation_within_the_wire_s_resolution():
    d, tol = _lockstep(1.0)
    print(f"moteus lockstep vs sim over 1 s: max |est diff| {d:.2e} m (tolerance 2 D = {tol:.2e} m)")
    assert d <= tol


@pytest.mark.slow
def test_lockstep_over_the_whole_case():
    d, tol = _lockstep(30.0)
    print(f"moteus lockstep vs sim over 30 s: max |est diff| {d:.2e} m (tolerance 2 D = {tol:.2e} m)")
    assert d <= tol


# -- moteus's own library against the twin -------------------------------------------------------
def _run(coro):
    return asyncio.new_event_loop().run_until_complete(coro)


@pytest.mark.realtime  # the twin's watchdog (0.05 s, set through `conf set`) against commands 5 ms apart
def test_moteus_library_talks_to_the_twin_over_loopback_fd(can_dir, monkeypatch):
    """moteus.Controller over moteus.PythonCan (python-can, our loopback interface, fd=True): query,
    stop, position commands in torque mode, `conf get/set` through moteus.Stream, the watchdog."""
    monkeypatch.setenv("MWOV_CAN_DIR", can_dir)
    ch = f"moteus-{uuid.uuid4().hex[:8]}"
    sc = dataclasses.replace(load_scenario("case2"), duration_s=30.0)
    emu_bus = can.Bus(interface="loopback", channel=ch, fd=True)
    emu = PlantEmulator(emu_bus, sc, EmulatorConfig(lockstep=False, drives=build_config("moteus"), cmd_timeout_s=0.2,
                                                    truth_id=None))
    th = threading.Thread(target=emu.run, daemon=True)
    th.start()
    rc = dict(can.rc)  # moteus's PythonCanDevice writes python-can's global defaults (fd=True, interface...)
    transport = moteus.PythonCan(interface="loopback", channel=ch, fd=True)
    try:
        async def session():
            c = moteus.Controller(2, transport=transport)
            r = await c.set_stop(query=True)
            assert r.id == 2 and r.values[moteus.Register.MODE] == moteus.Mode.STOPPED
            s = moteus.Stream(c, use_flow_control=False)
            got = float(await s.command(b"conf get servo.default_timeout_s", allow_any_response=True))
            assert got == pytest.approx(0.2)
            await s.command(b"conf set servo.default_timeout_s 0.05")
            assert float(
                await s.command(b"conf get servo.default_timeout_s", allow_any_response=True)
            ) == pytest.approx(0.05)
            modes = []
            for _ in range(20):
                r = await c.set_position(position=math.nan, velocity=0.0, feedforward_torque=0.25, kp_scale=0.0,
                                         kd_scale=0.0, query=True)
                modes.append(int(r.values[moteus.Register.MODE]))
                await asyncio.sleep(0.005)
            assert modes[0] == 2 and modes[-1] == moteus.Mode.POSITION
            assert r.values[moteus.Register.TORQUE] == pytest.approx(0.25)
            assert r.values[moteus.Register.FAULT] == 0 and r.values[moteus.Register.VOLTAGE] == pytest.approx(24.0)
            await asyncio.sleep(0.2)  # quiet for 4x the watchdog
            r = await c.query()
            assert r.values[moteus.Register.MODE] == moteus.Mode.TIMEOUT
            r = await c.set_position(position=math.nan, velocity=0.0, feedforward_torque=0.25, query=True)
            assert r.values[moteus.Register.MODE] == moteus.Mode.TIMEOUT  # latched
            r = await c.set_stop(query=True)
            assert r.values[moteus.Register.MODE] == moteus.Mode.STOPPED

        _run(asyncio.wait_for(session(), 60))
        assert emu.devices.stats()["timeouts"] == 1
    finally:
        transport.close()
        can.rc.clear()
        can.rc.update(rc)
        emu.stop()
        th.join(3)
        emu_bus.shutdown()


def test_sent_frames_are_fd_with_brs_and_logged_as_such():
    from mwov_hil.drives import FrameIO
    from mwov_hil.drives.io import F_BRS, F_EXT, F_FD

    ch = f"m-{uuid.uuid4().hex}"
    a, b = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    try:
        log: list[tuple] = []
        io = FrameIO(a, on_frame=lambda *f: log.append(f), accept_extended=True, fd=True, brs=True)
        MoteusDrive(io, build_config("moteus"), 0.001).write([0.1] * 4)
        m = b.recv(1.0)
        assert m is not None and m.is_fd and m.bitrate_switch and m.is_extended_id and len(m.data) == 48
        assert m.data[-1] == 0x50  # padded with NOP
        assert len(log) == 4 and all(f[5] == F_EXT | F_FD | F_BRS for f in log)
    finally:
        a.shutdown()
        b.shutdown()


def test_the_fixed_offset_reading_equals_moteus_s_parser():
    from moteus.protocol import parse_registers

    d = MoteusDrive(None, build_config("moteus"), 0.001)
    rng = random.Random(7)
    for _ in range(300):
        body = (bytes([0x21, 0x00, rng.choice([0, 2, 10, 11, 1])]) + bytes([0x2f, 0x01])
                + struct.pack("<fff", rng.uniform(-100, 100), rng.uniform(-50, 50), rng.uniform(-5, 5))
                + bytes([0x23, 0x0d, rng.randrange(0, 127), rng.randrange(0, 100), rng.choice([0, 33, 39])]))
        data = fd_padded(body)
        assert d._decode(0, data) == parse_registers(data).response
    assert d._fast and d._fast_n[0] == 300
    other = fd_padded(bytes.fromhex("2404000a005000000170ff230d181400"))  # int16 reply: moteus's parser reads it
    assert d._decode(1, other) == parse_registers(other).response



def _drive_and_twin(a: can.BusABC, b: can.BusABC) -> tuple[MoteusDrive, MoteusDevices]:
    """A moteus drive on bus `a` (real-time) and the moteus twin answering on bus `b` of the same virtual channel."""
    from mwov_hil.drives import FrameIO

    cfg = build_config("moteus")
    d = MoteusDrive(FrameIO(a, accept_extended=True, fd=True, brs=True), cfg, 0.001)
    twin = MoteusDevices(cfg, 0.001, DeviceLimits(30.0, 1.0),
                         lambda cid, data: b.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False,
                                                              is_fd=True, bitrate_switch=True)))
    return d, twin

def test_a_reply_read_after_a_host_stall_is_the_sample_of_its_command_s_cycle():
    """A moteus measures when asked. The host sends its commands in cycle 30, stalls, and reads the
    replies in cycle 60 (the pacer skipped the deadlines between): those samples describe cycle 30,
    and the next reply's 30 periods of motion are not a glitch. (Counted as the reading cycle's, the
    reply of cycle 61 moved 0.6 rad "in one period" and was rejected: the real-time fault stops.)"""
    ch = f"m-{uuid.uuid4().hex}"
    a, b = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    try:
        d, twin = _drive_and_twin(a, b)
        speed = 20.0  # rad/s at the wheel: 0.02 rad a period, 0.6 rad over the stall

        def answer(k: int) -> None:  # the twin measures at cycle k, when the four commands reach it
            for _ in range(4):
                m = b.recv(1.0)
                assert m is not None
                if twin.handle(m, k * 0.001):
                    twin.send_feedback([speed * k * 0.001] * 4, [speed] * 4, k)

        cycles = [*range(0, 31), *range(60, 90)]  # no cycle ran from 31 to 59: the host stalled
        for k in cycles:
            d.poll(0.05, k)
            d.read(k)
            d.write([0.0] * 4)
            answer(k)
        assert d.mode == [10] * 4
        assert [p.rejected for p in d.plausible] == [0] * 4
        assert [w.last_cycle for w in d.wheels] == [89] * 4  # the reply of cycle 88's command
        assert d.unanswered == 0
    finally:
        a.shutdown()
        b.shutdown()


def test_a_reply_after_a_whole_host_freeze_is_judged_over_the_time_since_its_command(monkeypatch):
    """A freeze between the pacer's wake-up and the poll (a VM's whole-host stall) moves the cycle count by one
    while the wheel moves on for 25 ms. A moteus measures when asked: the reply read after the freeze is the
    sample of the command before it, and the next one, measured when the command after the freeze reached it,
    holds the freeze's motion; its window (from the oldest unanswered command's send time to its reading)
    spans the freeze, so it is not a glitch (this drive needs no freeze credit: drives/base.py
    `credit_freeze`). The wall clock is the test's (the drive's and the virtual bus's time.time)."""

    now = [1.7e9]
    monkeypatch.setattr(time, "time", lambda: now[0])
    ch = f"m-{uuid.uuid4().hex}"
    a, b = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    try:
        d, twin = _drive_and_twin(a, b)
        speed, t0 = 20.0, now[0]  # rad/s at the wheel: 0.5 rad over the freeze, more than 70 rad/s x 1 ms

        def answer(k: int) -> None:  # the twin measures when the four commands reach it, on the test's clock
            for _ in range(4):
                m = b.recv(1.0)
                assert m is not None
                if twin.handle(m, now[0] - t0):
                    twin.send_feedback([speed * (now[0] - t0)] * 4, [speed] * 4, k)

        for k in range(60):
            now[0] += 0.025 if k == 31 else 0.0  # frozen after cycle 31's wake-up, before its poll
            d.poll(0.05, k)
            d.read(k)
            d.write([0.0] * 4)
            answer(k)
            now[0] += 0.001
        assert d.mode == [10] * 4
        assert [p.rejected for p in d.plausible] == [0] * 4
        assert d.wheels[0].angle_rad == pytest.approx(speed * (58 * 0.001 + 0.025), abs=1e-3)
        assert d.unanswered == 0
    finally:
        a.shutdown()
        b.shutdown()


def test_a_gap_between_commands_longer_than_the_watchdog_times_out_even_unticked():
    """The twin judges the commands' arrival times: a gap over servo.default_timeout_s latches mode 11
    at the next command, also when the twin came to its frames late and no tick fell in the gap."""
    w = _Wire(timeout_s=0.05)
    cmd = bytes.fromhex("01000a") + bytes.fromhex("0c0422") + b"\x00" * 16 + bytes.fromhex("1100")
    for t in (0.0, 0.001, 0.002):
        w.frame(0x8001, cmd, now=t)
    assert w.dev.ctrl[0].mode == 10
    w.frame(0x8001, cmd, now=0.06)  # 58 ms after the last one
    assert w.dev.ctrl[0].mode == 11 and w.dev.watchdog_trips == 1



def test_in_lockstep_a_slow_host_is_no_gap_for_the_watchdog():
    """In lockstep the plant waits for the host: 58 ms of wall time between two commands (a loaded host,
    user-mode Linux) is one plant period, so the twin stays in position mode (it latched mode 11, and
    the lockstep run then waited for feedback that never came)."""
    w = _Wire(lockstep=True, timeout_s=0.05)
    cmd = bytes.fromhex("01000a") + bytes.fromhex("0c0422") + b"\x00" * 16 + bytes.fromhex("1100")
    for t in (0.0, 0.001, 0.002):
        w.frame(0x8001, cmd, now=t)
    w.frame(0x8001, cmd, now=0.06)
    assert w.dev.ctrl[0].mode == 10 and w.dev.watchdog_trips == 0

def test_the_real_time_twin_answers_with_the_state_at_the_frame_s_arrival():
    """A twin that comes to a frame late (descheduled) first integrates the plant to the period the frame
    arrived in (its bus timestamp), with the torques in force until then, and answers with that state;
    it answered with the state of the last period it had integrated, then jumped by the whole delay."""
    import time as _time

    from mwov_hil.realtime.loop import RateLoop

    sc = dataclasses.replace(load_scenario("case2"), duration_s=1.0)
    bus = can.Bus(interface="virtual", channel=f"m-{uuid.uuid4().hex}")
    try:
        emu = PlantEmulator(bus, sc, EmulatorConfig(lockstep=False, drives=build_config("moteus")))
        emu._loop = loop = RateLoop(emu.dt, spin_s=0.0)
        t0 = loop.start()
        emu._wall_minus_loop = _time.time() - _time.perf_counter()
        emu.devices._running = True  # producing torque (as after the first position command)
        emu._last_k = 5
        late = can.Message(arbitration_id=0x8001, data=b"\x11\x00", is_extended_id=True, is_fd=True,
                           timestamp=t0 + 0.0155 + emu._wall_minus_loop)  # arrived in period 15
        at = emu._catch_up(late, now=t0 + 0.040)  # handled 40 ms after the start
        assert at == pytest.approx(t0 + 0.0155, abs=1e-6)
        assert emu._last_k == 15 and emu.steps == 10
        no_stamp = can.Message(arbitration_id=0x8001, data=b"", is_fd=True, timestamp=0.0)
        assert emu._catch_up(no_stamp, now=t0 + 0.0205) == t0 + 0.0205 and emu._last_k == 20
    finally:
        bus.shutdown()
