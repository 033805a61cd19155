"""Hot CPU per 1 kHz cycle of the two helper processes' own work: the log writer thread and the plant emulator.

- writer: the log writer thread's work for one cycle of the realistic mix (5 CAN frames, a cycle record, a
  command, a feedback record, truth at 100 Hz, the poses derived from the cycle): RunLogger's handlers, the
  RunFile encoders and chunk writes, the bus-load meter, a chunk flush every 50 cycles, run synchronously
  in this thread (thread CPU time; no thread hand-off, no ring).
- writer drain: the log writer process's own work for the same mix, hot, in one thread: the ring filled by the
  controller's put side, drained a drain interval at a time and written, a chunk closed at the first drain after
  50 ms, as that checkout's process does (thread CPU;
  each side runs its own drain: the one-thread inline one, or the older drain into the queue plus the writer
  thread's loop body).
- writer process: the whole log writer process (`python -m mwov_hil.log.process_writer`, every thread) at 1 kHz
  in real time: this process paces a 1 kHz loop and puts the same mix into the shared-memory ring
  (ProcessRunLogger, as the controller does); the figure is the writer process's CPU (utime + stime from /proc)
  over the run divided by its cycles, i.e. cores x 1000. This is the "log writer" column of bench_bus.py
  without the controller and the emulator.
- emulator: one real-time period of the plant emulator in process on a loopback bus: the drain of the
  host's torque command, the watchdog tick, the plant step and the four feedback frames sent (thread CPU), as the
  real-time loop runs it (`PlantEmulator._period` where the checkout has it).

Run: python bench/bench_aux_hot.py [--cycles 5000] [--rounds 3] [--seconds 10]
         [--baseline-python OTHER/.venv/bin/python]
     (with --baseline-python: O N alternating, each side in its own process from its own checkout's directory,
     so that it runs its own code; one table of medians per round)
     python bench/bench_aux_hot.py --emulator-ab [--cycles 5000] [--rounds 5]
     (the emulator period stage by stage, the Python period and the compiled one (devices/native_compiled.py) of
     this checkout in one process, blocks alternating: the comparison that holds under load)
"""

from __future__ import annotations

import argparse
import json
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any


def _put_cycle(log: Any, k: int, now: int, v: Any, pack: Any) -> None:
    """One cycle of the realistic mix into a logger (RunLogger or the ring's ProcessRunLogger): 5 CAN frames, the
    cycle, command and feedback records, truth every 10th cycle."""
    log.can(now, 0x100, pack(1, 2, 3, 4), True, None, 0, 8, "run-x")
    for i in range(4):
        log.can(now, 0x201 + i, pack(k & 0x7FFF, i, 0, 0), False, now, 0, 8, "run-x")
    log.cycle(now, v)
    log.wheel_command(now, v[28:32], k)
    log.wheel_feedback(now, v[8:12], v[12:16], (k, k, k, k), (1, 1, 1, 1), (0, 0, 0, 0))
    if k % 10 == 0:
        log.truth(now, v[1], v[2], v[3], v[4])


def writer_us(cycles: int) -> float:
    """Median over 3 blocks of the writer thread's CPU per cycle (us)."""
    from mwov_hil.log.synthetic import cycle_values
    from mwov_hil.log.writer import RunLogger, start_run_file

    with tempfile.TemporaryDirectory(prefix="aux-hot-") as d:
        rf = start_run_file(Path(d), "bench", "nnasmc", mode="hil", config={}, attachments={}, has_nn=True,
                            start_ns=time.time_ns())
        start = threading.Thread.start
        threading.Thread.start = lambda self: None  # type: ignore[method-assign]  # the writer loop runs here
        try:
            log = RunLogger(rf, max_queue=1 << 22, idle_s=1.0)
        finally:
            threading.Thread.start = start  # type: ignore[method-assign]
        pack = struct.Struct("<4h").pack
        q = log._q
        out = []
        for block in range(4):
            t0 = time.time_ns()
            for k in range(block * cycles, (block + 1) * cycles):  # the ring's records, as the drain queues them
                now = t0 + k * 1_000_000
                v = cycle_values(k)
                _put_cycle(log, k, now, v, pack)
            c0 = time.thread_time()
            n = 0
            while q:
                item = q.popleft()
                item[0](*item[1:])
                n += 1
                if n % 400 == 0:  # ~50 cycles: the 50 ms flush
                    rf.flush()
            rf.flush()
            if block:  # (the first block warms up)
                out.append((time.thread_time() - c0) / cycles * 1e6)
        rf.finish()
        import atexit

        atexit.unregister(log._atexit)
    return statistics.median(out)


