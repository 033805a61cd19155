"""The native twin's compiled period (plant_emulator/devices/native_compiled.py) against the Python reference path:
the same frames on the wire bit for bit, the same plant states, the same rejections and counts, over a long
randomised stream of good and bad frames on the real loopback bus."""

import math
import random
import shutil
import tempfile

import can
import numpy as np
import pytest

from mwov_hil.model.plant_compiled import HAVE_COMPILED
from mwov_hil.protocol import (
    HOST_COMMAND_ID,
    WHEEL_TORQUE_CMD_ID,
    Command,
    DriverFault,
    DriverState,
    HostCommand,
    encode_host_command,
)
from mwov_hil.protocol.codec import pack_raw
from mwov_hil.protocol.clamp import DEFAULT_CLAMP_STATS
from mwov_hil.protocol.layout import layouts
from mwov_hil.scenarios import load_scenario
from plant_emulator import EmulatorConfig, PlantEmulator

pytestmark = pytest.mark.skipif(not HAVE_COMPILED, reason="numba is not installed: there is no compiled period")

_TORQUE = layouts()["WheelTorqueCmd"]


def _torque_frame(raw: tuple[int, int, int, int], counter: int) -> bytes:
    return pack_raw(_TORQUE, {"Torque1": raw[0], "Torque2": raw[1], "Torque3": raw[2], "Torque4": raw[3],
                              "Counter": counter})


def _stream(seed: int, n: int) -> list[tuple[float, int, list[can.Message]]]:
    """(time step s, plant periods, the frames of one period): commands with good, repeated, late and skipped
    counters, torques over the drivers' limit, bad CRCs, short and long frames, other IDs, extended, remote and error
    frames, enables, disables, emergency stops and fault clears on random nodes, gaps long enough to trip the
    watchdog, and periods where the plant advances 0 or several steps."""
    rnd = random.Random(seed)
    c, hc = 0, 0
    out = []

    def msg(can_id: int, data: bytes, **kw: object) -> can.Message:
        return can.Message(arbitration_id=can_id, data=data, is_extended_id=kw.pop("ext", False), **kw)  # type: ignore[arg-type]

    for k in range(n):
        frames = []
        r = rnd.random()
        if k < 2 or r < 0.03:
            cmd = Command.ENABLE if k < 2 else rnd.choice(list(Command))
            mask = 0xF if k < 2 else rnd.randrange(16)
            frames.append(msg(HOST_COMMAND_ID, encode_host_command(HostCommand(cmd, mask, hc))))
            hc = (hc + 1) % 16
        nf = rnd.choice((0, 1, 1, 1, 1, 1, 1, 2, 3))
        for _ in range(nf):
            raw = tuple(rnd.choice((rnd.randrange(-4096, 4096), rnd.randrange(-200, 200), 4095, -4096))
                        for _ in range(4))
            q = rnd.random()
            if q < 0.04:
                cnt = (c - 1) % 16  # a repeat: stale
            elif q < 0.08:
                cnt = (c - rnd.randrange(2, 9)) % 16  # late: out of order (or a re-sync)
            elif q < 0.12:
                c = (c + rnd.randrange(1, 7)) % 16  # frames lost: skipped
                cnt = c
                c = (c + 1) % 16
            else:
                cnt = c
                c = (c + 1) % 16
            data = _torque_frame(raw, cnt)  # type: ignore[arg-type]
            q = rnd.random()
            if q < 0.04:
                data = data[:-1] + bytes([data[-1] ^ (1 << rnd.randrange(8))])  # bad CRC
            elif q < 0.06:
                data = data[:rnd.randrange(0, 8)]  # short
            elif q < 0.07:
                frames.append(msg(WHEEL_TORQUE_CMD_ID, data, ext=True))  # extended: not the drivers'
                continue
            elif q < 0.08:
                frames.append(can.Message(arbitration_id=WHEEL_TORQUE_CMD_ID, is_remote_frame=True, dlc=8,
                                          is_extended_id=False))
                continue
            frames.append(msg(WHEEL_TORQUE_CMD_ID, data))
        if rnd.random() < 0.03:
            frames.append(msg(rnd.choice((0x555, 0x201, 0x7FF, 0x000)), bytes(rnd.randrange(9))))  # other IDs
        if rnd.random() < 0.01:
            frames.append(can.Message(arbitration_id=0x4, is_error_frame=True, data=bytes(8), is_extended_id=False))
        if rnd.random() < 0.1:
            rnd.shuffle(frames)
        dt = 0.025 if rnd.random() < 0.01 else 0.001  # a gap past the 20 ms watchdog
        periods = rnd.choice((1,) * 20 + (0, 2, 3, 13))  # 0: no period passed; several: the loop came late
        out.append((dt, periods, frames))
    return out


