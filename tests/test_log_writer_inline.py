"""The log writer process's one-thread drain (process_writer.drain into an inline RunLogger) writes every message
of a real lockstep run exactly as the earlier two-thread path did (the drain queueing each record for a writer
thread): the same messages (channel, log and publish time, sequence, bytes) read back by mcap's reader, the
same counts and the same measured bus load."""

import dataclasses
import math
import threading
import uuid
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader

from mwov_hil.log import channels as ch
from mwov_hil.log import process_writer
from mwov_hil.log.process_logger import (
    F_CAN,
    F_CMD,
    F_CYCLE,
    F_FB,
    F_TRUTH,
    SLOT_SIZE,
    T_CAN,
    T_CMD,
    T_CYCLE,
    T_EVENT,
    T_FB,
    T_TRUTH,
    ProcessRunLogger,
)
from mwov_hil.log.ring import MORE, Ring
from mwov_hil.log.writer import open_run_log
from mwov_hil.runtime.compose import make_node
from mwov_hil.runtime.node import NodeConfig
from mwov_hil.scenarios import load_scenario
from plant_emulator import EmulatorConfig, PlantEmulator

START_NS = 1_700_000_000_000_000_000


def _lockstep_into_ring(seconds: float) -> Ring:
    """A lockstep run of case 2 (robust NNASMC, the emulator on a virtual bus) whose log records stay in a ring
    (the controller's side of the log writer process, ProcessRunLogger, with no process behind it)."""
    ring = Ring.create(slot_size=SLOT_SIZE, slots=1 << 15)
    sink = ProcessRunLogger(None, ring, Path("unused"))  # type: ignore[arg-type]  # (the put side only)
    sc = dataclasses.replace(load_scenario("case2"), duration_s=seconds)
    chan = f"inline-{uuid.uuid4().hex}"
    eb, cb = (can.Bus(interface="virtual", channel=chan) for _ in range(2))
    emu = PlantEmulator(eb, sc, EmulatorConfig(lockstep=True))
    th = threading.Thread(target=emu.run, daemon=True)
    th.start()
    node = make_node(cb, sc, "nnasmc-robust", node=NodeConfig(lockstep=True), keep_cycles_s=math.inf, sink=sink)
    try:
        node.startup()
        node.run()
    finally:
        node.shutdown()
        emu.stop()
        th.join(3)
        for b in (eb, cb):
            b.shutdown()
    assert ring.dropped == 0
    return ring


def _copy(ring: Ring) -> Ring:
    other = Ring.create(slot_size=ring.slot, slots=ring.n)
    other.mm[:] = ring.mm[:]
    return Ring(other.fd, other.mm, ring.slot, ring.n)  # (reads the copied read and write positions)


def _two_thread_drain(ring: Ring, log) -> None:
    """The earlier drain, kept here as the reference: each record unpacked and queued for the writer thread."""
    import json

    recs = ring.take(1 << 20)
    for rtype, off in recs:
        mm = ring.mm
        if rtype == T_CAN:
            t, cid, tx, n, bt, data, flags, dlc, nb, name = F_CAN.unpack_from(mm, off)
            log.can(t, cid, data[:n], bool(tx), None if bt < 0 else bt, flags, dlc, name[:nb].decode())
        elif rtype == T_CYCLE:
            v = F_CYCLE.unpack_from(mm, off)
            log.cycle(v[0], v[1:])
        elif rtype == T_CMD:
            v = F_CMD.unpack_from(mm, off)
            log.wheel_command(v[0], v[1:5], v[5])
        elif rtype == T_FB:
            v = F_FB.unpack_from(mm, off)
            log.wheel_feedback(v[0], v[1:5], v[5:9], v[9:13], v[13:17], v[17:21])
        elif rtype == T_TRUTH:
            log.truth(*F_TRUTH.unpack_from(mm, off))
        elif rtype & ~MORE == T_EVENT:
            whole = ring.assemble(rtype, off)
            if whole is not None:
                e = json.loads(whole[1])
                log.event(int(e["t"]), e["l"], e["m"], **e.get("f", {}))
    ring.release()