def writer_drain_us(cycles: int) -> float:
    """Median over 3 blocks of the log writer process's work per cycle, hot, in this thread (us): the ring filled
    with `cycles` cycles of the mix by the controller's put side, then drained one drain interval at a time (its
    DRAIN_S: 20 or 50 ms at 1 kHz) and written, the chunk closed at the first drain after 50 ms. A checkout whose
    RunLogger has `handlers` runs its one-thread drain (process_writer.drain into an inline RunLogger); an older
    one its drain into the queue, then the writer thread's loop body, here."""
    from mwov_hil.log import process_writer
    from mwov_hil.log.process_logger import SLOT_SIZE, ProcessRunLogger
    from mwov_hil.log.ring import Ring
    from mwov_hil.log.synthetic import cycle_values
    from mwov_hil.log.writer import RunLogger, start_run_file

    inline = hasattr(RunLogger, "handlers")
    drain_s = float(getattr(process_writer, "DRAIN_S", 0.02))  # this checkout's drain interval
    per_drain = round(drain_s * 1000 * 8.1)  # the records of one drain interval (8 a cycle, truth every 10th)
    with tempfile.TemporaryDirectory(prefix="aux-drain-") as d:
        rf = start_run_file(Path(d), "bench", "nnasmc", mode="hil", config={}, attachments={}, has_nn=True,
                            start_ns=time.time_ns())
        if inline:
            log = RunLogger(rf, inline=True)  # type: ignore[call-arg]
        else:
            start = threading.Thread.start
            threading.Thread.start = lambda self: None  # type: ignore[method-assign]  # its loop runs here
            try:
                log = RunLogger(rf, max_queue=1 << 22, idle_s=1.0)
            finally:
                threading.Thread.start = start  # type: ignore[method-assign]
        ring = Ring.create(slot_size=SLOT_SIZE, slots=1 << 15)
        put = ProcessRunLogger(None, ring, Path(d))  # type: ignore[arg-type]  # (the put side only)
        pack = struct.Struct("<4h").pack
        q = log._q
        out = []
        vals = [cycle_values(k) for k in range(1000)]
        for block in range(4):
            t0 = time.time_ns()
            for k in range(block * cycles, (block + 1) * cycles):
                now = t0 + k * 1_000_000
                v = vals[k % 1000]
                _put_cycle(put, k, now, v, pack)
            assert ring.dropped == 0, "the ring is too small for --cycles"
            c0 = time.thread_time()
            clock = since = 0.0
            while ring.backlog:
                process_writer.drain(ring, log, per_drain)
                clock += drain_s
                due = clock - since >= 0.05 - 1e-9  # the chunk closes at the first drain after its 50 ms
                if due:
                    since = clock
                if inline:
                    if due:
                        log._next_flush = 0.0
                    log.pump()
                else:
                    while q:
                        item = q.popleft()
                        item[0](*item[1:])
                    if due:
                        rf.flush()
            rf.flush()
            if block:  # (the first block warms up)
                out.append((time.thread_time() - c0) / cycles * 1e6)
        if inline:
            log.close()
        else:
            rf.finish()
            import atexit

            atexit.unregister(log._atexit)
        ring.close()
    return statistics.median(out)


