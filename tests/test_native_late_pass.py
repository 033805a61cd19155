"""The emulated native drivers after a late pass of the emulator's real-time loop: the feedback of every period it
passed goes out, each after its own plant step (plant_emulator/emulator.py `_step_and_answer`), as a real driver's
timer sends every period whatever happens to the host.

A pass that came late between its clock read and its send (a VM's vCPU stolen from the emulator) sends its frame
late; the next pass, at once, stepped the plant over all the periods it missed and sent one frame, its counter one
on. The host took the late frame in one control cycle and that one in the next: the pass's motion between two of
its cycles, judged over one period, rejected three times and then taken as a moved position reference (a false
re-synchronisation, its jump lost to the odometry; seen in the babbling-node fault run). Real frames: the emulator's
period on a loopback bus, the host drive's poll on the same bus, both on the test's clock.
"""

from __future__ import annotations

import shutil
import tempfile

import can
import pytest

from mwov_hil.drives import native_rx
from mwov_hil.drives.config import DriveConfig, WheelMap
from mwov_hil.drives.io import FrameIO
from mwov_hil.drives.native import NativeDrive
from mwov_hil.protocol import HOST_COMMAND_ID, Command, HostCommand, encode_host_command
from mwov_hil.scenarios import load_scenario
from plant_emulator import EmulatorConfig, PlantEmulator

DT = 0.001


@pytest.mark.parametrize("fused", [True, False], ids=["compiled", "python"])
def test_a_late_pass_of_the_emulator_is_no_jump_between_two_control_cycles(fused):
    if fused and not native_rx.HAVE_COMPILED:
        pytest.skip("numba is not installed")
    base = tempfile.mkdtemp(prefix="nlp-")
    eb = can.Bus(interface="loopback", channel="n", base_dir=base)
    hb = can.Bus(interface="loopback", channel="n", base_dir=base, backlog=4000)
    events: list[str] = []
    try:
        emu = PlantEmulator(eb, load_scenario("case2"), EmulatorConfig())
        cfg = DriveConfig("native", WheelMap(ids=(1, 2, 3, 4), sign=(1, 1, 1, 1)), {"liveness_s": 0.5})
        d = NativeDrive(FrameIO(hb), cfg, DT, on_event=lambda lv, t: events.append(t))
        if not fused:
            d._rx = None
        now = [1.0]
        d.clock = lambda: now[0]
        hb.send(can.Message(arbitration_id=HOST_COMMAND_ID, is_extended_id=False,
                            data=encode_host_command(HostCommand(Command.ENABLE, 0xF, 0))))
        emu.drain(now[0])
        torque = [20.0] * 4  # (N m at every wheel, over the disturbance: the wheels speed up to ~35 rad/s)

        def cycle(k: int, emulator_pass: int | None) -> None:
            now[0] += DT
            d.write(torque)
            if emulator_pass is not None:
                emu._period(emulator_pass, now[0])
            d.poll(0.0, k)

        for k in range(200):
            cycle(k, k)
        assert min(abs(w) for w in emu.plant.state[4:8]) > 20.0  # rad/s: 20 ms move a wheel over 0.4 rad, more
        # than 70 rad/s x 1 ms + margin (0.12 rad), and the next three frames past their bounds (2, 3, 4 periods) too
        # pass 200 is stolen for 20 ms after its clock read: the host's cycles 200..219 see nothing, its frame comes
        # just before cycle 220's poll, and pass 220 (its deadline long gone) comes at once, before cycle 221's
        for k in range(200, 220):
            cycle(k, None)
        emu._period(200, now[0])
        cycle(220, None)
        cycle(221, 220)
        for k in range(222, 240):
            cycle(k, k)
        d.rx_state_to_python()
        assert [p.rejected for p in d.plausible] == [0] * 4, events
        assert [p.resyncs for p in d.plausible] == [0] * 4, events
        assert d.decoder.counters.skipped == 0  # (nothing was lost: the counters were consecutive all along)
        assert abs(d.wheels[0].angle_rad - emu.plant.state[0]) < 1e-3  # the wheel's whole path
    finally:
        eb.shutdown()
        hb.shutdown()
        shutil.rmtree(base, ignore_errors=True)