def _run(compiled: bool, stream: list[tuple[float, int, list[can.Message]]], mode: str = "calls") -> tuple:
    """`mode` "calls": drain, tick, step and answer; "loop": each period as the real-time loop runs it (`_period`:
    with the compiled period on the loopback bus, one compiled call for a period whose one frame is a torque
    command); "lockstep": each frame as the lockstep loop takes it (`_lockstep_frame`); "lockstep-bus": each frame
    sent on the bus and taken as the lockstep loop takes it there (`recv_frame`, then `_lockstep_take`: a plain
    classic frame as bytes, the others as Messages)."""
    base = tempfile.mkdtemp(prefix="emc-")
    eb = can.Bus(interface="loopback", channel="c", base_dir=base)
    hb = can.Bus(interface="loopback", channel="c", base_dir=base, backlog=4000)
    clamp0 = (dict(DEFAULT_CLAMP_STATS.clamped), dict(DEFAULT_CLAMP_STATS.non_finite))
    events: list[str] = []
    try:
        emu = PlantEmulator(eb, load_scenario("case2"), EmulatorConfig(compiled_period=compiled,
                                                                        lockstep=mode.startswith("lockstep")),
                            on_event=events.append)
        assert emu._compiled is compiled  # (both paths really run)
        hb.recv_batch(0.0)
        assert emu._fused is compiled
        fused = []
        if compiled:
            real = emu.devices.period_compiled
            emu.devices.period_compiled = lambda *a: (fused.append(1), real(*a))[1]
        now, per, kk, running = 1.0, [], 0, False
        for k, (dt, periods, frames) in enumerate(stream):
            now += dt
            emu._now = now
            if mode == "lockstep":
                done = None
                for m in frames:
                    emu.frames_rx += 1
                    running = emu._lockstep_frame(m, now, running)
            elif mode == "lockstep-bus":
                done = None
                for m in frames:
                    hb.send(m)
                    item = eb.recv_frame(0.0)
                    assert item is not None
                    emu.frames_rx += 1
                    running = emu._lockstep_take(item, now, running)
            elif mode == "loop":
                for m in frames:
                    hb.send(m)
                kk += periods
                done = emu._period(kk, now)
            else:
                for m in frames:
                    hb.send(m)
                done = emu.drain(now)
                emu.devices.tick(now, k)
                emu._step_and_answer(periods, None)  # (the loops' advance + send_feedback)
            if k % 50 == 0:
                emu.devices.send_status()
            per.append((done, [(m.arbitration_id, bytes(m.data)) for m in hb.recv_batch(0.0)], list(emu.plant.state),
                        emu.plant.t, emu.plant.applied, emu.zero_since))
        if compiled and mode != "calls":
            assert len(fused) > len(stream) // 2  # (most periods really are one compiled call)
        d = emu.devices
        clamp = ({k: v - clamp0[0].get(k, 0) for k, v in DEFAULT_CLAMP_STATS.clamped.items()},
                 {k: v - clamp0[1].get(k, 0) for k, v in DEFAULT_CLAMP_STATS.non_finite.items()})
        return (per, emu.frames_rx, emu.frames_sent, emu.other_frames, emu.send_errors, d.rx_rejected,
                d.watchdog_trips, emu.steps, d.decoder.counters.as_dict(), dict(d.decoder.e2e.skipped),
                d.decoder.e2e.skipped_total, [(x.state, x.faults, x.torque_cmd_nm, x.limited, x.rx_errors)
                                              for x in d.drivers], d.last_cmd_wall, clamp,
                [e for e in events if not e.startswith("compiling")])  # (a cold kernel cache says so once)
    finally:
        eb.shutdown()
        hb.shutdown()
        shutil.rmtree(base, ignore_errors=True)


@pytest.mark.parametrize("seed,mode", [(1, "calls"), (2, "calls"), (3, "loop"), (4, "loop"), (5, "lockstep"),
                                       (6, "lockstep-bus")])
def test_the_compiled_period_answers_a_random_stream_as_the_python_period_does(seed, mode):
    stream = _stream(seed, 1500)
    py, jit = _run(False, stream, mode), _run(True, stream, mode)
    for k, (a, b) in enumerate(zip(py[0], jit[0])):
        assert a == b, k  # the answers, plant state, time, applied torque, zero-torque clock of every period
    assert py[1:] == jit[1:]
    counts = py[8]
    # the stream has every kind of rejection, and torques over the limit, watchdog trips (not in lockstep: no
    # watchdog there) and lost frames
    assert all(counts[x] > 0 for x in ("accepted", "bad_crc", "stale", "out_of_order", "wrong_dlc", "unknown_id",
                                       "skipped"))
    assert py[3] > 0 and py[5] > 0 and (py[6] > 0 or mode.startswith("lockstep")) and py[12] is not None
    assert any(lim for _, _, _, lim, _ in py[11]) or any(st != DriverState.ENABLED for st, *_ in py[11])


