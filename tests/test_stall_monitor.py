"""The host-stall monitor (mwov_hil/realtime/stall.py) and the hold / fault-stop verdicts built on it.

A real monitor process is made to miss its deadlines by stopping it (SIGSTOP) for a known time: to the
monitor that is exactly a host stall (it could not run). No wall-clock bound is asserted beyond what
stopping guarantees: the monitor cannot wake while it is stopped.
"""

from __future__ import annotations

import os
import signal
import time

import pytest

from mwov_hil.realtime.stall import StallMonitor, verdict
from mwov_hil.runtime.host_stalls import classify, describe

# host stalls measured against the wall clock (tier: `pytest -m realtime`, in .ci/run)
pytestmark = pytest.mark.realtime


@pytest.fixture
def mon():
    m = StallMonitor(threshold_ms=2.0).start()
    yield m
    m.close()


def _stall(mon: StallMonitor, ms: float) -> tuple[int, int]:
    time.sleep(0.2)  # let it run (and publish its header) first
    t0 = time.time_ns()
    os.kill(mon.pid, signal.SIGSTOP)
    time.sleep(ms / 1e3)
    os.kill(mon.pid, signal.SIGCONT)
    t1 = time.time_ns()
    time.sleep(0.3)  # it wakes, records the stall, publishes its header
    return t0, t1


def test_monitor_records_a_stall_and_answers_for_a_window(mon):
    t0, t1 = _stall(mon, 60)
    got = mon.stalls_between(t0, t1)
    assert len(got) == 1, mon.stalls()
    s = got[0]
    assert s.ms >= 59.0 - 1.0  # stopped for 60 ms; its last deadline was at most 1 ms before the stop
    # it began by the stop (a deadline within a period of it) and lasted to the resume; it may begin earlier
    # where the host had just stalled one CPU on its own, a stall the stop's then joins (merge)
    assert s.start_ns <= t0 + 2_000_000 and s.end_ns >= t1 - 1_000_000
    assert mon.longest_between(t0, t1) == pytest.approx(s.ms)
    assert mon.stalls_between(t1 + 200_000_000, t1 + 300_000_000) == []  # another window: nothing
    sm = mon.summary()
    assert sm["stalls"] >= 1 and sm["wakeups"] > 100 and sm["longest_ms"] >= 58.0
    if os.geteuid() == 0:
        assert sm["fifo"]  # SCHED_FIFO where permitted


def test_monitor_watches_each_cpu_on_a_thread_pinned_to_it(mon):
    """A hypervisor takes one virtual CPU at a time: one watcher per CPU, each on its own CPU."""
    from mwov_hil.realtime.stall import monitored_cpus

    cpus = monitored_cpus()
    time.sleep(0.3)
    assert mon.summary()["cpus"] == len(cpus)
    pinned = {}
    for tid in os.listdir(f"/proc/{mon.pid}/task"):
        with open(f"/proc/{mon.pid}/task/{tid}/comm") as f:
            name = f.read().strip()
        with open(f"/proc/{mon.pid}/task/{tid}/status") as f:
            allowed = next(line.split(":", 1)[1].strip() for line in f if line.startswith("Cpus_allowed_list"))
        if name.startswith("stall-cpu"):  # (not a library's idle helper thread)
            pinned[name] = allowed
    assert pinned == {f"stall-cpu{c}": str(c) for c in cpus}, pinned


def test_stalls_of_several_cpus_merge_into_one_list():
    from mwov_hil.realtime.stall import Stall, merge

    got = merge([Stall(100, 50), Stall(10, 20), Stall(120, 10), Stall(140, 40), Stall(300, 5), Stall(25, 1)])
    assert got == [Stall(10, 20), Stall(100, 80), Stall(300, 5)]


