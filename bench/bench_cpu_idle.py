"""Idle CPUs halting or polling, side by side: what the CPUs' wake-up latency hold (PM QoS) buys on this host.

Alternating blocks, the hold taken (`/dev/cpu_dma_latency` at 0: idle CPUs poll) and not (they may halt), each block:
  * a 1 kHz sleeper at SCHED_FIFO (where permitted) on every CPU, as the host-stall monitor sleeps: how many of its
    wake-ups came > 2 ms late (a stall of the loop's size), the worst, and the host's steal time (/proc/stat);
  * a futex ping-pong between two processes on two different CPUs (the loopback bus's wake-up, a sender on one CPU
    and a sleeping reader on the other): round trip p50 / p99.

    python bench/bench_cpu_idle.py [--rounds 3] [--seconds 8] [--pings 3000]

Needs write access to /dev/cpu_dma_latency (root, or a udev rule) for the "held" blocks.
"""

from __future__ import annotations

import argparse
import mmap
import os
import subprocess
import sys
import threading
import time

import numpy as np

from mwov_hil.bus import futex
from mwov_hil.realtime import sched


def _steal_ticks() -> int:
    with open("/proc/stat") as f:
        for line in f:
            if line.startswith("cpu "):
                return int(line.split()[8])
    return 0


def _sleeper(cpu: int, seconds: float, out: list[tuple[int, float]]) -> None:
    try:
        os.sched_setaffinity(0, {cpu})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    except (OSError, AttributeError):
        pass
    late = 0
    worst = 0.0
    clock = time.monotonic
    nxt = clock()
    end = nxt + seconds
    while nxt < end:
        nxt += 0.001
        d = nxt - clock()
        if d > 0:
            time.sleep(d)
        lat = clock() - nxt
        if lat > 0.002:
            late += 1
            worst = max(worst, lat)
        if lat > 0.001:
            nxt = clock()  # (a stall: the next deadline from now, as the stall monitor's)
    out.append((late, worst))


def sleepers(seconds: float) -> tuple[int, float, int]:
    """(late wake-ups over every CPU, the worst in s, steal ticks) of one block."""
    cpus = sorted(os.sched_getaffinity(0))
    out: list[tuple[int, float]] = []
    s0 = _steal_ticks()
    ts = [threading.Thread(target=_sleeper, args=(c, seconds, out)) for c in cpus]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    return sum(o[0] for o in out), max(o[1] for o in out), _steal_ticks() - s0


_PONG = r"""
import mmap, os, sys
from mwov_hil.bus import futex
fd = int(sys.argv[1]); cpu = int(sys.argv[2])
os.sched_setaffinity(0, {cpu})
mm = mmap.mmap(fd, 4096)
w = memoryview(mm).cast("I")
a0, a1 = futex.address(mm, 0), futex.address(mm, 64)
wt = futex.Waiter()
seen = 0
while True:
    while w[0] == seen:
        wt.wait(a0, seen, 1.0)
    seen = w[0]
    if seen == 0xFFFFFFFF:
        break
    w[16] = seen
    futex.wake(a1)
"""


def ping_pong(n: int) -> tuple[float, float]:
    """Round trips (us, p50 / p99) between this process on the first CPU and a child on the second."""
    cpus = sorted(os.sched_getaffinity(0))
    fd = os.memfd_create("bench-cpu-idle")
    os.ftruncate(fd, 4096)
    mm = mmap.mmap(fd, 4096)
    w = memoryview(mm).cast("I")
    a0, a1 = futex.address(mm, 0), futex.address(mm, 64)
    keep = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {cpus[0]})
    child = subprocess.Popen([sys.executable, "-c", _PONG, str(fd), str(cpus[-1])], pass_fds=(fd,))
    try:
        time.sleep(0.3)
        wt = futex.Waiter()
        out = np.zeros(n)
        pc = time.perf_counter
        for i in range(1, n + 1):
            t0 = pc()
            w[0] = i
            futex.wake(a0)
            while w[16] != i:
                wt.wait(a1, w[16], 1.0)
            out[i - 1] = pc() - t0
        w[0] = 0xFFFFFFFF
        futex.wake(a0)
        child.wait(5)
    finally:
        if child.poll() is None:
            child.kill()
        os.sched_setaffinity(0, keep)
        del w
        mm.close()
        os.close(fd)
    out *= 1e6
    return float(np.percentile(out, 50)), float(np.percentile(out, 99))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=8.0, help="each block's sleepers (default 8)")
    ap.add_argument("--pings", type=int, default=3000, help="each block's round trips (default 3000)")
    a = ap.parse_args()
    if not futex.AVAILABLE or len(os.sched_getaffinity(0)) < 2:
        raise SystemExit("bench_cpu_idle: needs Linux futexes and two CPUs")
    drv = "/sys/devices/system/cpu/cpuidle/current_driver"
    print(f"{len(os.sched_getaffinity(0))} CPUs; cpuidle driver "
          f"{open(drv).read().strip() if os.path.exists(drv) else '(none)'}")
    print(f"{'round':>5s} {'idle CPUs':11s} {'late > 2 ms':>11s} {'worst ms':>9s} {'steal ticks':>11s} "
          f"{'ping p50 us':>11s} {'p99 us':>8s}")
    rows: dict[str, list[tuple[int, float, int, float, float]]] = {"halt": [], "poll": []}
    for r in range(1, a.rounds + 1):
        for mode in ("halt", "poll"):
            if mode == "poll":
                held, msg = sched.hold_cpu_wake_latency()
                if not held:
                    raise SystemExit(f"bench_cpu_idle: {msg}")
            try:
                late, worst, steal = sleepers(a.seconds)
                p50, p99 = ping_pong(a.pings)
            finally:
                sched.release_cpu_wake_latency()
            rows[mode].append((late, worst, steal, p50, p99))
            label = "poll (held)" if mode == "poll" else "halt"
            print(f"{r:5d} {label:11s} {late:11d} {worst * 1e3:9.1f} {steal:11d} {p50:11.1f} {p99:8.1f}", flush=True)
    for mode, rr in rows.items():
        m = np.median(np.array(rr), axis=0)
        print(f"{'median':>5s} {mode:11s} {m[0]:11.0f} {m[1] * 1e3:9.1f} {m[2]:11.0f} {m[3]:11.1f} {m[4]:8.1f}")
    print("   uptime: " + subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())


if __name__ == "__main__":
    main()
