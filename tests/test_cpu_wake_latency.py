"""The real-time processes hold the CPUs' wake-up latency at 0 (PM QoS, /dev/cpu_dma_latency) while they run.

The request is what the kernel reads: a binary s32 (microseconds) written to the device, alive while the file stays
open. A regular file stands in for the device where the test cannot write the real one; where it can (root), the
real device is held and the kernel's idle accounting shows no CPU entered its halt state while it was held.
"""

import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mwov_hil.realtime import sched


@pytest.fixture(autouse=True)
def _released():
    sched.release_cpu_wake_latency()
    yield
    sched.release_cpu_wake_latency()


def _open_fds_to(path: Path) -> int:
    n = 0
    for fd in os.listdir("/proc/self/fd"):
        try:
            if os.readlink(f"/proc/self/fd/{fd}") == str(path):
                n += 1
        except OSError:
            pass
    return n


def test_a_fifo_priority_holds_the_latency_at_zero_until_released(tmp_path, monkeypatch):
    monkeypatch.delenv(sched.ALLOW_IDLE_ENV, raising=False)
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    st = sched.apply_realtime(None, None, latency_path=str(dev))
    assert not st.idle_latency_held and dev.read_bytes() == b""  # (no FIFO asked: nothing held)
    ok, msg = sched.hold_cpu_wake_latency(str(dev))
    assert ok and "held at 0 us" in msg
    assert struct.unpack("=i", dev.read_bytes()) == (0,)  # the kernel's format: one s32, in us
    assert _open_fds_to(dev) == 1  # the request lives while the file is open
    assert sched.hold_cpu_wake_latency(str(dev))[0] and _open_fds_to(dev) == 1  # held once per process
    sched.release_cpu_wake_latency()
    assert _open_fds_to(dev) == 0


def test_without_the_device_the_run_goes_on_and_says_why(tmp_path, monkeypatch):
    monkeypatch.delenv(sched.ALLOW_IDLE_ENV, raising=False)
    st = sched.apply_realtime(1, None, latency_path=str(tmp_path / "missing"))
    assert not st.idle_latency_held
    line = st.messages[-1]
    assert line.startswith("CPU idle states left as they are") and "No such file" in line and "\n" not in line
    if st.fifo_active:  # (the priority was taken: give it back for the tests that follow)
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def test_the_environment_can_leave_the_idle_states_alone(tmp_path, monkeypatch):
    monkeypatch.setenv(sched.ALLOW_IDLE_ENV, "allow")
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    st = sched.apply_realtime(1, None, latency_path=str(dev))
    if st.fifo_active:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    assert not st.idle_latency_held and dev.read_bytes() == b"" and _open_fds_to(dev) == 0
    assert "left as they are (MWOV_HIL_ALLOW_CPU_IDLE is set)" in st.messages[-1]


def _halts() -> int | None:
    """How many times the CPUs entered an idle state slower than polling (cpuidle's counters), or None."""
    total, seen = 0, False
    for state in Path("/sys/devices/system/cpu").glob("cpu[0-9]*/cpuidle/state[1-9]*"):
        try:
            if int((state / "latency").read_text()) > 0:
                total += int((state / "usage").read_text())
                seen = True
        except (OSError, ValueError):
            pass
    return total if seen else None


@pytest.mark.realtime  # (the real device is the whole machine's: in the one-process tier, no other run holds it)
@pytest.mark.skipif(not os.access(sched.CPU_LATENCY_DEV, os.W_OK), reason="needs write access to /dev/cpu_dma_latency")
@pytest.mark.skipif(_halts() is None, reason="no cpuidle states with an exit latency here")
def test_the_real_device_keeps_idle_cpus_out_of_their_halt_state():
    # a child process idles (sleeps) 200 times while the request is held, then while it is not: the halts the
    # kernel counts stand still in the first case and move in the second
    idle = [sys.executable, "-c", "import time\nfor _ in range(200): time.sleep(0.002)"]
    before = _halts()
    assert sched.hold_cpu_wake_latency()[0]
    subprocess.run(idle, check=True)
    held = _halts() - before
    sched.release_cpu_wake_latency()
    time.sleep(0.05)
    before = _halts()
    subprocess.run(idle, check=True)
    free = _halts() - before
    print(f"halts while held {held}, while not {free}")
    assert free > 50 and held < free / 10


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mwov_hil", "run", "--no-log", *args], capture_output=True, text=True,
                          timeout=120)


def test_a_real_time_run_says_whether_it_held_the_latency_and_lockstep_leaves_it(monkeypatch):
    monkeypatch.delenv(sched.ALLOW_IDLE_ENV, raising=False)
    p = _run("--duration", "0.3")
    assert p.returncode == 0, p.stderr[-2000:]
    said = [ln for ln in p.stderr.splitlines() if "CPU wake-up latency held" in ln or "CPU idle states left" in ln]
    assert len(said) == 1, p.stderr
    if os.access(sched.CPU_LATENCY_DEV, os.W_OK):
        assert "held at 0 us" in said[0]
    p = _run("--duration", "0.3", "--lockstep")
    assert p.returncode == 0, p.stderr[-2000:]
    assert "CPU wake-up latency" not in p.stderr and "CPU idle states" not in p.stderr  # no deadline, no hold
