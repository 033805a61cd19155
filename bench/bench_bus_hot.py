"""The loopback bus's own cost per 1 kHz period, hot, this checkout against another one's in one process.

Per period, as `mwov-hil run` has it: the controller's member sends one command (`send_classic`), the emulator's
member sends the four feedback frames (`send_classic_batch`), the controller takes them (`recv_frames`), the
emulator takes the command; both members only poll (quiet: no doorbell, as in a real-time run). Each side has its
own channel, the two sides alternate period by period (which goes first alternating), so a change of machine load
hits both; wall time (perf_counter_ns) per call, median and p99 over the periods after a warm-up.

    python bench/bench_bus_hot.py --baseline OTHER_CHECKOUT [--periods 40000]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shutil
import tempfile
import time
from pathlib import Path
from types import ModuleType

import numpy as np

from mwov_hil.bus import loopback as this


def _module(checkout: str) -> ModuleType:
    """The other checkout's mwov_hil/bus/loopback.py as a module of its own (it imports only python-can)."""
    path = Path(checkout) / "mwov_hil" / "bus" / "loopback.py"
    spec = importlib.util.spec_from_file_location("loopback_baseline", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"no loopback bus at {path}")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, metavar="CHECKOUT", help="the other checkout's directory")
    ap.add_argument("--periods", type=int, default=40_000)
    a = ap.parse_args()
    base = tempfile.mkdtemp(prefix="bus-hot-")
    os.chmod(base, 0o700)
    sides = []
    for j, mod in enumerate((_module(a.baseline), this)):
        ctl = mod.LoopbackBus(f"hot{os.getpid()}-{j}", backlog=256, base_dir=base)
        emu = mod.LoopbackBus(f"hot{os.getpid()}-{j}", base_dir=base)
        for _ in range(mod.QUIET_AFTER):  # both only poll: nobody rings a doorbell (a real-time run's case)
            ctl.recv_frames(0.0)
            emu.recv_frames(0.0)
        sides.append((ctl, emu))
    names = ("command send_classic", "feedback send_classic_batch(4)", "controller recv_frames(4)",
             "emulator recv_frames(1)")
    t = np.zeros((2, len(names), a.periods), dtype=np.int64)
    clock = time.perf_counter_ns
    cmd = bytes(range(8))
    fb = [(0x201 + i, bytes(range(i, i + 8))) for i in range(4)]
    try:
        for k in range(a.periods):
            for j in ((0, 1) if k % 2 else (1, 0)):
                ctl, emu = sides[j]
                t0 = clock()
                ctl.send_classic(0x100, cmd)
                t1 = clock()
                emu.send_classic_batch(fb)
                t2 = clock()
                got = ctl.recv_frames(0.0)
                t3 = clock()
                took = emu.recv_frames(0.0)
                t4 = clock()
                if len(got) != 4 or len(took) != 1:
                    raise SystemExit(f"side {j}: {len(got)} feedback frames, {len(took)} commands")
                t[j, :, k] = (t1 - t0, t2 - t1, t3 - t2, t4 - t3)
        if [c.stats()["received"] for c, _ in sides] != [4 * a.periods] * 2:
            raise SystemExit("the two sides did not receive the same frames")
    finally:
        for ctl, emu in sides:
            ctl.shutdown()
            emu.shutdown()
        shutil.rmtree(base, ignore_errors=True)
    w = a.periods // 10
    print(f"loopback bus per 1 kHz period, hot, quiet members, {a.periods} periods alternating, wall us "
          f"(baseline {a.baseline}; load {os.getloadavg()[0]:.2f})")
    print(f"{'':34s}{'base p50':>9s}{'p50':>8s}{'ratio':>7s}{'base p99':>10s}{'p99':>8s}")
    for i, name in enumerate(names):
        o, n = t[0, i, w:] / 1e3, t[1, i, w:] / 1e3
        mo, mn = float(np.median(o)), float(np.median(n))
        print(f"  {name:32s}{mo:9.2f}{mn:8.2f}{mn / mo:7.2f}{np.percentile(o, 99):10.2f}{np.percentile(n, 99):8.2f}")
    so, sn = t[0, :, w:].sum(axis=0) / 1e3, t[1, :, w:].sum(axis=0) / 1e3
    print(f"  {'period (sum)':32s}{np.median(so):9.2f}{np.median(sn):8.2f}{np.median(sn) / np.median(so):7.2f}"
          f"{np.percentile(so, 99):10.2f}{np.percentile(sn, 99):8.2f}")


if __name__ == "__main__":
    main()
