"""Host-stall monitor: a tiny independent process that sleeps 1 ms at a time on each CPU and records its lateness.

Why: these VMs sometimes freeze for 20-44 ms (bench/soak.py) and then nothing runs; a hold or a fault
stop in such a window is the host's, not ours. The monitor tells the two apart: when it wakes more
than `threshold_ms` after its deadline, the interval [deadline, wake-up] is recorded as a stall.

One thread per CPU (up to MAX_CPUS of the CPUs this process may run on), each pinned to its CPU: a
hypervisor also takes one virtual CPU away at a time (steal time), and a single monitor thread on the
other CPU sees nothing of it while the controller or the emulator, on the stolen one, cannot run. On a
shared 2-vCPU VM here each vCPU missed a 1 ms deadline by more than 1 ms about 15 times a second, one at a
time, and 86 % of a run's holds had a stall of 2 ms or more on one CPU in the 6 ms before them (7 % by
chance); a one-thread monitor had called a third of those holds ours. The stalls of all CPUs are merged
into one list (overlapping intervals joined): "the host stalled" means at least one CPU could not run.

Priority: it asks for SCHED_FIFO (priority 90, above the controller's usual `--rt 50`). At FIFO
priority only a frozen host (or the kernel with preemption off) can make it late, so its stalls are
stalls of the whole host. Where FIFO is not permitted it runs at normal priority and says so
(`fifo=False`): its lateness then also includes CPU contention on this machine.

The record is a small anonymous shared memory file (a memfd with every page allocated, mwov_hil/fs.py:
no name in /dev/shm, so nothing is left behind whoever dies): a header and, per monitored CPU, a section
(its counters and a ring of its last 4096 stalls, each (wall-clock start ns, duration ns)). `StallMonitor.start()` runs
`python -m mwov_hil.realtime.stall --fd FD` (the memory inherited) and `stalls_between(t0_ns, t1_ns)`
answers "did the host stall between wall times t0 and t1, for how long". The monitor exits when its
parent does.

Cost: one wake-up per ms per CPU: 0.042 cores for two CPUs here at SCHED_FIFO (bench/bench_stall_monitor.py;
0.050 with one of the watchers on the process's main thread, 0.035 for the one thread it had before). Nearly
all of it is the kernel's wake-up on this VM, not Python: the same loop compiled (numba, libc's
clock_nanosleep) cost 0.039 side by side, and its import and load at each start 0.5 s of CPU more.
"""

from __future__ import annotations

import mmap
import os
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

from mwov_hil.fs import attach_shared_memory, shared_memory

MAGIC = 0x4C4C415453564F4D  # "MOVSTALL"
HEADER = struct.Struct("<QQQQQQQQ")  # magic, CPUs monitored, -, -, started_ns, beat_ns, fifo, threshold_ns
SECTION = struct.Struct("<QQQQ")  # per CPU: wakeups, stalls, max_late_ns, CPU number
RECORD = struct.Struct("<qq")  # wall start ns, duration ns
SLOTS = 4096
SECTION_SIZE = SECTION.size + SLOTS * RECORD.size
MAX_CPUS = 8  # (a bigger machine is rarely a VM whose CPUs are taken away one at a time; 8 threads at most)
FIFO_PRIORITY = 90


def monitored_cpus() -> list[int]:
    """The CPUs a monitor started from here watches: the first MAX_CPUS this process may run on."""
    try:
        return sorted(os.sched_getaffinity(0))[:MAX_CPUS]
    except (AttributeError, OSError):
        return [0]


def record_size(n_cpus: int) -> int:
    return HEADER.size + max(1, n_cpus) * SECTION_SIZE


@dataclass(frozen=True)
class Stall:
    start_ns: int  # wall clock (time.time_ns) of the deadline the monitor missed
    duration_ns: int  # how late it woke

    @property
    def end_ns(self) -> int:
        return self.start_ns + self.duration_ns

    @property
    def ms(self) -> float:
        return self.duration_ns / 1e6


def _header(mm: mmap.mmap) -> tuple[int, ...]:
    return HEADER.unpack_from(mm, 0)