def test_the_compiled_feedback_encodes_every_value_as_the_python_encoder_does():
    """Angles past the wrap, huge (the Python encoder's unbounded ints), NaN and inf; velocities past the clamp and
    NaN; every status: the same bytes and the same clamp and NaN counts, and counters that move on alike."""
    base = tempfile.mkdtemp(prefix="emc-")
    eb = can.Bus(interface="loopback", channel="f", base_dir=base)
    try:
        d = PlantEmulator(eb, load_scenario("case2"), EmulatorConfig()).devices
        rnd = random.Random(7)
        specials = [math.nan, math.inf, -math.inf, 1e300, -1e300, 2.0 ** 58, 838.86075, -838.86085, 65.535, -65.537,
                    0.00005, -0.00005, 0.001, -0.001, 0.0, -0.0]
        for k in range(3000):
            st = [rnd.choice(specials) if rnd.random() < 0.2 else rnd.uniform(-3000, 3000) for _ in range(4)]
            st += [rnd.choice(specials) if rnd.random() < 0.2 else rnd.uniform(-80, 80) for _ in range(4)]
            for x in d.drivers:
                x.state = rnd.choice(list(DriverState))
                x.faults = DriverFault(rnd.randrange(128))
                x.limited = rnd.random() < 0.5
            c0 = d._fbc.copy()
            s0 = (dict(DEFAULT_CLAMP_STATS.clamped), dict(DEFAULT_CLAMP_STATS.non_finite))
            ref = d.feedback_frames(st[0:4], st[4:8])
            s1 = (dict(DEFAULT_CLAMP_STATS.clamped), dict(DEFAULT_CLAMP_STATS.non_finite))
            c1 = d._fbc.copy()
            d._fbc[:] = c0
            got = d.feedback_compiled(st)
            assert got == ref, (k, st)
            assert (dict(DEFAULT_CLAMP_STATS.clamped), dict(DEFAULT_CLAMP_STATS.non_finite)) == tuple(
                {key: 2 * v - a.get(key, 0) for key, v in b.items()} for a, b in zip(s0, s1)), k
            assert np.array_equal(d._fbc, c1)
    finally:
        eb.shutdown()
        shutil.rmtree(base, ignore_errors=True)


def test_a_truth_frame_due_goes_out_with_the_feedback_in_one_send():
    """With the compiled period the 100 Hz ground-truth frame and the period's four feedback frames are one
    send_classic_batch (one doorbell); the frames on the bus, and their order, are the Python period's."""
    from mwov_hil.protocol import GROUND_TRUTH_POSE_ID, WHEEL_FEEDBACK_IDS

    got = {}
    for compiled in (False, True):
        base = tempfile.mkdtemp(prefix="emc-")
        eb = can.Bus(interface="loopback", channel="t", base_dir=base)
        hb = can.Bus(interface="loopback", channel="t", base_dir=base, backlog=1000)
        try:
            emu = PlantEmulator(eb, load_scenario("case2"), EmulatorConfig(compiled_period=compiled))
            hb.send(can.Message(arbitration_id=HOST_COMMAND_ID, is_extended_id=False,
                                data=encode_host_command(HostCommand(Command.ENABLE, 0xF, 0))))
            emu.drain(1.0)
            hb.recv_batch(0.0)
            sends: list[list[int]] = []
            real = emu._send_classic
            emu._send_classic = lambda frames, sends=sends, real=real: (sends.append([i for i, _ in frames]),
                                                                        real(frames))
            for periods in (3, 4, 2, 1, 12, 1):  # steps 3, 7, 9, 10, 22, 23: truth at 10 and 20
                emu._step_and_answer(periods, None)
            got[compiled] = ([(m.arbitration_id, bytes(m.data)) for m in hb.recv_batch(0.0)], sends)
        finally:
            eb.shutdown()
            hb.shutdown()
            shutil.rmtree(base, ignore_errors=True)
    assert got[True][0] == got[False][0]
    fb = list(WHEEL_FEEDBACK_IDS)
    truth = [i for i, _ in got[True][0]].count(GROUND_TRUTH_POSE_ID)
    assert truth == 2
    # (a late pass sends every period's feedback, each after its own step: 23 periods, 23 feedback sets; where a
    # truth frame falls due they all go in the one send, the truth frame after its step's)
    gt = GROUND_TRUTH_POSE_ID
    assert [i for i, _ in got[True][0]].count(fb[0]) == 23
    assert got[True][1] == [fb] * 9 + [[gt] + fb] + [fb * 9 + [gt] + fb * 3] + [fb]
    assert len(got[False][1]) == 23  # (the Python period: the truth frames went alone, through bus.send)