def _both_ways(tmp_path, ring: Ring, ref_ring: Ring, kw: dict, limit: int = 700, flush_each: bool = True,
               on_new=None):
    """The ring drained into the one-thread path (`process_writer.drain`, in drains of `limit` records, the chunk
    closed after each when `flush_each`), its copy into the two-thread path; both logs closed: (new, old)."""
    new = open_run_log(tmp_path / "new", "case2", "nnasmc-robust", inline=True, **kw)
    if on_new is not None:
        on_new(new)
    while ring.backlog:
        process_writer.drain(ring, new, limit)
        if flush_each:
            new._next_flush = 0.0  # (the flush interval has passed)
        new.pump()
    new.set_summary({"stopped_by": "end"})
    old = open_run_log(tmp_path / "old", "case2", "nnasmc-robust", idle_s=0.1, **kw)
    _two_thread_drain(ref_ring, old)
    old.set_summary({"stopped_by": "end"})
    return new.close(), old.close()


def _messages(path: Path) -> list[tuple[str, int, int, int, bytes]]:
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data))
                for _, c, m in make_reader(f).iter_messages(log_time_order=False)]


@pytest.fixture(scope="module")
def lockstep_ring():
    return _lockstep_into_ring(1.0)


# "hil": the wall clock of a real-time run, where the drain's CAN records are built together (RunFile.can_records);
# "hil-lockstep": the run's own clock, where they go one by one
@pytest.mark.parametrize("mode", ["hil", pytest.param("hil-lockstep", marks=pytest.mark.slow)])  # (~2 s each)
def test_the_one_thread_drain_writes_every_message_of_a_lockstep_run_as_the_two_thread_path(tmp_path, lockstep_ring,
                                                                                            mode):
    ring, ref_ring = _copy(lockstep_ring), _copy(lockstep_ring)
    kw = dict(mode=mode, config={"bitrate": 1_000_000}, attachments={}, has_nn=True, start_ns=START_NS)
    built = []
    made: dict[str, list] = {"cycle_records": [], "command_records": [], "feedback_payloads": []}

    def spy(new):  # (which path writes the frames, the cycles, the commands and the feedback)
        can_records = new.run_file.can_records
        new.run_file.can_records = lambda *a: built.append(can_records(*a)) or built[-1]
        def recorded(f, got):
            def wrapped(*a):
                got.append(f(*a))
                return got[-1]

            return wrapped

        for name, got in made.items():
            setattr(new.run_file, name, recorded(getattr(new.run_file, name), got))

    s_new, s_old = _both_ways(tmp_path, ring, ref_ring, kw, on_new=spy)  # in small drains, a chunk after each
    assert s_new.error is None and s_old.error is None and s_new.dropped == s_old.dropped == 0
    a, b = _messages(s_new.path), _messages(s_old.path)
    assert s_new.counts == s_old.counts and s_new.counts[ch.CONTROL] >= 990 and len(a) > 8000
    # every message but the closing event (stamped with the writer's own clock when the log closes)
    assert a[-1][0] == b[-1][0] == ch.EVENTS
    assert a[:-1] == b[:-1]  # (in the file's order: the chunks close at other points, the order is the same)
    assert s_new.bus_load == s_old.bus_load and s_new.bus_load["buses"]
    assert built and all((b is None) == (mode == "hil-lockstep") for b in built)  # (which path wrote the frames)
    # the cycles, commands and feedback of a drain built together on the wall clock; one by one in lockstep
    assert all(made[k] for k in made) if mode == "hil" else not any(made[k] for k in made)
    assert all(x is not None for k in made for x in made[k])