def _proc_cpu_s(pid: int) -> float:
    import os

    v = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(v[11]) + int(v[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def writer_process_us(seconds: float) -> float:
    """The log writer process's CPU per cycle (us, all its threads) while a 1 kHz loop here feeds its ring."""
    from mwov_hil.log.process_logger import open_process_run_log
    from mwov_hil.log.synthetic import cycle_values

    pack = struct.Struct("<4h").pack
    with tempfile.TemporaryDirectory(prefix="aux-proc-") as d:
        log = open_process_run_log(Path(d), "bench", "nnasmc-robust", mode="hil", config={}, attachments={})
        try:
            n = int(seconds * 1000)
            vals = [cycle_values(k) for k in range(1000)]
            time.sleep(0.3)
            c0 = _proc_cpu_s(log.proc.pid)
            t0 = time.perf_counter()
            for k in range(n):
                d_s = t0 + k * 1e-3 - time.perf_counter()
                if d_s > 0:
                    time.sleep(d_s)
                now = time.time_ns()
                v = vals[k % 1000]
                _put_cycle(log, k, now, v, pack)
            time.sleep(0.1)  # (its last drain of the run)
            used = _proc_cpu_s(log.proc.pid) - c0
            wall = time.perf_counter() - t0
        finally:
            s = log.close()
        if s.dropped or s.error:
            raise SystemExit(f"writer process: {s.dropped} dropped, error {s.error}")
        return used / wall * 1e6 / 1000


def emulator_us(cycles: int) -> float:
    """Mean thread CPU of one emulator period after a warm-up fifth (us)."""
    import can

    from mwov_hil.bus.loopback import LoopbackBus
    from mwov_hil.protocol import (
        HOST_COMMAND_ID,
        WHEEL_TORQUE_CMD_ID,
        Command,
        HostCommand,
        RollingCounter,
        TorqueCommand,
        encode_host_command,
        encode_torque_command,
    )
    from mwov_hil.scenarios import load_scenario
    from plant_emulator.emulator import EmulatorConfig, PlantEmulator

    base = tempfile.mkdtemp(prefix="aux-")
    ch = "e" + uuid.uuid4().hex[:6]
    host, dev = LoopbackBus(channel=ch, base_dir=base), LoopbackBus(channel=ch, base_dir=base)
    try:
        emu = PlantEmulator(dev, load_scenario("case2"), EmulatorConfig())
        host.send(can.Message(arbitration_id=HOST_COMMAND_ID, is_extended_id=False,
                              data=encode_host_command(HostCommand(Command.ENABLE, 0xF, 0))))
        emu.drain(time.perf_counter())
        host.recv_batch(0.0)
        c = RollingCounter()
        clock = time.thread_time_ns
        per = []
        period = getattr(emu, "_period", None)  # the real-time loop's period (a checkout that has it)
        for k in range(cycles):
            host.send(can.Message(arbitration_id=WHEEL_TORQUE_CMD_ID, is_extended_id=False,
                                  data=encode_torque_command(TorqueCommand((0.1, 0.2, -0.1, 0.05), c.next()))))
            now = time.perf_counter()
            emu._now = now
            t0 = clock()
            if period is not None:
                period(k, now)
            else:
                emu.drain(now)
                emu.devices.tick(now, k)
                emu.advance(1)
                emu.send_feedback(None)
            per.append((clock() - t0) / 1e3)
            host.recv_batch(0.0)
        assert emu.devices.rx_rejected == 0 and emu.steps == cycles
        return statistics.fmean(per[cycles // 5:])
    finally:
        host.shutdown()
        dev.shutdown()
        import shutil

        shutil.rmtree(base, ignore_errors=True)


class _EmuRig:
    """One emulator (the Python period or the compiled one) on its own loopback channel, its drivers enabled, and
    a host member that sends its torque commands and reads its answers."""

    STAGES = ("drain", "tick", "advance", "feedback")

    def __init__(self, compiled: bool) -> None:
        import can

        from mwov_hil.bus.loopback import LoopbackBus
        from mwov_hil.protocol import HOST_COMMAND_ID, Command, HostCommand, RollingCounter, encode_host_command
        from mwov_hil.scenarios import load_scenario
        from plant_emulator.emulator import EmulatorConfig, PlantEmulator

        self.base = tempfile.mkdtemp(prefix="aux-")
        ch = "e" + uuid.uuid4().hex[:6]
        self.host, self.dev = LoopbackBus(channel=ch, base_dir=self.base), LoopbackBus(channel=ch, base_dir=self.base)
        self.emu = PlantEmulator(self.dev, load_scenario("case2"), EmulatorConfig(compiled_period=compiled))
        if self.emu._compiled is not compiled:
            raise SystemExit("the compiled period is not available here (numba?)")
        self.host.send(can.Message(arbitration_id=HOST_COMMAND_ID, is_extended_id=False,
                                   data=encode_host_command(HostCommand(Command.ENABLE, 0xF, 0))))
        self.emu.drain(time.perf_counter())
        self.host.recv_batch(0.0)
        self.counter = RollingCounter()
        self.k = 0

    def _command(self) -> float:
        """Send the host's next torque command, as the controller would, and return the emulator's `now` for it."""
        from mwov_hil.protocol import WHEEL_TORQUE_CMD_ID, TorqueCommand, encode_torque_command

        self.host.send_classic(WHEEL_TORQUE_CMD_ID,
                               encode_torque_command(TorqueCommand((0.1, 0.2, -0.1, 0.05), self.counter.next())))
        now = time.perf_counter()
        self.emu._now = now
        return now

    def block(self, cycles: int) -> dict[str, float]:
        """Mean thread CPU (us) of each stage of `cycles` periods."""
        emu, clock = self.emu, time.thread_time_ns
        sums = [0, 0, 0, 0]
        for _ in range(cycles):
            now = self._command()
            t0 = clock()
            emu.drain(now)
            t1 = clock()
            emu.devices.tick(now, self.k)
            t2 = clock()
            emu.advance(1)
            t3 = clock()
            emu.send_feedback(None)
            t4 = clock()
            sums[0] += t1 - t0
            sums[1] += t2 - t1
            sums[2] += t3 - t2
            sums[3] += t4 - t3
            self.k += 1
            self.host.recv_frames(0.0)
        if emu.devices.rx_rejected:
            raise SystemExit(f"emulator rejected {emu.devices.rx_rejected} commands")
        return {n: v / cycles / 1e3 for n, v in zip(self.STAGES, sums)}

    def loop_block(self, cycles: int) -> float:
        """Mean thread CPU (us) of `cycles` periods as the real-time loop runs them (`_period`)."""
        emu, clock = self.emu, time.thread_time_ns
        total = 0
        for _ in range(cycles):
            now = self._command()
            t0 = clock()
            emu._period(self.k, now)
            total += clock() - t0
            self.k += 1
            self.host.recv_frames(0.0)
        if emu.devices.rx_rejected:
            raise SystemExit(f"emulator rejected {emu.devices.rx_rejected} commands")
        return total / cycles / 1e3

    def close(self) -> None:
        import shutil

        self.host.shutdown()
        self.dev.shutdown()
        shutil.rmtree(self.base, ignore_errors=True)


def emulator_ab(cycles: int, rounds: int) -> None:
    """The Python and the compiled emulator period in one process, blocks alternating (P C P C ...): stage by stage
    (drain, tick, advance, send_feedback called one by one, and their sum), then the period as the real-time loop
    runs it (`_period`: the compiled one is one call for a period whose one frame is a torque command); medians of
    the rounds (a warm-up block each first)."""
    rigs = {"python": _EmuRig(False), "compiled": _EmuRig(True)}
    try:
        for r in rigs.values():
            r.block(max(cycles // 5, 200))
        got: dict[str, list[dict[str, float]]] = {n: [] for n in rigs}
        with open("/proc/loadavg") as f:
            load0 = f.read().split()[0]
        for _ in range(rounds):
            for n, r in rigs.items():
                got[n].append(r.block(cycles))
                got[n][-1]["loop"] = r.loop_block(cycles)
        with open("/proc/loadavg") as f:
            load = f.read().split()[0]
    finally:
        for r in rigs.values():
            r.close()
    print(f"the emulator's period hot, us of thread CPU per period (median of {rounds} alternating blocks of {cycles}; "
          f"load {load0} at the start, {load} at the end)")
    print(f"{'':12s}{'python':>10s}{'compiled':>10s}{'c/p':>8s}")
    def row(x: dict[str, float], st: str) -> float:
        return sum(x[y] for y in _EmuRig.STAGES) if st == "sum" else x["loop" if st == "loop period" else st]

    for st in _EmuRig.STAGES + ("sum", "loop period"):
        med = {n: statistics.median(row(x, st) for x in v) for n, v in got.items()}
        print(f"{st:12s}{med['python']:10.2f}{med['compiled']:10.2f}{med['compiled'] / med['python']:8.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0, help="the writer process's real-time run (0: none)")
    ap.add_argument("--baseline-python", default=None, metavar="PY")
    ap.add_argument("--emulator-ab", action="store_true",
                    help="the emulator's Python and compiled periods of this checkout, in one process, stage by stage")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.emulator_ab:
        emulator_ab(a.cycles, a.rounds)
        return
    if a.json:
        out = {"writer": writer_us(a.cycles), "writer drain": writer_drain_us(min(a.cycles, 3000)),
               "emulator": emulator_us(a.cycles)}
        if a.seconds > 0:
            out["writer process"] = writer_process_us(a.seconds)
        print(json.dumps(out))
        return
    here = Path(__file__).absolute()
    sides = [("new", sys.executable, here.parents[1])]
    if a.baseline_python:
        sides.insert(0, ("old", a.baseline_python, Path(a.baseline_python).absolute().parents[2]))
    rows: dict[str, list[dict[str, float]]] = {n: [] for n, _, _ in sides}
    with open("/proc/loadavg") as f:
        load0 = f.read().split()[0]
    for _ in range(a.rounds):
        for name, py, cwd in sides:
            out = subprocess.run([py, str(here), "--cycles", str(a.cycles), "--seconds", str(a.seconds), "--json"],
                                 cwd=str(cwd), check=True,
                                 capture_output=True, text=True).stdout
            rows[name].append(json.loads(out.strip().splitlines()[-1]))
    with open("/proc/loadavg") as f:
        load = f.read().split()[0]
    print(f"CPU per 1 kHz cycle, us (writer, emulator: hot, thread CPU, {a.cycles} cycles; writer process: "
          f"{a.seconds:g} s in real time, process CPU; {a.rounds} rounds"
          f"{', O N alternating' if a.baseline_python else ''}; load {load0} at the start, {load} at the end)")
    print(f"{'':16s}" + "".join(f"{f'{n} r{r + 1}':>10s}" for n in rows for r in range(a.rounds))
          + "".join(f"{f'{n} med':>10s}" for n in rows) + ("   new/old" if a.baseline_python else ""))
    for key in ("writer", "writer drain", "writer process", "emulator"):
        if key == "writer process" and a.seconds <= 0:
            continue
        med = {n: statistics.median(x[key] for x in v) for n, v in rows.items()}
        line = f"{key:16s}" + "".join(f"{x[key]:10.1f}" for v in rows.values() for x in v)
        line += "".join(f"{m:10.1f}" for m in med.values())
        if a.baseline_python:
            line += f"{med['new'] / med['old']:10.2f}"
        print(line)


if __name__ == "__main__":
    main()