def test_hold_and_fault_stop_verdicts_host_versus_ours(mon):
    t0, t1 = _stall(mon, 40)
    later = t1 + 250_000_000
    marks = [("hold", t1, "holding zero torque at t = 1.000 s: stale feedback from wheel(s) 1,2,3,4"),
             ("hold", later, "holding zero torque at t = 1.250 s: stale feedback from wheel(s) 1"),
             ("fault_stop", t1, "fault stop at t = 1.000 s: driver 1 reports command timeout in its feedback")]
    rep = classify(mon, marks, dt_s=1e-3, stale_periods=3, cmd_timeout_ms=20.0, max_hold_s=0.5)
    assert (rep["holds"], rep["holds_host"], rep["fault_stops"], rep["fault_stops_host"]) == (2, 1, 1, 1)
    assert [e["verdict"] for e in rep["events"]] == ["host", "ours", "host"]
    assert rep["events"][0]["stall_ms"] >= 38.0 and rep["events"][1]["stall_ms"] == 0.0
    line = describe(rep)
    assert "holds 2: 1 during a host stall, 1 ours" in line and "fault stops 1: 1 during a host stall, 0 ours" in line
    # a stall shorter than what trips the watchdog does not explain a watchdog fault stop
    assert verdict(mon, t1, window_ms=30.0, trip_ms=100.0)[0] == "ours"


def test_no_monitor_says_so():
    rep = classify(None, [("hold", time.time_ns(), "holding")], 1e-3, 3, None, 0.5)
    assert rep["events"][0]["verdict"] == "unknown"
    assert describe(rep).startswith("host stalls: not monitored")


def test_monitor_ends_with_its_parent(tmp_path):
    import subprocess
    import sys

    code = ("import sys, time; from mwov_hil.realtime.stall import StallMonitor; m = StallMonitor().start(); "
            "print(m.pid, flush=True); time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    pid = int(p.stdout.readline())
    p.kill()
    p.wait()
    p.stdout.close()
    def alive() -> bool:
        try:
            with open(f"/proc/{pid}/stat") as f:
                return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has exited
        except OSError:
            return False

    for _ in range(200):  # it looks at its parent every 100 wake-ups (~0.1 s)
        if not alive():
            break
        time.sleep(0.05)
    else:
        os.kill(pid, signal.SIGKILL)
        pytest.fail("the monitor outlived its parent")


def test_a_real_run_logs_each_hold_with_its_wall_time_and_verdict(tmp_path):
    """A pulled-cable silence makes the controller hold; the summary counts the holds both ways and the
    MCAP log has, for every hold, the hold event (kind, wall time) and a host-stall check event."""
    import json
    import subprocess
    import sys

    from mwov_hil.log.reader import load_run

    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "mwov_hil",
            "run",
            "--duration",
            "3",
            "--json",
            "-q",
            "--log-dir",
            str(tmp_path),
            "--cmd-timeout-ms",
            "200",
            "--fault",
            "silence_at_s=1",
            "--fault",
            "silence_ms=100",
        ],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=tmp_path,
    )
    # The drivers ride out a 100 ms silence under a 200 ms command watchdog, and ~100 holds in 3,000 cycles are
    # over the run's 1 % hold budget (1, with that verdict as the reason); a loaded machine may still make it a
    # fault stop (3, then checked like the holds). Either way the holds must be logged as below.
    over_budget = p.returncode == 1 and "% a run may hold" in p.stderr
    assert p.returncode in (0, 3) or over_budget, p.stderr[-2000:]
    s = json.loads(p.stdout)
    hs = s["counters"]["host_stalls"]
    assert hs["monitor"] is not None and hs["monitor"]["wakeups"] > 100
    assert hs["holds"] == s["counters"]["hold_events"] >= 1
    assert hs["fault_stops"] == (1 if s["stopped_by"] == "fault" else 0)
    assert 0 <= hs["holds_host"] <= hs["holds"] and 0 <= hs["fault_stops_host"] <= hs["fault_stops"]
    run = load_run(next(tmp_path.glob("*.mcap")))
    marked = [e for e in run.events if e.fields.get("kind") in ("hold", "fault_stop")]
    checks = [e for e in run.events if e.fields.get("kind") == "stall_check"]
    assert len(marked) == len(checks) == hs["holds"] + hs["fault_stops"]
    assert sorted(e.fields["wall_ns"] for e in marked) == sorted(e.fields["event_wall_ns"] for e in checks)
    assert all(e.fields["verdict"] in ("host", "ours") for e in checks)