def test_the_drains_cycles_commands_and_feedback_built_together_are_the_messages_written_one_by_one(tmp_path):
    """Values a real run rarely has (NaN, infinities, -0.0, counters at 255, negative ages, a drain whose t_s is
    not finite, which then goes one by one): the messages of the drain that builds them together (RunFile's
    cycle_records, command_records, feedback_payloads) are those of the drain that writes them one by one."""
    import struct

    from mwov_hil.log.run_file import RunFile
    from mwov_hil.log.synthetic import cycle_values
    from mwov_hil.records import CYCLE_INDEX

    def fill() -> Ring:
        ring = Ring.create(slot_size=SLOT_SIZE, slots=1 << 14)
        put = ProcessRunLogger(None, ring, Path("unused"))  # type: ignore[arg-type]  # (the put side only)
        pack = struct.Struct("<4h").pack
        for k in range(1500):
            now = START_NS + k * 1_000_000 + (k * 7919) % 1000
            v = list(cycle_values(k))
            v[5 + k % 40] = (math.nan, math.inf, -math.inf, -0.0, 1e308, 5e-324)[k % 6]
            if 700 <= k < 720:
                v[CYCLE_INDEX["t_s"]] = math.nan if k == 705 else v[CYCLE_INDEX["t_s"]]
            put.can(now, 0x201 + k % 4, pack(k & 0x7FFF, 1, 2, 3), False, now - 5, 0, 8, "run-x")
            put.cycle(now, tuple(v))
            put.wheel_command(now + 1, (v[28], -0.0, math.nan if k % 9 == 0 else 1.5, 2.0), k)
            put.wheel_feedback(now + 2, v[8:12], v[12:16], (k % 256, 255, 0, 7), (k % 3, 1, 255, 0),
                               (-1, k % 5, -(2**31), 2**31 - 1))
            if k % 10 == 0:
                put.truth(now, v[1], v[2], v[3], v[4])
            if k % 333 == 0:
                put.event(now, "info", f"event {k}", k=k)
        assert ring.dropped == 0
        return ring

    paths = []
    for built in (True, False):
        ring = fill()
        log = open_run_log(tmp_path / str(built), "case2", "pid", mode="hil", config={}, attachments={}, inline=True,
                           start_ns=START_NS)
        if not built:
            log.run_file.records_built = lambda: False  # type: ignore[method-assign]  # (one by one)
        assert RunFile.records_built(log.run_file) and log.run_file.records_built() is built
        while ring.backlog:
            process_writer.drain(ring, log, 413)
            log._next_flush = 0.0
            log.pump()
        log.set_summary({"stopped_by": "end"})
        res = log.close()
        assert res.error is None and res.dropped == 0
        paths.append(res.path)
        ring.close()
    a, b = _messages(paths[0]), _messages(paths[1])
    assert len(a) > 6000 and a[:-1] == b[:-1]  # (all but the closing event, stamped when each log closed)


def test_an_inline_logger_that_cannot_write_counts_the_rest_and_leaves_a_torn_file(tmp_path):
    import os

    log = open_run_log(tmp_path, "case2", "pid", mode="hil", config={}, attachments={}, inline=True)
    h_can, h_cycle, *_ = log.handlers()
    h_can(START_NS, 0x201, b"\x01" * 8, False, START_NS, 0, 8, "x")
    try:  # a malformed record (a cycle has more fields): the handler raises, the policy skips it and says so
        h_cycle(START_NS, (0.0,) * 50)
    except Exception as e:
        log.record_failed(e, "cycle")
    assert not log.failed
    fd = log._file._stream.fd
    os.close(fd)
    null = os.open(os.devnull, os.O_RDONLY)  # (the same fd number, now not writable: the next write fails)
    assert null == fd
    log._next_flush = 0.0
    log.pump()  # the flush's write fails
    assert log.failed
    log.discard(3)
    s = log.close()
    assert s.torn and s.error and s.error.startswith("write failed") and s.dropped == 3


