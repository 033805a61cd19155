"""The host-stall monitor's own cost: CPU of its process (cores) and its start-up (launch to ready), side by side.

Each variant starts a real monitor (realtime/stall.py, SCHED_FIFO where permitted, one watcher per CPU) from a
small driver process run by its interpreter; the monitor's CPU is read from /proc/<pid>/task/*/schedstat over
`--seconds` from 1 s after it said ready (steady state), and at ready (its start-up: start CPU s). The variants
take turns (A B A B ...), so a change of machine load hits each alike; medians over the rounds. Variants: this
checkout's monitor and, with --baseline-python (repeatable), other checkouts' (e.g. the one before a change),
each run by its own interpreter from its own checkout's directory.

Run: python bench/bench_stall_monitor.py [--rounds 5] [--seconds 10] [--baseline-python OTHER/.venv/bin/python ...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

DRIVER = (
    "import json, sys, time; from mwov_hil.realtime.stall import StallMonitor; t = time.perf_counter(); "
    "m = StallMonitor().start(); print(json.dumps({'pid': m.pid, 'start_s': time.perf_counter() - t}), flush=True); "
    "sys.stdin.read(); print(json.dumps(m.summary()), flush=True); m.close()"
)


def _cpu_s(pid: int) -> float:
    """CPU seconds of every thread of `pid` so far (the scheduler's ns run time: /proc/<pid>/stat counts ticks
    of 10 ms, too coarse for a process using a few % of a core)."""
    total = 0
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            total += int(Path(f"/proc/{pid}/task/{tid}/schedstat").read_text().split()[0])
        except (OSError, IndexError, ValueError):
            pass  # (a thread that ended meanwhile)
    return total / 1e9


def one(py: str, env: dict[str, str], seconds: float, cwd: str | None) -> dict:
    p = subprocess.Popen([py, "-c", DRIVER], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
                         cwd=cwd)
    try:
        assert p.stdout is not None and p.stdin is not None
        info = json.loads(p.stdout.readline())
        start_cpu = _cpu_s(info["pid"])  # (its start-up: the interpreter and its imports)
        time.sleep(1.0)
        c0, t0 = _cpu_s(info["pid"]), time.monotonic()
        time.sleep(seconds)
        c1, t1 = _cpu_s(info["pid"]), time.monotonic()
        p.stdin.close()
        summary = json.loads(p.stdout.readline())
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return {"cores": (c1 - c0) / (t1 - t0), "start_s": info["start_s"], "start_cpu_s": start_cpu,
            "stalls": summary["stalls"], "fifo": summary["fifo"], "cpus": summary["cpus"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--baseline-python", action="append", default=[], metavar="PY")
    a = ap.parse_args()
    here = dict(os.environ)
    variants: list[tuple[str, str, dict[str, str], str | None]] = [("this checkout", sys.executable, here, None)]
    for py in a.baseline_python:
        q = Path(py).absolute()
        variants.append((f"{q.parents[2].name}/{q.parents[1].name}", py, here, str(q.parents[2])))
    res: dict[str, list[dict]] = {v[0]: [] for v in variants}
    load0 = os.getloadavg()
    for _ in range(a.rounds):
        for name, py, env, cwd in variants:
            res[name].append(one(py, env, a.seconds, cwd))
    load1 = os.getloadavg()
    r0 = res[variants[0][0]]
    print(f"host-stall monitor, {a.rounds} x {a.seconds:g} s per variant in turns; {r0[0]['cpus']} CPUs, "
          f"SCHED_FIFO {r0[0]['fifo']}; load average {load0[0]:.2f} -> {load1[0]:.2f}")
    print(f"{'variant':24s} {'cores p50':>10s} {'min':>7s} {'max':>7s} {'start s p50':>12s} {'max':>6s} "
          f"{'start CPU s':>12s} {'stalls/s':>9s}")
    for name, rs in res.items():
        c = np.array([x["cores"] for x in rs])
        s = np.array([x["start_s"] for x in rs])
        st = np.median([x["stalls"] for x in rs]) / (a.seconds + 1.0)
        sc = np.median([x["start_cpu_s"] for x in rs])
        print(f"{name:24s} {np.median(c):10.4f} {c.min():7.4f} {c.max():7.4f} {np.median(s):12.3f} {s.max():6.3f} "
              f"{sc:12.3f} {st:9.1f}")


if __name__ == "__main__":
    main()
