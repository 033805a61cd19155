"""Bring-up checks against the twins, default and as shipped (`--factory-defaults`): the safe-state
promise after deactivate (the D1 case), the feedback-period refusal of `run` before any torque, the
hold budget, and drive-check's certificate."""

from __future__ import annotations

import re
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from drive_rig import Rig
from mwov_hil.analysis.export import can_frames
from mwov_hil.drives import build_config
from mwov_hil.drives.bringup import feedback_findings
from mwov_hil.drives.streams import measure
from plant_emulator.devices.setup import DeviceSetup

PY = sys.executable
SETUPS = {"default": False, "factory": True}


def odrive_rig(factory: bool, firmware: str = "0.6", **settings) -> Rig:
    return Rig("odrive", lockstep=False, drives=build_config("odrive", options={"firmware": firmware}),
               device_setup=DeviceSetup(factory, settings), cmd_timeout_ms=200.0)


@pytest.mark.realtime
@pytest.mark.parametrize("setup", SETUPS)
@pytest.mark.parametrize("firmware", ["0.6", "0.5"])
def test_an_axis_that_stays_in_closed_loop_is_named_after_deactivate(setup, firmware):
    """D1: the axis keeps CLOSED_LOOP_CONTROL after IDLE, with an error bit (0.6) / a controller flag
    (0.5) set, which the old test counted as out of closed loop. It is asked again, then named."""
    # (watchdog off: an armed one would drop the axis to IDLE by itself while the host waits)
    with odrive_rig(SETUPS[setup], firmware, ignore_idle=True, enable_watchdog=False) as rig:
        d = rig.node().drive
        d.configure(3.0)
        d.activate(3.0)
        ax = rig.emu.devices.axes[2]
        if firmware == "0.6":
            ax.error |= 0x4  # TIMING_ERROR while still in state 8
        else:
            ax.controller_flag = True
        d.deactivate()
        assert [a.state for a in rig.emu.devices.axes] == [8] * 4
        assert len(d.not_safe) == 4 and all(
            "still CLOSED_LOOP_CONTROL after two IDLE requests" in t for t in d.not_safe
        )
        assert d.not_safe[2].startswith("ODrive node 2 (wheel 3)")


@pytest.mark.realtime
@pytest.mark.parametrize("setup", SETUPS)
def test_a_good_axis_confirms_idle(setup):
    with odrive_rig(SETUPS[setup]) as rig:
        d = rig.node().drive
        d.configure(3.0)
        d.activate(3.0)
        d.deactivate()
        assert [a.state for a in rig.emu.devices.axes] == [1] * 4 and d.not_safe == []


@pytest.mark.realtime
@pytest.mark.parametrize("setup", SETUPS)
def test_feedback_period_measured(setup):
    with odrive_rig(SETUPS[setup]) as rig:
        d = rig.node().drive
        d.configure(3.0)
        rep = measure(d, 0.5)
        periods = [rep.feedback(i).period_ms for i in range(4)]
        hb = [rep.of(i, "heartbeat")[0].period_ms for i in range(4)]
        print(setup, "estimates", periods, "heartbeats", hb)
        f = feedback_findings(d, rep)
        if SETUPS[setup]:  # as shipped: 10 ms estimates under a 1 kHz controller
            assert all(8.0 < p < 13.0 for p in periods)
            assert [x.code for x in f] == ["feedback_period"] * 4 and "encoder_msg_rate_ms = 1" in f[0].fix
        else:
            assert all(p < 1.5 for p in periods) and f == []


def _run(*args: str, tmp: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "mwov_hil", "run", "--drives", "odrive", "-q", "--log-dir", str(tmp), *args],
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_run_refuses_a_factory_odrive_before_any_torque(tmp_path):
    p = _run("--factory-defaults", "--duration", "2", tmp=tmp_path)
    last = p.stderr.strip().splitlines()[-1]
    print(p.stderr)
    assert p.returncode == 2
    assert last.startswith("mwov-hil run: error: refusing to enable torque: wheel 1 (ID 0): feedback every")
    assert "encoder_msg_rate_ms = 1" in last and "--accept feedback-period" in last
    frames = can_frames(next(tmp_path.glob("*.mcap")))
    tx = [(cid, data) for _, cid, data, is_tx in frames if is_tx]
    torques = [struct.unpack_from("<f", d)[0] for cid, d in tx if cid & 0x1F == 0x0E]
    states = [struct.unpack_from("<I", d)[0] for cid, d in tx if cid & 0x1F == 0x07]
    assert torques and all(t == 0.0 for t in torques)  # only the shutdown's zero torque
    assert states and all(s == 1 for s in states)  # IDLE only: closed loop was never requested


@pytest.mark.slow
def test_run_with_too_many_holds_ends_non_zero(tmp_path):
    p = _run("--factory-defaults", "--accept", "feedback-period", "--duration", "1", tmp=tmp_path)
    last = p.stderr.strip().splitlines()[-1]
    print(p.stderr)
    assert p.returncode == 1
    # (where some holds coincided with host stalls of a busy machine the line says how many, and counts the rest)
    assert re.search(r"were zero-torque holds( \(\d+ of \d+ hold events coincided with host stalls\))?, above the "
                     r"1 % a run may hold", last), last


@pytest.mark.slow
def test_run_ends_loud_when_a_drive_stays_enabled(tmp_path):
    # (watchdog off: an armed one drops the axes to IDLE by itself once the host stops sending)
    p = _run("--device-set", "ignore_idle=true", "--device-set", "enable_watchdog=false", "--duration", "0.5",
             tmp=tmp_path)
    last = p.stderr.strip().splitlines()[-1]
    print(p.stderr)
    assert p.returncode == 1
    assert last.startswith("mwov-hil run: DRIVES NOT CONFIRMED SAFE after shutdown: ODrive node 0 (wheel 1): still "
                           "CLOSED_LOOP_CONTROL after two IDLE requests")
    assert "cut their power" in last
