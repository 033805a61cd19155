"""The worst store into a shared file mapping written at 1 kHz, on a disk filesystem beside a memory one.

Why: the loopback bus's ring (bus/loopback.py) is such a mapping, written every frame. On a disk filesystem the
kernel writes its dirty pages back every few seconds; the next store into a cleaned page faults into the
filesystem (ext4: a journal handle, the file's mtime) and can wait behind a journal commit while the disk is
busy. `default_base_dir` puts the channels on /dev/shm for that reason. This bench shows the difference on this
host: two writers side by side (one file on each directory), optionally while a third process writes to the
disk with fsync. A store's time includes preemption on a busy host; the `slept` columns count only the stores
during which the writer slept in the kernel (a voluntary context switch), which is the filesystem's wait.

    python bench/bench_ring_stall.py [--seconds 40] [--disk-dir /tmp] [--mem-dir /dev/shm] [--no-load]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

_WRITER = r"""
import mmap, os, resource, sys, time
path, secs = sys.argv[1], float(sys.argv[2])
fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
os.ftruncate(fd, 1 << 16)
mm = mmap.mmap(fd, 1 << 16)
lat, blocked = [], []
end = time.monotonic() + secs
i = 0
ru = resource.getrusage
while time.monotonic() < end:
    v0 = ru(resource.RUSAGE_SELF).ru_nvcsw
    t0 = time.perf_counter_ns()
    off = (i * 64) % (1 << 16)
    mm[off:off + 8] = i.to_bytes(8, "little")
    dt = time.perf_counter_ns() - t0
    lat.append(dt)
    if ru(resource.RUSAGE_SELF).ru_nvcsw != v0:  # the store slept (waited for the kernel), not preempted
        blocked.append(dt)
    i += 1
    time.sleep(0.001)
lat.sort()
n = len(lat)
print(n, lat[n // 2], lat[int(n * 0.999)], lat[-1], sum(x > 1_000_000 for x in lat), len(blocked), max(blocked or [0]))
mm.close()
os.close(fd)
os.unlink(path)
"""


def _disk_load(directory: str, stop_at: float) -> subprocess.Popen:
    """A process writing into `directory` until `stop_at` (monotonic), with a `sync` after every 64 MiB: the
    kernel's write-back of every dirty page (the mapping's too), as its flusher does every
    /proc/sys/vm/dirty_writeback_centisecs for pages older than dirty_expire_centisecs."""
    code = ("import os, sys, time\n"
            "p = os.path.join(sys.argv[1], f'load-{os.getpid()}'); block = b'\\0' * (1 << 20)\n"
            "while time.monotonic() < float(sys.argv[2]):\n"
            "    with open(p, 'wb') as f:\n"
            "        for _ in range(64):\n"
            "            f.write(block)\n"
            "    os.sync()\n"
            "    os.unlink(p)\n")
    return subprocess.Popen([sys.executable, "-c", code, directory, str(stop_at)])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--disk-dir", default=tempfile.gettempdir(), help="a directory on a disk filesystem (/tmp)")
    ap.add_argument("--mem-dir", default="/dev/shm", help="a directory on a memory filesystem (/dev/shm)")
    ap.add_argument("--no-load", action="store_true", help="no disk writer beside the two")
    a = ap.parse_args()
    for d in (a.disk_dir, a.mem_dir):
        if not os.path.isdir(d):
            print(f"bench_ring_stall: error: {d} is not a directory", file=sys.stderr)
            return 2
    load = None if a.no_load else _disk_load(a.disk_dir, time.monotonic() + a.seconds)
    procs = {}
    try:
        for label, d in (("disk", a.disk_dir), ("memory", a.mem_dir)):
            path = os.path.join(d, f"ring-stall-{os.getpid()}-{label}")
            procs[label] = (d, subprocess.Popen([sys.executable, "-c", _WRITER, path, str(a.seconds)],
                                                stdout=subprocess.PIPE, text=True))
        beside = "" if load is None else f", a process writing to {a.disk_dir} with a sync per 64 MiB beside them"
        print(f"{a.seconds:.0f} s of 1 kHz stores into a 64 KiB shared mapping, side by side{beside}; "
              f"{os.getloadavg()[0]:.2f} load")
        print(f"{'file on':<10} {'directory':<16} {'stores':>7} {'p50 us':>8} {'p99.9 us':>9} {'max ms':>8} "
              f"{'> 1 ms':>7} {'slept':>6} {'worst sleep ms':>15}")
        for label, (d, p) in procs.items():
            out, _ = p.communicate(timeout=a.seconds + 60)
            n, p50, p999, mx, over, slept, worst = (int(v) for v in out.split())
            print(f"{label:<10} {d:<16} {n:>7} {p50 / 1e3:>8.1f} {p999 / 1e3:>9.1f} {mx / 1e6:>8.2f} {over:>7} "
                  f"{slept:>6} {worst / 1e6:>15.2f}")
        print("slept: stores during which the writer went to sleep in the kernel (a voluntary context switch: a "
              "page fault waiting on the filesystem), as against being preempted by another process")
    finally:
        for _, p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
        if load is not None:
            load.terminate()
            load.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
