"""The CiA 402 and DJI C620 drives after a whole-host freeze in real time: the plausibility filter judges the samples
over the time that passed, not over the one control cycle the count moved (drives/base.py `credit_freeze`).

Both drives judge their samples by control cycles alone (a PDO and a C620 frame carry no time). A freeze after the
pacer's wake-up and before the poll stops the cycle count while the wheels move on; judged over one period, a
wheel's honest motion in the freeze was rejected three times and then taken as a moved position reference (a false
re-synchronisation, its jump lost to the odometry). The frames are the device twins' (plant_emulator/devices), read
by the drive's own poll; the host's clock is the test's. How each device's frames arrive decides what is credited:
- CiA 402: the drives sample at the SYNC the poll sends, so the one TPDO after the freeze holds all its motion;
- C620: the ESC sends every millisecond on its own clock and every frame is judged. Where a freeze's frames all
  arrive, queued (the emulated ESCs send what their late loop missed), they are one period apart and were never
  the bug; a receive FIFO that overwrote its oldest frames in the freeze puts the gap before the first frame read
  after it, which the credit covers.
Control cases: lockstep (where a host stall moves no plant time) is judged by cycles as before, and for CiA 402
the same jump with no time passing is still rejected (for the C620 such a jump is the unwrap's first: angle and
speed disagree).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import can
import pytest

from drive_rig import Rig
from mwov_hil.drives.dji_c620 import DjiC620Drive
from mwov_hil.drives.plausibility import Plausibility
from mwov_hil.drives.registry import build_config
from mwov_hil.scenarios import load_scenario
from plant_emulator.devices import DeviceLimits
from plant_emulator.devices.dji_c620 import DjiC620Devices


class TwinIO:
    """The drive's FrameIO, reduced to send and recv, wired to a device twin in this thread: what the drive sends
    the twin handles at once (a CiA 402 SYNC is answered at once, sampled at `state()`); what the twin sends waits in
    `queue` for the drive's next recv, stamped `stamp()` (the bus's receive time)."""

    def __init__(self, dev: Any, state: Any, stamp: Any) -> None:
        self.dev, self.state, self.stamp = dev, state, stamp
        self.queue: list[can.Message] = []
        self.k = 0
        dev.send = self.arrive
        dev.send_many = lambda frames: [self.arrive(c, d) for c, d in frames]

    def arrive(self, cid: int, data: bytes) -> None:
        self.queue.append(can.Message(arbitration_id=cid, data=data, is_extended_id=False, timestamp=self.stamp()))

    def send(self, cid: int, data: bytes) -> bool:
        done = self.dev.handle(can.Message(arbitration_id=cid, data=data, is_extended_id=False), self.stamp())
        if done and self.dev.sync_driven:
            q, w = self.state()
            self.dev.send_feedback(q, w, self.k)
        return True

    def recv(self, timeout_s: float = 0.0) -> list[can.Message]:
        out, self.queue = self.queue, []
        return out


# -- CiA 402 -------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cia402():
    """A CiA 402 drive brought up over the twin in real time (configure's SDOs, activate's state machine), then
    taken off the emulator's loop: its poll's SYNCs are answered by the same twin through TwinIO."""
    with Rig("cia402", dataclasses.replace(load_scenario("case2"), duration_s=1.0), lockstep=False) as rig:
        node = rig.node()
        node.startup()
        assert rig.emu is not None and rig._thread is not None
        rig.emu.stop()
        rig._thread.join(3)
        d = node.drive
        assert d.lifecycle == "active" and d._sync_mode == "loop"
        real_io = d.io
        yield d, rig.emu.devices
        d.io = real_io
        d._deactivated = True  # (the twin is off the bus: nothing would confirm a shutdown)


SPEED = 20.0  # rad/s: every wheel turning steadily


def _cia402_run(d: Any, dev: Any, freeze_s: float, *, glitch: bool = False, lockstep: bool = False) -> list[str]:
    """20 cycles, then one poll `freeze_s` late (the cycle count one more), then 5 more. The wheels turn at SPEED
    on the test's clock; `glitch`: the clock does not move in the freeze but the wheels jump as if it had."""
    events: list[str] = []
    d.on_event = lambda lv, t: events.append(t)
    d.plausible = [Plausibility(dt=d.dt) for _ in range(4)]
    d._poll_mark = None
    d.lockstep = lockstep
    now, angle = [100.0], [0.0]
    d.clock = lambda: now[0]
    io = TwinIO(dev, lambda: ([angle[0]] * 4, [SPEED] * 4), lambda: now[0])
    d.io = io
    k0 = d._sync_cycle + 1
    for k in range(k0, k0 + 26):
        step = d.dt + (freeze_s if k == k0 + 20 else 0.0)
        now[0] += d.dt if glitch else step
        angle[0] += SPEED * step
        io.k = k
        d.poll(0.0, k)
        d.read(k)
        d.write([0.0] * 4)
    d.lockstep = False
    return events


def test_cia402_a_freeze_before_the_poll_is_judged_over_its_time(cia402):
    d, dev = cia402
    credits = d.freeze_credits
    events = _cia402_run(d, dev, 0.025)  # 0.5 rad in 25 ms: more than 70 rad/s x one 2 ms period + margin
    assert [p.rejected for p in d.plausible] == [0] * 4, events
    assert [p.resyncs for p in d.plausible] == [0] * 4, events
    assert d.freeze_credits == credits + 1
    assert [w.samples > 0 for w in d.wheels] == [True] * 4
    assert abs(d.wheels[0].angle_rad - SPEED * (26 * d.dt + 0.025)) < 1e-3  # (the wheel's whole path)