def _name_thread(name: str) -> None:
    """The calling thread's name as `ps -L` and /proc show it (Linux prctl PR_SET_NAME; nothing elsewhere)."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(15, name.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):
        pass


def monitor(fd: int, threshold_ms: float = 2.0, period_s: float = 0.001, fifo: bool = True) -> int:
    """The monitor's loop (in its own process). Returns when the parent dies or on SIGTERM.

    One watcher thread per CPU; the main thread only waits for them (and takes SIGTERM, which the watchers
    block): a watcher on the main thread cost ~20 % more CPU (bench/bench_stall_monitor.py)."""
    import signal

    from mwov_hil.realtime.sched import set_timer_slack

    stop = [False]  # SIGTERM, or the parent died: every watcher ends at its next wake-up
    signal.signal(signal.SIGTERM, lambda *a: stop.__setitem__(0, True))
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the run decides when we stop
    set_timer_slack(1)  # (the watcher threads inherit it)
    fifo_on = False
    if fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
            fifo_on = True
        except (PermissionError, OSError, AttributeError):
            pass
    mm = attach_shared_memory(fd, "the host-stall record")
    os.close(fd)
    thr = int(threshold_ms * 1e6)
    period = int(period_s * 1e9)
    parent = os.getppid()
    n = max(1, min(_header(mm)[1], (len(mm) - HEADER.size) // SECTION_SIZE))
    cpus = (monitored_cpus() + [-1] * n)[:n]  # (the parent sized the record for its CPUs; -1: not pinned)
    wall = time.time_ns
    HEADER.pack_into(mm, 0, MAGIC, n, 0, 0, wall(), wall(), int(fifo_on), thr)

    def watch(i: int) -> None:
        cpu = cpus[i]
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})  # (the main thread takes it)
        _name_thread(f"stall-cpu{cpu}" if cpu >= 0 else "stall")
        if cpu >= 0:
            try:
                os.sched_setaffinity(0, {cpu})  # (Linux: the calling thread only)
            except OSError:
                pass
        base = HEADER.size + i * SECTION_SIZE
        mono, sleep = time.monotonic_ns, time.sleep
        wakeups = stalls = max_late = 0
        SECTION.pack_into(mm, base, 0, 0, 0, cpu & 0xFFFFFFFF)
        deadline = mono() + period
        while not stop[0]:
            left = deadline - mono()
            if left > 0:
                sleep(left / 1e9)
            now = mono()
            late = now - deadline
            wakeups += 1
            if late > max_late:
                max_late = late
            if late > thr:
                RECORD.pack_into(mm, base + SECTION.size + (stalls % SLOTS) * RECORD.size, wall() - late, late)
                stalls += 1
            deadline = now + period if late > period else deadline + period  # after a stall: no burst
            if wakeups % 100 == 0:
                SECTION.pack_into(mm, base, wakeups, stalls, max_late, cpu & 0xFFFFFFFF)
                if i == 0:
                    h = _header(mm)
                    HEADER.pack_into(mm, 0, MAGIC, n, 0, 0, h[4], wall(), int(fifo_on), thr)
                    if os.getppid() != parent:
                        stop[0] = True
        SECTION.pack_into(mm, base, wakeups, stalls, max_late, cpu & 0xFFFFFFFF)

    threads = [threading.Thread(target=watch, args=(i,), name=f"stall-cpu{cpus[i]}", daemon=True)
               for i in range(n)]
    for t in threads:
        t.start()  # (each inherits SCHED_FIFO from this thread)
    _name_thread("stall-monitor")
    if fifo_on:
        try:  # this thread only waits: below the watchers and every real-time thread of the run
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
    print(f"stall-monitor: ready ({'SCHED_FIFO %d' % FIFO_PRIORITY if fifo_on else 'normal priority'}, "
          f"{n} CPU{'s' if n > 1 else ''})", flush=True)
    while any(t.is_alive() for t in threads):
        for t in threads:
            t.join(0.2)  # (SIGTERM's handler runs in this thread, between these waits)
    h = _header(mm)
    HEADER.pack_into(mm, 0, MAGIC, n, 0, 0, h[4], wall(), int(fifo_on), thr)
    mm.close()
    return 0


def merge(stalls: list[Stall]) -> list[Stall]:
    """The stalls of several CPUs as one list in time order, overlapping intervals joined."""
    out: list[Stall] = []
    for st in sorted(stalls, key=lambda x: x.start_ns):
        if out and st.start_ns <= out[-1].end_ns:
            last = out[-1]
            if st.end_ns > last.end_ns:
                out[-1] = Stall(last.start_ns, st.end_ns - last.start_ns)
        else:
            out.append(st)
    return out


class StallMonitor:
    """The run's side: start the monitor process, ask it about wall-time windows, stop it.

    Raises OSError / RuntimeError / SharedMemoryError from `start()` if the process or its memory cannot be created."""

    def __init__(self, threshold_ms: float = 2.0, fifo: bool = True) -> None:
        self.threshold_ms = float(threshold_ms)
        self.fifo_requested = fifo
        self.proc: subprocess.Popen[str] | None = None
        self._mm: mmap.mmap | None = None
        self.pid: int | None = None

    def start(self, timeout_s: float = 10.0) -> "StallMonitor":
        n = len(monitored_cpus())
        fd, self._mm = shared_memory(record_size(n), "mwov-stall", "the host-stall record")
        HEADER.pack_into(self._mm, 0, 0, n, 0, 0, 0, 0, 0, 0)  # (how many sections the monitor may fill)
        argv = [
            sys.executable,
            "-m",
            "mwov_hil.realtime.stall",
            "--fd",
            str(fd),
            "--threshold-ms",
            str(self.threshold_ms),
        ]
        if not self.fifo_requested:
            argv.append("--no-fifo")
        try:
            self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
                                         start_new_session=True, pass_fds=(fd,))
        finally:
            os.close(fd)  # the child has its own copy; the map stays valid
        self.pid = self.proc.pid
        assert self.proc.stdout is not None
        import select

        r, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        line = self.proc.stdout.readline() if r else ""
        if "ready" not in line:
            self.stop()
            raise RuntimeError(f"stall monitor did not start: {line.strip() or 'no answer'}")
        return self

    # -- queries ------------------------------------------------------------------------------
    def _read(self) -> tuple[tuple[int, ...], list[Stall]]:
        """(header, per-CPU totals (wakeups, stalls, max_late_ns) summed, the stalls of every CPU merged)."""
        mm = self._mm
        if mm is None:
            return (0,) * 8, []
        h = _header(mm)
        n = max(1, min(h[1], (len(mm) - HEADER.size) // SECTION_SIZE))
        wakeups = count = max_late = 0
        raw: list[Stall] = []
        for i in range(n):
            base = HEADER.size + i * SECTION_SIZE
            w, k, ml, _ = SECTION.unpack_from(mm, base)
            wakeups, count, max_late = wakeups + w, count + k, max(max_late, ml)
            raw += [Stall(*RECORD.unpack_from(mm, base + SECTION.size + (j % SLOTS) * RECORD.size))
                    for j in range(max(0, k - SLOTS), k)]
        return (h[0], wakeups, count, max_late, h[4], h[5], h[6], h[7], n), merge(raw)

    @property
    def fifo(self) -> bool:
        return bool(self._read()[0][6])

    def stalls(self) -> list[Stall]:
        return self._read()[1]

    def stalls_between(self, t0_ns: int, t1_ns: int) -> list[Stall]:
        """Stalls that overlap the wall-time window [t0_ns, t1_ns]."""
        return [s for s in self._read()[1] if s.start_ns <= t1_ns and s.end_ns >= t0_ns]

    def longest_between(self, t0_ns: int, t1_ns: int) -> float:
        """The longest stall (ms) overlapping [t0_ns, t1_ns]; 0.0 if none."""
        return max((s.ms for s in self.stalls_between(t0_ns, t1_ns)), default=0.0)

    def summary(self) -> dict[str, object]:
        h, st = self._read()
        return {"wakeups": h[1], "stalls": len(st), "max_late_ms": h[3] / 1e6, "fifo": bool(h[6]),
                "threshold_ms": self.threshold_ms, "longest_ms": max((s.ms for s in st), default=0.0),
                "stalled_ms_total": sum(s.ms for s in st), "cpus": h[8] if len(h) > 8 else 1,
                "cpu_stalls": h[2]}

    def stop(self) -> None:
        p = self.proc
        if p is not None and p.poll() is None:
            p.terminate()
            try:
                p.wait(3)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if p is not None and p.stdout is not None:
            p.stdout.close()

    def close(self) -> None:
        """Stop the process and unmap the record (queries return nothing afterwards)."""
        self.stop()
        if self._mm is not None:
            self._mm.close()
            self._mm = None

    def __enter__(self) -> "StallMonitor":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def verdict(mon: StallMonitor | None, wall_ns: int, window_ms: float, trip_ms: float) -> tuple[str, float]:
    """("host", stall ms) if a stall of at least `trip_ms` minus one period overlapped the `window_ms`
    before `wall_ns` (the host froze for about as long as it took to trip); else ("ours", longest)."""
    if mon is None:
        return "unknown", 0.0
    longest = mon.longest_between(int(wall_ns - window_ms * 1e6), int(wall_ns))
    return ("host" if longest >= max(trip_ms - 1.0, mon.threshold_ms) else "ours"), longest


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m mwov_hil.realtime.stall", description=__doc__.splitlines()[0])
    p.add_argument("--fd", type=int, required=True, help="the shared record, inherited from the parent")
    p.add_argument("--threshold-ms", type=float, default=2.0)
    p.add_argument("--no-fifo", action="store_true")
    a = p.parse_args(argv)
    return monitor(a.fd, a.threshold_ms, fifo=not a.no_fifo)


if __name__ == "__main__":
    sys.exit(main())