@pytest.mark.realtime  # the loss bound is in wall-clock drain and flush intervals
def test_a_sigkilled_writer_process_loses_at_most_about_100_ms_and_recover_repairs(tmp_path):
    import os
    import signal
    import struct
    import time

    from mwov_hil.log.process_logger import open_process_run_log
    from mwov_hil.log.recover import recover
    from mwov_hil.log.synthetic import cycle_values
    from mwov_hil.log.writer import DEFAULT_FLUSH_S

    log = open_process_run_log(tmp_path, "case2", "pid", mode="hil", config={}, attachments={})
    pack = struct.Struct("<4h").pack
    try:
        t0 = time.perf_counter()
        k = 0
        while k < 1500:  # 1.5 s at 1 kHz, in real time, the realistic mix
            d = t0 + k * 1e-3 - time.perf_counter()
            if d > 0:
                time.sleep(d)
            now = time.time_ns()
            v = cycle_values(k)
            log.can(now, 0x100, pack(1, 2, 3, 4), True, None, 0, 8, "x")
            for i in range(4):
                log.can(now, 0x201 + i, pack(k & 0x7FFF, i, 0, 0), False, now, 0, 8, "x")
            log.cycle(now, v)
            log.wheel_command(now, v[28:32], k)
            log.wheel_feedback(now, v[8:12], v[12:16], (k, k, k, k), (1, 1, 1, 1), (0, 0, 0, 0))
            k += 1
        os.kill(log.proc.pid, signal.SIGKILL)
    finally:
        s = log.close()
    assert s.torn and "mwov-hil recover" in (s.error or "")
    out = tmp_path / "fixed.mcap"
    recover(s.path, out)
    with open(out, "rb") as f:
        summ = make_reader(f).get_summary()
    counts = {summ.channels[c].topic: n for c, n in summ.statistics.channel_message_counts.items()}
    lost = k - counts.get(ch.CONTROL, 0)
    print(f"SIGKILL of the writer process after {k} cycles: lost {lost}")
    # the ring (one drain interval) and the open chunk (the flush interval and one drain interval): ~100 ms
    assert 0 <= lost <= (0.100 + DEFAULT_FLUSH_S) * 1000
    assert abs(counts[ch.CAN_TX] - counts[ch.CONTROL]) <= 1 and counts[ch.CAN_RX] > 4000  # (a chunk may end mid-cycle)


def test_the_bus_load_meter_counts_arrays_as_it_counts_frames_one_by_one():
    """RunLoadMeter.add_classic (a drain's frames as arrays) beside `can` (one by one), mixed and across its
    4096-frame batches: the same summary as every frame through `can`, to the last bit of every float."""
    import numpy as np

    from mwov_hil.log.bus_load import BATCH, RunLoadMeter
    from mwov_hil.log.schemas import F_ERR, F_EXT, F_FD

    rng = np.random.default_rng(7)
    n = 3 * BATCH + 123
    t = START_NS + np.cumsum(rng.integers(50_000, 400_000, n))
    ids = rng.integers(0, 0x800, n)
    flags = np.zeros(n, np.int64)
    ext = rng.random(n) < 0.05
    flags[ext] = F_EXT
    ids[ext] = rng.integers(0x800, 0x1FFFFFFF, int(ext.sum()))
    flags[rng.random(n) < 0.01] = F_ERR
    lens = rng.integers(0, 9, n)
    data = rng.integers(0, 256, (n, 8)).astype(np.uint8)
    for i in range(n):
        data[i, lens[i]:] = 0
    fd = rng.random(n) < 0.01  # (FD frames: only through `can`)
    frames = [(int(t[i]), int(ids[i]), bytes(data[i, :lens[i]]) if not fd[i] else bytes(range(20)), False, int(t[i]),
               int(flags[i] | (F_FD if fd[i] else 0)), -1, "b") for i in range(n)]
    a, b = RunLoadMeter({"bitrate": 500_000}), RunLoadMeter({"bitrate": 500_000})
    for f in frames:
        a.can(*f)
    i = 0
    while i < n:
        k = int(rng.integers(1, 700))
        hi = min(n, i + k)
        if fd[i:hi].any() or rng.random() < 0.2:
            for f in frames[i:hi]:
                b.can(*f)
        else:
            assert b.classic_ok(ids[i:hi], lens[i:hi], flags[i:hi])
            b.add_classic(t[i:hi] / 1e9, ids[i:hi], data[i:hi], lens[i:hi], flags[i:hi], np.full(hi - i, -1), "b")
        i = hi
    sa, sb = a.summary(), b.summary()
    assert sa == sb and sa["buses"]["b"]["frames"] == n


