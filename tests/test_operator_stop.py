"""The latching operator stop, run in lockstep against the plant emulator on a virtual bus.

What a stop must do, checked on what the node sent and logged: zero torque in the cycle the stop is
seen, the drives in their safe state (the twin reports them disabled), the controller frozen (its
integrators and weights the same at the reset as at the stop), no command but zero until an explicit
reset, and after the reset the drives enabled again and the trajectory continued from where it stood
(the run is longer by the time stopped). A reset with no stop, a second stop, a stop frame on the bus
and the tracking-error envelope too.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import uuid

import can
import numpy as np
import pytest

from mwov_hil.drives.base import WheelHealth
from mwov_hil.records import CYCLE_INDEX as CI
from mwov_hil.runtime.compose import make_node
from mwov_hil.runtime.node import NodeConfig
from mwov_hil.runtime.stop_latch import StopLatch
from mwov_hil.scenarios import load_scenario
from mwov_hil.scenarios.build import build_stack
from mwov_hil.scenarios.robot import CanMatch, StopFrames
from plant_emulator import EmulatorConfig, PlantEmulator
from test_freeze import same, state


def lockstep(sc, stack_or_name, latch=None, node_cfg=None, on_cycle=None, frames=(), drives=None):
    """A lockstep run on a private virtual bus; `on_cycle(k, node)` every 100 cycles; `frames`: (cycle,
    can.Message) sent by a third member of the bus at that cycle."""
    ch = f"stop-{uuid.uuid4().hex}"
    eb, cb, ob = (can.Bus(interface="virtual", channel=ch) for _ in range(3))
    emu = PlantEmulator(eb, sc, EmulatorConfig(lockstep=True, **({"drives": drives} if drives else {})))
    th = threading.Thread(target=emu.run, daemon=True)
    th.start()
    todo = sorted(frames, key=lambda f: f[0])

    def progress(k, n, node):
        while todo and todo[0][0] <= k:
            ob.send(todo.pop(0)[1])
        if on_cycle is not None:
            on_cycle(k, node)

    node = make_node(cb, sc, stack_or_name, node=node_cfg or NodeConfig(lockstep=True), keep_cycles_s=math.inf,
                     latch=latch, progress=progress, drives=drives)
    try:
        node.startup()
        res = node.run()
    finally:
        node.shutdown()
        emu.stop()
        th.join(3)
        for b in (eb, cb, ob):
            b.shutdown()
    return node, res, emu


@pytest.mark.slow  # (several lockstep runs or a subprocess run: 10-60 s on a loaded VM)
def test_a_stop_latches_zero_torque_and_freezes_until_the_reset():
    sc = dataclasses.replace(load_scenario("case2"), duration_s=3.0)
    stack = build_stack(sc, "nnasmc-robust")
    latch = StopLatch()
    seen = {}
    K = 2000  # the stop at K + 500 (kept cycles: the ring holds the last sc.steps of them)

    def snapshot(node):
        # The loop's compiled step keeps the odometry's and the outer PID's state in its buffer: copy it into
        # the Python stack first (pull), and leave out the buffer's rows that are the cycle's inputs, outputs
        # and the stack's own state (`_buf`, `io`, `k` and their views); the controller's state is `inner._st`
        if node.stack.compiled is not None:
            node.stack.compiled.pull()
        got = {**state(node.stack.inner, "inner."), **state(node.stack.outer, "outer.")}
        return {k: v for k, v in got.items()
                if k not in ("inner._buf", "inner.io", "inner.k", "inner._in_a", "inner._in_b", "inner._out")}

    def on_cycle(k, node):
        if k == K + 500:
            seen["at_stop"] = snapshot(node)
            seen["w"] = node.stack.inner.w.copy()
            latch.stop("test")  # taken at the next cycle's feedback
        elif k == K + 600:
            latch.stop("test again")  # a second stop while stopped: noted, nothing more
            seen["health"] = [w.health for w in node.drive.wheels]
        elif k == K + 800:
            seen["at_reset"] = snapshot(node)
            latch.reset("test")  # taken at the next cycle; control from the one after
        elif k == K + 1000:
            latch.reset("test, no stop")  # ignored: nothing is stopped

    node, res, emu = lockstep(sc, stack, latch, on_cycle=on_cycle)
    assert res.stopped_by == "end" and res.fault == ""
    u = res.cycles[:, CI["u1"]:CI["u1"] + 4]
    k = res.cycles[:, CI["cycle"]].astype(int)
    # zero torque from the cycle the stop was taken in to the reset, and control before and after
    stopped = (k >= K + 501) & (k <= K + 801)
    assert stopped.sum() == 301 and np.all(u[stopped] == 0.0)
    assert np.abs(u[(k > K + 400) & (k <= K + 500)]).max() > 0.05 and np.abs(u[k > K + 900]).max() > 0.05
    # the drives were in their safe state: the twin's drivers reported themselves disabled
    assert seen["health"] == [WheelHealth.INACTIVE] * 4
    # nothing integrated or learned while stopped; the weights are the same array values. A compiled inner
    # controller runs on its kernel state (`inner._st`, compared here); the Python object inside it
    # (`inner.scalar`) is a mirror brought up to date only when the stop steps it, so it is left out.
    compared = {k: v for k, v in seen["at_stop"].items() if not k.startswith("inner.scalar.")}
    assert "inner._st" in compared or not any(k.startswith("inner.scalar.") for k in seen["at_stop"])
    assert same(compared, seen["at_reset"]) == []
    assert np.linalg.norm(seen["w"]) > 0
    # the run is the trajectory plus the 301 cycles it stood still plus the 0.5 s the resume ramp (1 s)
    # puts the reference behind; the reference did not move while stopped
    assert res.n_cycles == sc.steps + 301 + 500 and res.counters["operator_paused_cycles"] == 301
    ref = res.cycles[:, CI["ref_x"]:CI["ref_x"] + 2]
    assert np.all(ref[stopped] == ref[k == K + 501])
    c = res.counters
    assert (c["operator_stops"], c["operator_resets"], c["operator_inputs_ignored"]) == (1, 1, 2)
    texts = [t for _, _, t in res.events]
    assert any(t.startswith("operator stop at t = 2.501 s (test)") for t in texts)
    assert any(t.startswith("operator reset at t = 2.801 s (test)") for t in texts)
    assert (
        sum("ignored: already stopped" in t for t in texts) == 1
        and sum("ignored: not stopped" in t for t in texts) == 1
    )
    resumed = [t for t in texts if t.startswith("control resumed")]
    assert len(resumed) == 1 and "t = 2.802 s" in resumed[0]


@pytest.mark.slow  # (several lockstep runs or a subprocess run: 10-60 s on a loaded VM)
def test_the_first_command_after_a_reset_is_bounded_by_the_soft_start_and_the_resume_ramp():
    """After 0.2 s stopped (the drives released: the robot coasts ahead of the frozen reference) the
    first command after the reset is at most 1/500 of the torque limit with a 0.5 s soft start; without
    one it is the frozen controller's answer to the pose error the coasting left, smaller when the
    reference starts again from rest (the resume ramp) than when it moves on at once."""
    from mwov_hil.control import ControlStack, make_inner

    sc = dataclasses.replace(load_scenario("rectangle"), duration_s=3.0)
    peaks = {}
    for ramp_s in (1.0, 0.0):
        for soft in (0.5, 0.0):
            inner = make_inner("nnasmc-robust", sc.plant.nominal, sc.dt)
            stack = ControlStack(sc.make_trajectory(), inner, sc.plant.nominal, sc.dt, torque_limit_nm=5.0,
                                 soft_start_s=soft)
            latch = StopLatch()

            def on_cycle(k, node, latch=latch):
                if k == 1000:
                    latch.stop("test")
                elif k == 1200:
                    latch.reset("test")

            node, res, _ = lockstep(sc, stack, latch, on_cycle=on_cycle,
                                    node_cfg=NodeConfig(lockstep=True, resume_ramp_s=ramp_s))
            k = res.cycles[:, CI["cycle"]].astype(int)
            u = np.abs(res.cycles[:, CI["u1"]:CI["u1"] + 4]).max(axis=1)
            first = u[k == 1202][0]  # the reset is taken at 1201 (a zero cycle), control from 1202
            peaks[ramp_s, soft] = first
            ev = [t for _, _, t in res.events if t.startswith("control resumed")]
            assert len(ev) == 1 and f"peak |u| = {first:.4g} N*m" in ev[0]
            print(f"resume ramp {ramp_s} s, soft start {soft} s: first command after the reset peak |u| = "
                  f"{first:.3g} N*m; largest in the next 100 ms {u[(k >= 1202) & (k < 1302)].max():.3g} N*m; "
                  f"largest in the 0.2 s before the stop {u[(k > 800) & (k < 1000)].max():.3g} N*m")
    assert peaks[1.0, 0.5] <= 5.0 / 500 + 1e-12 and peaks[0.0, 0.5] <= 5.0 / 500 + 1e-12
    assert peaks[1.0, 0.0] < peaks[0.0, 0.0]


def test_a_stop_frame_on_the_bus_latches_and_the_reset_frame_resumes():
    sc = dataclasses.replace(load_scenario("first-motion"), duration_s=1.0)
    latch = StopLatch(StopFrames(CanMatch(0x0E0, b"\x01"), CanMatch(0x0E1, b"\x01")))
    frames = [(300, can.Message(arbitration_id=0x0E0, data=b"\x00", is_extended_id=False)),  # wrong data: nothing
              (400, can.Message(arbitration_id=0x0E0, data=b"\x01\xff", is_extended_id=False)),
              (600, can.Message(arbitration_id=0x0E1, data=b"\x01", is_extended_id=False))]
    node, res, _ = lockstep(sc, "pid", latch, frames=frames)
    texts = [t for _, _, t in res.events]
    stops = [t for t in texts if t.startswith("operator stop")]
    assert len(stops) == 1 and "(CAN 0x0E0 01 FF)" in stops[0]
    assert any(t.startswith("operator reset") and "(CAN 0x0E1)" in t for t in texts)
    assert res.counters["operator_stops"] == 1 and res.counters["operator_resets"] == 1
    assert res.n_cycles > sc.steps


def test_a_stop_frame_id_the_drives_use_is_refused():
    from mwov_hil.protocol import WHEEL_TORQUE_CMD_ID

    sc = dataclasses.replace(load_scenario("first-motion"), duration_s=0.1)
    bus = can.Bus(interface="virtual", channel=f"x-{uuid.uuid4().hex}")
    try:
        with pytest.raises(ValueError, match="operator stop frame .* is an ID the native drives use"):
            make_node(bus, sc, "pid", latch=StopLatch(StopFrames(CanMatch(WHEEL_TORQUE_CMD_ID))))
    finally:
        bus.shutdown()


def test_the_tracking_error_envelope_is_a_fault_stop_with_zero_torque():
    # the robot starts 1 m from the lemniscate: far outside a 5 cm envelope at once
    sc = dataclasses.replace(load_scenario("case2"), duration_s=1.0)
    node, res, _ = lockstep(sc, "pid", node_cfg=NodeConfig(lockstep=True, envelope_m=0.05))
    assert res.stopped_by == "fault" and "tracking error 100.0 cm is beyond the envelope of 5 cm" in res.fault
    assert res.n_cycles == 0  # the first cycle is the fault: no controller command was sent
    sc = dataclasses.replace(load_scenario("first-motion"), duration_s=1.0)
    node, res, _ = lockstep(sc, "pid", node_cfg=NodeConfig(lockstep=True, envelope_m=0.05, envelope_rad=0.1))
    assert res.stopped_by == "end"
    with pytest.raises(ValueError, match="envelope_m must be a number > 0"):
        NodeConfig(envelope_m=0.0)



@pytest.mark.slow  # (several lockstep runs or a subprocess run: 10-60 s on a loaded VM)
def test_run_stops_on_sigusr1_resumes_on_sigusr2_and_the_log_analyze_and_report_show_it(tmp_path):
    """The whole path: `mwov-hil run` (lockstep, the emulator as a child) stopped by SIGUSR1 and reset by
    SIGUSR2; the MCAP log holds both events, `analyze` and `report` list them."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time

    from mwov_hil.cli.main import main

    # 10 s of run time, far more than the signals' 0.8 s of waits: a lockstep run outpaces the clock
    p = subprocess.Popen([sys.executable, "-m", "mwov_hil", "run", "-s", "first-motion", "--lockstep", "--duration",
                          "10", "--log-dir", str(tmp_path), "--no-keys", "--soft-start", "0.2", "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, PYTHONUNBUFFERED="1"))
    lines: list[str] = []

    def wait_for(text: str, timeout: float = 60.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            line = p.stderr.readline()
            if not line:
                break
            lines.append(line)
            if text in line:
                return
        raise AssertionError(f"no {text!r} in: {''.join(lines)}")

    try:
        wait_for("drivers enabled")
        time.sleep(0.3)
        p.send_signal(signal.SIGUSR1)
        wait_for("operator stop at")
        time.sleep(0.5)
        p.send_signal(signal.SIGUSR2)
        wait_for("control resumed")
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    lines.append(err)
    assert p.returncode == 0, "".join(lines)
    summary = json.loads(out)
    assert summary["counters"]["operator_stops"] == 1 and summary["counters"]["operator_resets"] == 1
    log = next(tmp_path.glob("*.mcap"))
    from mwov_hil.log.reader import load_run
    from mwov_hil.analysis.report import operator_events

    ops = operator_events(load_run(log))
    assert [o["what"] for o in ops] == ["stop", "reset", "resume"]
    assert ops[0]["source"] == "SIGUSR1" and ops[1]["source"] == "SIGUSR2"
    assert 0 <= ops[0]["zero_torque_after_ms"] < 1000 and ops[2]["peak_u_nm"] >= 0
    assert main(["analyze", str(log)]) == 0
    html = tmp_path / "r.html"
    assert main(["report", str(log), "-o", str(html)]) == 0
    text = html.read_text()
    assert "<h2>Operator stops</h2>" in text and "SIGUSR1" in text and "SIGUSR2" in text


def test_the_resume_ramp_starts_the_reference_from_rest_and_rejoins_it_half_a_ramp_late():
    from mwov_hil.control import ControlStack, make_inner

    sc = load_scenario("rectangle")
    tr = sc.make_trajectory()
    stack = ControlStack(tr, make_inner("pid", sc.plant.nominal, sc.dt), sc.plant.nominal, sc.dt)
    stack.retime_from(2.0, 1.0)
    assert stack.trajectory_lag_s == pytest.approx(0.5)
    r0, v0, a0 = stack._sample(2.0)
    assert r0 == tr.sample(2.0)[0] and v0 == (0.0, 0.0, 0.0) and a0 == (0.0, 0.0, 0.0)
    speeds = [math.hypot(*stack._sample(2.0 + i * 1e-3)[1][:2]) for i in range(1001)]
    assert all(b >= a - 1e-12 for a, b in zip(speeds[:400], speeds[1:401]))  # speeding up from rest
    r, v, a = stack._sample(3.5)
    assert (r, v, a) == tr.sample(3.0) and stack.trajectory_lag_s == 0.5
    stack.retime_from(4.0, 0.5)  # a second resume: the lags add up
    stack._sample(5.0)
    assert stack.trajectory_lag_s == pytest.approx(0.75) and stack._sample(5.0) == tr.sample(4.25)


@pytest.mark.parametrize("kind", ["odrive", "dji-c620", "cia402"])
def test_every_drive_kind_stops_to_its_safe_state_and_comes_back_on_the_reset(kind):
    """Stopped, an ODrive is IDLE (its estimates are not taken), a CiA 402 drive SWITCH ON DISABLED and
    PRE-OPERATIONAL (no PDOs), a C620 gets zero current: the run waits (in lockstep on the clock) and
    the reset enables them again."""
    from mwov_hil.drives import build_config
    from mwov_hil.drives.registry import control_rate_hz

    drives = build_config(kind)
    sc = dataclasses.replace(load_scenario("first-motion"), duration_s=1.0)
    sc = dataclasses.replace(sc, rate_hz=control_rate_hz(drives, sc.rate_hz))
    latch = StopLatch()
    seen = {}

    def on_cycle(k, node):
        if k == 200:
            latch.stop("test")
        elif k == 300:
            seen["health"] = {w.health for w in node.drive.wheels}
            latch.reset("test")

    node, res, _ = lockstep(sc, "pid", latch, on_cycle=on_cycle, drives=drives)
    assert res.stopped_by == "end", res.fault
    assert res.counters["operator_stops"] == 1 and res.counters["operator_resets"] == 1
    k = res.cycles[:, CI["cycle"]].astype(int)
    u = res.cycles[:, CI["u1"]:CI["u1"] + 4]
    assert np.all(u[(k >= 201) & (k <= 301)] == 0.0) and np.abs(u[k > 400]).max() > 0
    if kind != "dji-c620":  # (a C620 has no enabled state to leave: zero current is its safe state)
        assert seen["health"] == {WheelHealth.INACTIVE}
    assert any(t.startswith("control resumed") for _, _, t in res.events)


@pytest.mark.slow  # (several lockstep runs or a subprocess run: 10-60 s on a loaded VM)
def test_the_terminal_keys_stop_and_reset_a_run_on_a_real_tty(tmp_path):
    """`run` with a pseudo-terminal as stdin (what a user's shell gives it): SPACE stops, r resets; the
    terminal's mode is restored when the run ends."""
    import os
    import pty
    import subprocess
    import sys
    import termios
    import time

    import fcntl

    master, slave = pty.openpty()
    before = termios.tcgetattr(slave)

    def own_terminal() -> None:  # as a shell starts a job: its own session, the pty its controlling terminal
        os.setsid()
        fcntl.ioctl(0, termios.TIOCSCTTY, 0)

    # 10 s of run time: a lockstep run outpaces the clock (1.5 s ran in 0.7 s on a quiet VM, and ended before the key
    # reached it), so the run must outlast the keys by far, whatever the machine's speed
    p = subprocess.Popen([sys.executable, "-m", "mwov_hil", "run", "-s", "first-motion", "--lockstep", "--duration",
                          "10", "--no-log"], stdin=slave, stdout=subprocess.PIPE, preexec_fn=own_terminal,
                         stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    lines: list[str] = []

    def wait_for(text: str, timeout: float = 60.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            line = p.stderr.readline()
            if not line:
                break
            lines.append(line)
            if text in line:
                return
        raise AssertionError(f"no {text!r} in: {''.join(lines)}")

    try:
        wait_for("operator stop: SPACE or s, SIGUSR1; reset: r, SIGUSR2")
        wait_for("drivers enabled")
        time.sleep(0.3)
        os.write(master, b" ")
        wait_for("operator stop at")
        os.write(master, b"r")
        wait_for("control resumed")
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        after = termios.tcgetattr(slave)
        os.close(master)
        os.close(slave)
    assert p.returncode == 0, "".join(lines) + err
    assert "(key ' ')" in "".join(lines)
    assert "operator stops: 1, resets 1, inputs ignored 0; the trajectory stood still for" in out
    assert after == before  # cbreak undone


def test_a_terminal_the_run_does_not_own_in_the_foreground_is_left_alone():
    """stdin a terminal, but the run not in its foreground process group (started with `&`): reading or
    setting it would stop the process (SIGTTIN/SIGTTOU), so no keys, and the run goes on."""
    import os
    import pty
    import subprocess
    import sys

    master, slave = pty.openpty()
    try:
        r = subprocess.run([sys.executable, "-m", "mwov_hil", "run", "-s", "first-motion", "--lockstep",
                            "--duration", "0.3", "--no-log"], stdin=slave, capture_output=True, text=True,
                           timeout=120)
    finally:
        os.close(master)
        os.close(slave)
    assert r.returncode == 0, r.stderr
    assert "operator stop: SIGUSR1; reset: SIGUSR2" in r.stderr
