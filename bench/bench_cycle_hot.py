"""The controller's per-cycle Python, hot, in one process: what each stage costs without the pacer, the
other processes or a cold cache.

One cycle as `mwov-hil run` has it over the loopback bus with the native drive: another member of the channel
(the emulator's part, played here) puts the cycle's four WheelFeedback frames on the bus (plus the ground-truth
pose every 10th cycle and the four heartbeats every 100th); then, timed: `drive.poll` (receive, log records,
decode, plausibility), `drive.read`, the supervisor's `assess`, `stack.step` (the case-2 stack, compiled where
numba is), `drive.write` + `Recorder.command` (encode, send, log), `Recorder.cycle_row` + `Recorder.step` (the
row, its log records, the summary). The records go into a real log ring (drained by this process, no writer
process); the doorbell goes to the other member as in a run. Thread CPU time per stage (time.thread_time_ns), so
a preemption by another process is not counted; the figures are medians over the cycles after a warm-up.

    python bench/bench_cycle_hot.py [--cycles 20000] [--controller nnasmc-ripple]
           [--baseline-python OTHER/.venv/bin/python [--rounds 4]]   (O N N O ..., one table; new/old of the medians)
           [--ab]   (this checkout's receive, command and cycle record against the way before, in one process)
           [--ab-compute]   (the cycle's supervisor, read and log records against the way before, the stages
                             poll, compute, record)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

STAGES = ("poll", "read", "assess", "step", "write", "record")


def _cycle_frames(k: int, st: list[Any]) -> list[tuple[int, bytes]]:
    """The frames the emulator puts on the bus in cycle k: four wheel feedbacks, the ground truth every 10th
    cycle, the four driver statuses every 100th (the native twin's cadence). Built before a cycle's timing starts.
    (Imported here: --baseline-python runs this file with the other checkout's package.)"""
    from mwov_hil.protocol import (DRIVER_STATUS_IDS, WHEEL_FEEDBACK_IDS, FeedbackStatus, WheelFeedback,
                                   encode_driver_status, encode_wheel_feedback)
    from mwov_hil.protocol.codec import encode_ground_truth_pose
    from mwov_hil.protocol.messages import GroundTruthPose

    frames = [(WHEEL_FEEDBACK_IDS[n - 1], encode_wheel_feedback(
        WheelFeedback(n, 0.002 * k * n % 800.0, 2.0 * n, FeedbackStatus(0), k & 0xF))) for n in (1, 2, 3, 4)]
    if k % 10 == 0:
        frames.append((0x300, encode_ground_truth_pose(GroundTruthPose(0.001 * k, 0.2, 0.3, (k // 10) & 0xF))))
    if k % 100 == 0:
        frames += [(DRIVER_STATUS_IDS[n - 1], encode_driver_status(dataclasses.replace(
            st[n - 1], counter=(k // 100) & 0xF))) for n in (1, 2, 3, 4)]
    return frames


def run(cycles: int, controller: str) -> dict[str, float]:
    from mwov_hil.bus.loopback import LoopbackBus
    from mwov_hil.drives.config import DriveConfig, WheelMap
    from mwov_hil.drives.io import FrameIO
    from mwov_hil.drives.native import NativeDrive
    from mwov_hil.drives.truth import TruthTap
    from mwov_hil.log.process_logger import ProcessRunLogger
    from mwov_hil.log.ring import Ring
    from mwov_hil.protocol import DriverFault, DriverState, DriverStatus
    from mwov_hil.runtime.recorder import Recorder
    from mwov_hil.runtime.supervisor import Supervisor, SupervisorConfig
    from mwov_hil.scenarios import load_scenario
    from mwov_hil.scenarios.build import build_stack

    base = tempfile.mkdtemp(prefix="cyc-")
    ch = f"hot{os.getpid()}"
    ctl, emu = LoopbackBus(ch, backlog=256, base_dir=base), LoopbackBus(ch, base_dir=base)
    ring = Ring.create()
    log = ProcessRunLogger(None, ring, None)  # type: ignore[arg-type]  # (the put side only)
    sc = dataclasses.replace(load_scenario("case2"), duration_s=cycles / 1000.0 + 1)
    stack = build_stack(sc, controller)
    try:  # as runtime/compose.py has it: the compiled stack where numba is
        from mwov_hil.control import compiled

        if compiled.available(stack.inner.name):
            compiled.compile_stack(stack)
    except ImportError:
        pass
    rec = Recorder(stack, sc.steps, log)
    rec.recording = True
    io = FrameIO(ctl, on_frame=log.can, taps={0x300: TruthTap(rec.on_truth).tap})
    cfg = DriveConfig("native", WheelMap(ids=(1, 2, 3, 4)), {"check_protocol": True, "liveness_s": 0.5})
    d = NativeDrive(io, cfg, sc.dt)
    sup = Supervisor(SupervisorConfig(), sc.dt, d.sample_interval_cycles, describe=d.health_text)
    emu.recv(0.001)  # a member that waits for frames: the controller's send rings its doorbell
    st = [DriverStatus(n, DriverState.ENABLED, DriverFault(0), 30, 24.0, 0x2910, 0, 0) for n in (1, 2, 3, 4)]
    thread = time.thread_time_ns
    acc = {s: np.zeros(cycles, dtype=np.int64) for s in STAGES}
    dt = sc.dt
    try:
        for k in range(cycles):
            emu.send_classic_batch(_cycle_frames(k, st))
            emu._drain_doorbells()
            if ring.backlog > 2000:
                ring.take()
                ring.release()
            t0 = thread()
            d.poll(0.0, k)
            t1 = thread()
            wheels = d.read(k)
            t2 = thread()
            sup.assess(wheels, k)
            t2a = thread()
            u = stack.step(k * dt, [w.angle_rad for w in wheels], [w.velocity_rad_s for w in wheels])
            t3 = thread()
            d.consume()
            d.write(u)
            rec.command(u, d.last_cmd_counter)
            t4 = thread()
            rec.cycle_row(k, wheels, u, 1e-6, 5e-5, False, False)
            rec.step()
            t5 = thread()
            acc["poll"][k], acc["read"][k], acc["assess"][k], acc["step"][k] = t1 - t0, t2 - t1, t2a - t2, t3 - t2a
            acc["write"][k], acc["record"][k] = t4 - t3, t5 - t4
        assert d.decoder.counters.accepted >= 4 * cycles, d.decoder.counters
    finally:
        emu.shutdown()
        ctl.shutdown()
        ring.close()
        shutil.rmtree(base, ignore_errors=True)
    warm = cycles // 10
    out = {s: float(np.median(v[warm:])) / 1e3 for s, v in acc.items()}
    total = sum(v[warm:] for v in acc.values())
    out["cycle (sum)"] = float(np.median(total)) / 1e3
    out["cycle mean"] = float(np.mean(total)) / 1e3
    out["load"] = os.getloadavg()[0]
    return out


def ab(cycles: int) -> None:
    """This checkout's receive, command and cycle record against the way each was before, in one process,
    interleaved cycle by cycle (alternating which goes first): robust to other work on the CPUs, which moves two
    separate processes' figures by more than these changes do. Before: the native drive's poll by its Python path
    alone (FrameDecoder.decode_pairs, AngleUnwrapper, Plausibility: no compiled feedback step), FrameIO logging
    each received frame by its own call (not ProcessRunLogger.can_rx_frames of the receive); the command and
    the cycle record as they are (the same code on both sides: the noise floor). Each pair is checked to have done
    the same."""
    import statistics

    from mwov_hil.bus.loopback import LoopbackBus
    from mwov_hil.drives.config import DriveConfig, WheelMap
    from mwov_hil.drives.io import FrameIO
    from mwov_hil.drives.native import NativeDrive
    from mwov_hil.drives.truth import TruthTap
    from mwov_hil.log.process_logger import ProcessRunLogger
    from mwov_hil.log.ring import Ring
    from mwov_hil.protocol import DriverFault, DriverState, DriverStatus
    from mwov_hil.records import CYCLE_FIELDS

    base = tempfile.mkdtemp(prefix="cyc-ab-")
    # one channel a side, each with its emulator member: a side reads its four feedback frames (and sidebands) and
    # nothing of the other side's
    emus = [LoopbackBus(f"ab{os.getpid()}-{j}", base_dir=base) for j in (0, 1)]
    cfg = DriveConfig("native", WheelMap(ids=(1, 2, 3, 4)), {"check_protocol": True, "liveness_s": 0.5})
    sides: list[tuple[Any, ...]] = []
    nf = len(CYCLE_FIELDS)
    row_fmt = struct.Struct(f"@{nf}d")
    for before in (True, False):
        bus = LoopbackBus(f"ab{os.getpid()}-{int(not before)}", backlog=256, base_dir=base)
        ring = Ring.create()
        log = ProcessRunLogger(None, ring, None)  # type: ignore[arg-type]
        tap = TruthTap(lambda x, y, p, log=log: log.truth(1, 0.0, x, y, p)).tap
        io = FrameIO(bus, on_frame=log.can, taps={0x300: tap})
        drive = NativeDrive(io, cfg, 0.001)
        if before:
            drive._rx = None
            io._log_rx_batch = None
        block = np.zeros((200, nf))
        packed = getattr(log, "cycle_packed", None)
        sides.append((drive, bus, ring, log, memoryview(block.data).cast("B"), before, packed))
        for _ in range(3):
            bus.recv(0.0)
    for emu in emus:
        emu.recv(0.001)  # (the command's doorbell rings it)
    st = [DriverStatus(n, DriverState.ENABLED, DriverFault(0), 30, 24.0, 0x2910, 0, 0) for n in (1, 2, 3, 4)]
    thread = time.thread_time_ns
    t: dict[str, list[list[int]]] = {s: [[], []] for s in ("poll", "write", "record")}
    u = [0.1234, -0.5, 0.75, -1.25]
    row = tuple(0.37 * i for i in range(nf))
    try:
        for k in range(cycles):
            frames = _cycle_frames(k, st)
            for emu in emus:
                emu.send_classic_batch(frames)
                emu._drain_doorbells()
            for j in ((0, 1) if k % 2 == 0 else (1, 0)):
                drive, bus, ring, log, blk, before, packed = sides[j]
                if ring.backlog > 2000:
                    ring.take()
                    ring.release()
                t0 = thread()
                drive.poll(0.0, k)
                t1 = thread()
                drive.write(u)
                t2 = thread()
                at = (k % 200) * row_fmt.size
                row_fmt.pack_into(blk, at, *row)
                if packed is None:
                    log.cycle(1, row)
                else:
                    packed(1, blk[at:at + row_fmt.size])
                t3 = thread()
                for name, v in (("poll", t1 - t0), ("write", t2 - t1), ("record", t3 - t2)):
                    t[name][0 if before else 1].append(v)
        a, b = sides[0][0], sides[1][0]
        ca, cb = a.decoder.counters, b.decoder.counters
        assert ca == cb and ca.accepted >= 4 * cycles, (ca, cb)
        assert [(w.angle_rad, w.velocity_rad_s, w.counter, w.samples, w.health) for w in a.wheels] == [
            (w.angle_rad, w.velocity_rad_s, w.counter, w.samples, w.health) for w in b.wheels]
        assert sides[0][2].q[3] == sides[1][2].q[3]  # as many log records
    finally:
        for side in sides:
            side[1].shutdown()
            side[2].close()
        for emu in emus:
            emu.shutdown()
        shutil.rmtree(base, ignore_errors=True)
    warm = cycles // 10
    print(f"this checkout against the way before, interleaved in one process, {cycles} cycles, median thread CPU, us "
          f"(load {os.getloadavg()[0]:.2f})")
    print(f"{'':34s}{'before':>9s}{'now':>9s}{'now/before':>12s}")
    what = {"poll": "poll (receive, log, decode)", "write": "write (encode, send, log)",
            "record": "cycle record (pack, log ring)"}
    for name, (old, new) in t.items():
        mo, mn = statistics.median(old[warm:]) / 1e3, statistics.median(new[warm:]) / 1e3
        print(f"  {what[name]:32s}{mo:9.2f}{mn:9.2f}{mn / mo:12.2f}")


def _before_compute() -> dict[str, Any]:
    """The cycle's supervisor, read and command record as they were before they were written out (copies of that
    code, for `--ab-compute`'s before side): `Supervisor.assess` by WheelState.age, `NativeDrive.read`'s loop,
    `Recorder.command` through the sink's attribute."""
    from mwov_hil.drives.base import WheelHealth
    from mwov_hil.runtime.supervisor import Verdict

    def assess(self: Any, wheels: Any, k: int) -> tuple[Any, str]:
        ok = WheelHealth.OK
        if wheels[0].health != ok or wheels[1].health != ok or wheels[2].health != ok or wheels[3].health != ok:
            return Verdict.FAULT, self.describe(wheels)
        ages = [w.age(k) for w in wheels]
        worst = max(ages)
        if worst > self.limit:
            raise RuntimeError("the bench's feedback went stale")
        if worst > self.expected:
            self.ride_through_cycles += 1
            return Verdict.RIDE_THROUGH, ""
        return Verdict.CONTROL, ""

    def read(self: Any, cycle: int) -> Any:
        now = self.clock()
        live = self.cfg.opt("liveness_s")
        for i, w in enumerate(self.wheels):
            if (self.status[i] is not None and now - self.heartbeat_at[i] > live and w.health != WheelHealth.LOST
                    and self.heartbeat_missing(i, self.heartbeat_at[i], now, cycle, live, self.heartbeat_cycle[i])):
                w.health, w.detail = WheelHealth.LOST, f"no heartbeat for {now - self.heartbeat_at[i]:.2f} s"
        return self.wheels

    def command(self: Any, u: Any, counter: int) -> None:
        self.sink.wheel_command(time.time_ns(), u, counter)

    return {"assess": assess, "read": read, "command": command}


def ab_compute(cycles: int, controller: str) -> None:
    """The cycle's written-out paths (the supervisor's assess, the native drive's read, the command's and the wheel
    feedback's log records, the ring's type word) against the way each was before, in one process, interleaved
    cycle by cycle (alternating which side goes first). Each side has its own loopback channel with an emulator
    member, log ring, drive, stack and recorder; the stages are poll (receive, log, decode), compute (read, assess,
    step, write, command: what the run's compute time covers) and record (the cycle row, its log records, the
    summary). Checked: the same frames accepted, wheel states, commands and as many log records on both sides."""
    import statistics
    import types

    from mwov_hil.bus.loopback import LoopbackBus
    from mwov_hil.drives.config import DriveConfig, WheelMap
    from mwov_hil.drives.io import FrameIO
    from mwov_hil.drives.native import NativeDrive
    from mwov_hil.drives.truth import TruthTap
    from mwov_hil.log import ring as ring_mod
    from mwov_hil.log.process_logger import ProcessRunLogger
    from mwov_hil.log.ring import Ring
    from mwov_hil.protocol import DriverFault, DriverState, DriverStatus
    from mwov_hil.runtime.recorder import Recorder
    from mwov_hil.runtime.supervisor import Supervisor, SupervisorConfig
    from mwov_hil.scenarios import load_scenario
    from mwov_hil.scenarios.build import build_stack

    old = _before_compute()
    base = tempfile.mkdtemp(prefix="cyc-abc-")
    sc = dataclasses.replace(load_scenario("case2"), duration_s=cycles / 1000.0 + 1)
    cfg = DriveConfig("native", WheelMap(ids=(1, 2, 3, 4)), {"check_protocol": True, "liveness_s": 0.5})
    emus = [LoopbackBus(f"abc{os.getpid()}-{j}", base_dir=base) for j in (0, 1)]
    sides: list[dict[str, Any]] = []
    little = ring_mod._LITTLE
    for j, before in enumerate((True, False)):
        bus = LoopbackBus(f"abc{os.getpid()}-{j}", backlog=256, base_dir=base)
        ring_mod._LITTLE = little and not before  # (before: the type stored as a 2-byte slice)
        ring = Ring.create()
        log = ProcessRunLogger(None, ring, None)  # type: ignore[arg-type]  # (the put side only)
        ring_mod._LITTLE = little
        if before:
            log.wheel_feedback_values = None  # type: ignore[assignment,method-assign]
        stack = build_stack(sc, controller)
        try:
            from mwov_hil.control import compiled

            if compiled.available(stack.inner.name):
                compiled.compile_stack(stack)
        except ImportError:
            pass
        rec = Recorder(stack, sc.steps, log)
        rec.recording = True
        io_ = FrameIO(bus, on_frame=log.can, taps={0x300: TruthTap(rec.on_truth).tap})
        d = NativeDrive(io_, cfg, sc.dt)
        sup = Supervisor(SupervisorConfig(), sc.dt, d.sample_interval_cycles, describe=d.health_text)
        if before:
            d.read = types.MethodType(old["read"], d)  # type: ignore[method-assign]
            sup.assess = types.MethodType(old["assess"], sup)  # type: ignore[method-assign]
            rec.command = types.MethodType(old["command"], rec)  # type: ignore[method-assign]
        for _ in range(3):
            bus.recv(0.0)
        sides.append({"bus": bus, "ring": ring, "log": log, "stack": stack, "rec": rec, "drive": d, "sup": sup,
                      "u": []})
    for emu in emus:
        emu.recv(0.001)  # (the command's doorbell rings it)
    st = [DriverStatus(n, DriverState.ENABLED, DriverFault(0), 30, 24.0, 0x2910, 0, 0) for n in (1, 2, 3, 4)]
    thread = time.thread_time_ns
    t: dict[str, list[list[int]]] = {s: [[], []] for s in ("poll", "compute", "record")}
    dt = sc.dt
    try:
        for k in range(cycles):
            frames = _cycle_frames(k, st)
            for emu in emus:
                emu.send_classic_batch(frames)
                emu._drain_doorbells()
            for j in ((0, 1) if k % 2 == 0 else (1, 0)):
                sd = sides[j]
                ring, d, stack, sup, rec = sd["ring"], sd["drive"], sd["stack"], sd["sup"], sd["rec"]
                if ring.backlog > 2000:
                    ring.take()
                    ring.release()
                t0 = thread()
                d.poll(0.0, k)
                t1 = thread()
                wheels = d.read(k)
                sup.assess(wheels, k)
                u = stack.step(k * dt, [w.angle_rad for w in wheels], [w.velocity_rad_s for w in wheels])
                d.consume()
                d.write(u)
                rec.command(u, d.last_cmd_counter)
                t2 = thread()
                rec.cycle_row(k, wheels, u, 1e-6, 5e-5, False, False)
                rec.step()
                t3 = thread()
                sd["u"].append(tuple(u))
                for name, v in (("poll", t1 - t0), ("compute", t2 - t1), ("record", t3 - t2)):
                    t[name][j].append(v)
        a, b = sides[0]["drive"], sides[1]["drive"]
        ca, cb = a.decoder.counters, b.decoder.counters
        assert ca == cb and ca.accepted >= 4 * cycles, (ca, cb)
        assert [(w.angle_rad, w.velocity_rad_s, w.counter, w.samples, w.health) for w in a.wheels] == [
            (w.angle_rad, w.velocity_rad_s, w.counter, w.samples, w.health) for w in b.wheels]
        assert sides[0]["u"] == sides[1]["u"] and a.io.counters() == b.io.counters()
        assert sides[0]["ring"].q[3] == sides[1]["ring"].q[3]  # as many log records
    finally:
        for sd in sides:
            sd["bus"].shutdown()
            sd["ring"].close()
        for emu in emus:
            emu.shutdown()
        shutil.rmtree(base, ignore_errors=True)
    warm = cycles // 10
    print(f"{controller}: this checkout against the way before, interleaved in one process, {cycles} cycles, median "
          f"thread CPU, us (load {os.getloadavg()[0]:.2f})")
    print(f"{'':48s}{'before':>9s}{'now':>9s}{'now/before':>12s}")
    what = {"poll": "poll (receive, log, decode)", "compute": "compute (read, assess, step, write, command)",
            "record": "record (cycle row, its log records, summary)"}
    for name, (before_t, now_t) in t.items():
        mo, mn = statistics.median(before_t[warm:]) / 1e3, statistics.median(now_t[warm:]) / 1e3
        print(f"  {what[name]:46s}{mo:9.2f}{mn:9.2f}{mn / mo:12.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=20_000)
    ap.add_argument("--controller", default="nnasmc-ripple")
    ap.add_argument("--baseline-python", default=None, metavar="PY",
                    help="run O N N O ...: OTHER/.venv/bin/python (from OTHER's directory) and this checkout's")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--ab", action="store_true",
                    help="this checkout's receive, command and cycle record against the way before, in one process")
    ap.add_argument("--ab-compute", action="store_true",
                    help="the cycle's supervisor, read and log records against the way before, in one process")
    ap.add_argument("--json-out", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.ab_compute:
        ab_compute(a.cycles, a.controller)
        return
    if a.ab:
        ab(a.cycles)
        return
    if a.baseline_python is None:
        res = run(a.cycles, a.controller)
        if a.json_out:
            Path(a.json_out).write_text(json.dumps(res))
            return
        print(f"{a.controller}, {a.cycles} cycles hot, median thread CPU per stage, us (load {res['load']:.2f})")
        for k, v in res.items():
            if k != "load":
                print(f"  {k:14s} {v:8.2f}")
        return
    here = Path(__file__).absolute()
    sides = (("old", a.baseline_python, Path(a.baseline_python).absolute().parents[2]),
             ("new", sys.executable, here.parents[1]))
    cols: list[tuple[str, dict[str, Any]]] = []
    with tempfile.TemporaryDirectory(prefix="cycle-hot-") as tmp:
        for r in range(a.rounds):
            for name, py, cwd in (sides if r % 2 == 0 else sides[::-1]):  # O N N O ...: no side always second
                out = Path(tmp) / f"{name}{r}.json"
                subprocess.run([py, str(here), "--cycles", str(a.cycles), "--controller", a.controller,
                                "--json-out", str(out)], cwd=str(cwd), check=True)
                cols.append((f"{name} r{r + 1}", json.loads(out.read_text())))
    print(f"{a.controller}, {a.cycles} cycles hot per run, O N N O ... ({a.baseline_python} vs this checkout); "
          "median thread CPU per stage, us")
    # new/old of the rounds' medians, and of their minima (the round least disturbed by other work on the CPUs)
    print(f"{'':16s}" + "".join(f"{n:>9s}" for n, _ in cols) + f"{'new/old':>9s}{'of min':>8s}")
    for k in cols[0][1]:
        olds = [c[k] for n, c in cols if n.startswith("old")]
        news = [c[k] for n, c in cols if n.startswith("new")]
        ratios = "" if k == "load" else f"{np.median(news) / np.median(olds):9.2f}{min(news) / min(olds):8.2f}"
        print(f"{k:16s}" + "".join(f"{c[k]:9.2f}" for _, c in cols) + ratios)


if __name__ == "__main__":
    main()