@pytest.mark.parametrize("case", ["glitch", "lockstep"])
def test_cia402_the_same_jump_without_the_time_is_still_rejected(cia402, case):
    d, dev = cia402
    credits = d.freeze_credits
    events = _cia402_run(d, dev, 0.025, glitch=case == "glitch", lockstep=case == "lockstep")
    assert [p.rejected for p in d.plausible] == [3] * 4
    assert [p.resyncs for p in d.plausible] == [1] * 4
    assert d.freeze_credits == credits
    assert any("the position jumped" in e for e in events)


# -- DJI C620 ------------------------------------------------------------------------------------------------
DT = 1e-3


class _C620:
    """A host C620 drive (real time, active) and four emulated ESCs, the ESCs' clock in 1 ms periods, every wheel
    turning at `speed` (rad/s)."""

    def __init__(self, lockstep: bool = False, gear_ratio: float | None = None, speed: float = 4.5) -> None:
        self.speed = speed
        self.events: list[str] = []
        cfg = build_config("dji-c620") if gear_ratio is None else build_config("dji-c620", gear_ratio=gear_ratio)
        self.now = 100.0
        self.dev = DjiC620Devices(cfg, DT, DeviceLimits(), lambda cid, data: None, current_noise_raw=0,
                                  temp_noise_k=0)
        self.io = TwinIO(self.dev, lambda: None, lambda: self.now)
        self.d = DjiC620Drive(self.io, cfg, DT, lockstep=lockstep,  # type: ignore[arg-type]
                              on_event=lambda lv, t: self.events.append(t))
        self.d.clock = lambda: self.now
        self.d.lifecycle = "active"
        self.k = 0  # the ESCs' period
        self.cycle = 0  # the host's control cycle
        self.io.send(0x200, bytes(8))  # a zero-current group frame: the twin's plant clock runs

    def esc_periods(self, n: int, *, kept_newest: int | None = None) -> None:
        """The ESCs run `n` periods, through the twin's loop step (tick + send_feedback). `kept_newest`: the receive
        FIFO keeps only the last so many periods' frames of these (one that overwrites its oldest when full)."""
        start = len(self.io.queue)
        for _ in range(n):
            self.k += 1
            self.dev.tick(self.now, self.k)
            self.dev.send_feedback([self.speed * self.k * DT] * 4, [self.speed] * 4, self.k)
        if kept_newest is not None:
            del self.io.queue[start:len(self.io.queue) - 4 * kept_newest]

    def poll(self, step_s: float = DT) -> int:
        self.now += step_s
        self.cycle += 1
        return self.d.poll(0.0, self.cycle)

    def steady(self, n: int) -> None:
        for _ in range(n):
            self.esc_periods(1)
            self.poll()

    def truth(self) -> float:
        return self.speed * self.k * DT


def _fifo_kept_newest(gear_ratio: float | None, speed: float, lockstep: bool = False) -> _C620:
    """A 30 ms freeze of the whole host in which the receive FIFO kept the newest 3 ms of frames and overwrote the
    rest: the poll after it reads those, stamped at once; 29 ms of motion lie between the last frame before and
    the first after."""
    r = _C620(lockstep, gear_ratio, speed)
    r.steady(20)
    r.now += 0.030
    r.esc_periods(31, kept_newest=3)
    r.poll()
    r.steady(5)
    return r


# (M3508 through its 19.2:1 gearbox: the gap's motion under half a rotor turn, so the unwrap takes the right wrap
# from the frame sequence; through none (1:1): a wheel at speed, whose gap the old filter took as a moved reference)
GEARS = pytest.mark.parametrize("gear_ratio,speed", [(None, 4.5), (1.0, 20.0)], ids=["geared", "direct"])


@GEARS
def test_c620_a_freeze_before_the_poll_is_judged_over_its_time(gear_ratio, speed):
    r = _fifo_kept_newest(gear_ratio, speed)
    d = r.d
    assert [p.rejected for p in d.plausible] == [0] * 4, r.events
    assert [p.resyncs for p in d.plausible] == [0] * 4, r.events
    assert d.freeze_credits == 1
    assert abs(d.wheels[0].angle_rad - r.truth()) < 2e-3  # (the wheel's whole path, every turn counted)


def test_c620_every_frame_of_a_freeze_that_arrives_is_judged_one_period_apart():
    # A 25 ms freeze whose frames all arrive (queued; the emulated ESCs send what their late loop missed, up to
    # MAX_CATCH_UP periods): no gap, each frame one period after the one before (this held without the credit
    # too); the credit makes the first of them judged over the whole freeze, and changes nothing for the rest.
    r = _C620()
    r.steady(20)
    r.now += 0.025
    r.esc_periods(26)
    r.poll()
    r.steady(5)
    assert [p.rejected for p in r.d.plausible] == [0] * 4, r.events
    assert [w.samples for w in r.d.wheels] == [51] * 4
    assert r.d.freeze_credits == 1
    assert abs(r.d.wheels[0].angle_rad - r.truth()) < 2e-3


@GEARS
def test_c620_in_lockstep_the_same_jump_is_judged_by_cycles_as_before(gear_ratio, speed):
    # (in real time a jump with the host on time is the unwrap's first: angle and speed disagree, two frames
    # are refused as inconsistent before the filter sees one)
    r = _fifo_kept_newest(gear_ratio, speed, lockstep=True)
    assert r.d.freeze_credits == 0
    assert all(p.rejected > 0 for p in r.d.plausible), r.events  # the gap judged over one plant period