@pytest.mark.slow  # (four CLI runs)
def test_analyze_and_export_read_the_one_thread_drains_file_as_the_two_thread_paths(tmp_path, lockstep_ring):
    import subprocess
    import sys

    ring, ref_ring = _copy(lockstep_ring), _copy(lockstep_ring)
    kw = dict(mode="hil", config={"bitrate": 1_000_000}, attachments={}, has_nn=True, start_ns=START_NS)
    paths = [s.path for s in _both_ways(tmp_path, ring, ref_ring, kw, limit=20_000, flush_each=False)]
    outs = []
    for p in paths:
        a = subprocess.run([sys.executable, "-m", "mwov_hil", "analyze", str(p)], capture_output=True, text=True,
                           timeout=120)
        e = subprocess.run([sys.executable, "-m", "mwov_hil", "export", str(p), "--candump", "-"], capture_output=True,
                           text=True, timeout=120)
        assert a.returncode == 0 and e.returncode == 0, (a.stderr, e.stderr)
        outs.append((a.stdout.replace(str(p), "RUN").replace(p.name, "RUN"), e.stdout))
    assert outs[0][1] == outs[1][1] and outs[0][1].count("\n") > 4000
    assert outs[0][0] == outs[1][0], "\n".join(outs[0][0].splitlines()[:40])


def test_the_rings_take_reads_what_the_loop_reads_across_the_wrap_and_stops_at_an_uncommitted_slot():
    import struct

    from mwov_hil.log.ring import R

    fmt = struct.Struct("<qd")
    for limit in (3, 7, 50, 10_000):
        a = Ring.create(slot_size=64, slots=64)
        for lap in range(5):  # across the wrap: 5 x 40 records through 64 slots
            for j in range(40):
                assert a.put(1 + (lap + j) % 6, fmt, lap * 100 + j, 0.5)
            if lap == 3:  # a slot whose commit is not there yet (a producer between its payload and its commit)
                seq = a._w - 10
                off = 64 + (seq % a.n) * a.slot
                a.q[off >> 3] = 0
            got = a.take(limit)
            ref = a._take_one_by_one(limit)
            assert got == ref and a._pending == a._r + len(ref)
            if lap == 3:
                assert len(got) <= 30
                a.q[off >> 3] = seq + 1
            a.release()
            while a.backlog:  # (the rest, as the writer's next drains would)
                assert a.take(limit) == a._take_one_by_one(limit)
                a.release()
            assert a.q[R] == a._w
        a.close()


def test_a_split_run_rolls_to_its_next_part_in_the_middle_of_a_drain_and_loses_nothing(tmp_path, lockstep_ring):
    from mwov_hil.log.parts import SplitPolicy

    ring, ref_ring = _copy(lockstep_ring), _copy(lockstep_ring)
    kw = dict(mode="hil", config={"bitrate": 1_000_000}, attachments={}, has_nn=True, start_ns=START_NS,
              split=SplitPolicy(minutes=0.01))  # a part every 0.6 s of the run: a roll inside one of the drains
    s_new, s_old = _both_ways(tmp_path, ring, ref_ring, kw, limit=2000, flush_each=False)
    parts = [sorted(p.glob("*.mcap")) for p in (s_new.path, s_old.path)]
    assert len(parts[0]) == len(parts[1]) == 2
    for a_path, b_path in zip(*parts):
        a, b = _messages(a_path), _messages(b_path)
        assert len(a) > 1000
        strip = [m for m in a if m[0] != ch.EVENTS], [m for m in b if m[0] != ch.EVENTS]  # (the writers' own stamps)
        assert strip[0] == strip[1]
    assert s_new.counts == s_old.counts
