"""`python -m mwov_hil.log.process_writer --fd FD`: drain the ring into a RunLogger (see process_logger).

One thread: the drain writes each record as it unpacks it (an inline RunLogger), the bus-load meter takes the
drain's frames as arrays, and the chunk closes at the end of every drain (the drain interval is the flush
interval, 50 ms). A SIGKILL of this process loses what reached the ring since the last drain: at most one drain
interval, docs/logging.md's ~100 ms with room to spare."""

from __future__ import annotations

import base64
import json
import os
import select
import signal
import struct
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mwov_hil.log import channels as ch
from mwov_hil.log.bus_load import RunLoadMeter

from mwov_hil.log.errors import LogError
from mwov_hil.log.process_logger import (
    F_CAN,
    F_CMD,
    F_CYCLE,
    F_FB,
    F_TRUTH,
    T_CAN,
    T_CMD,
    T_CYCLE,
    T_EVENT,
    T_FB,
    T_TRUTH,
)
from mwov_hil.log.ring import MORE, Ring
from mwov_hil.log.schemas import F_EXT
from mwov_hil.log.writer import RunLogger


def _reply(obj: dict) -> None:
    try:
        sys.stdout.write(json.dumps(obj, default=str) + "\n")
        sys.stdout.flush()
    except OSError:  # the controller died (nobody reads the answer): the log is finished all the same
        pass


#: a CAN record's bus-name field (with its length) -> the name: a run has one or two
_BUS_NAMES: dict[tuple[bytes, int], str] = {}


def drain(ring: Ring, log: RunLogger, limit: int = 20_000) -> int:
    """Write up to `limit` records of the ring into the inline `log`, each as it is unpacked (no queue, no second
    thread: RunLogger.handlers); what a record's write raises goes to the logger's policy (record_failed). The
    drain's CAN frames (most of its records) are read as arrays first: their Message records built by numpy
    (RunFile.can_records) where the file allows it, and their bits counted by the bus-load meter as a batch; so are
    its cycles, commands and feedback (`_built`), whose per-record state the loop then updates in order."""
    mm = ring.mm
    recs = ring.take(limit)
    if log.failed:  # a write failed: what arrives is counted, never written
        log.discard(len(recs))
        ring.release()
        return len(recs)
    h_can, h_cycle, h_cmd, h_fb, h_truth, h_event = log.handlers(load_by_batch=True)
    names = _BUS_NAMES
    can_offs = [off for rtype, off in recs if rtype == T_CAN]
    cols = _can_columns(ring, can_offs) if can_offs else None
    bulk = _can_bulk(log, cols) if cols is not None else None
    put = log.run_file.put_record if bulk is not None else None
    cyc, cmd, fb = _built(ring, log, recs, h_cycle, h_cmd, h_fb)
    if cyc is not None:
        cyc_t0, cyc_t, cyc_ts, cyc_lt, cyc_rec, cyc_v = cyc
        cycle_built = log.run_file.cycle_built
    if cmd is not None:
        cmd_t, cmd_rec = cmd
        put_cmd = log.run_file.put_record
    if fb is not None:
        fb_t, fb_data = fb
        feedback_built = log.run_file.feedback_built
    kc = km = kf = 0  # the next built cycle, command and feedback
    written: list[int] = []  # the CAN records written, for the bus-load meter
    add_can = written.append
    for i, (rtype, off) in enumerate(recs):
        try:
            if rtype == T_CYCLE and cyc is not None:
                kc += 1
                cycle_built(cyc_t0, cyc_t[kc - 1], cyc_ts[kc - 1], cyc_lt[kc - 1], cyc_rec[kc - 1], cyc_v[kc - 1])
            elif rtype == T_FB and fb is not None:
                kf += 1
                feedback_built(fb_t[kf - 1], fb_data[kf - 1])
            elif rtype == T_CMD and cmd is not None:
                km += 1
                put_cmd(ch.WHEELS_COMMAND, cmd_t[km - 1], cmd_rec[km - 1])
            elif rtype == T_CAN:
                if bulk is not None:
                    put(*bulk())  # type: ignore[misc]  # (set with bulk)
                else:
                    t, cid, tx, n, bt, data, flags, dlc, nb, name = F_CAN.unpack_from(mm, off)
                    bus = names.get((name, nb))
                    if bus is None:
                        bus = name[:nb].decode("utf-8", "replace")
                        if len(names) < 64:
                            names[(name, nb)] = bus
                    h_can(t, cid, data[:n], bool(tx), None if bt < 0 else bt, flags, dlc, bus)
                add_can(off)
            elif rtype == T_CYCLE:
                v = F_CYCLE.unpack_from(mm, off)
                h_cycle(v[0], v[1:])
            elif rtype == T_CMD:
                v = F_CMD.unpack_from(mm, off)
                h_cmd(v[0], v[1:5], v[5])
            elif rtype == T_FB:
                v = F_FB.unpack_from(mm, off)
                h_fb(v[0], v[1:5], v[5:9], v[9:13], v[13:17], v[17:21])
            elif rtype == T_TRUTH:
                t, ts, x, y, phi = F_TRUTH.unpack_from(mm, off)
                h_truth(t, ts, x, y, phi)
            elif rtype & ~MORE == T_EVENT:
                whole = ring.assemble(rtype, off)
                if whole is None:  # the first slots of a long event: the rest follows
                    continue
                try:
                    e = json.loads(whole[1])
                    t, level, text, fields = int(e["t"]), e["l"], e["m"], e.get("f", {})
                    if not isinstance(fields, dict):
                        raise TypeError(f"fields are a {type(fields).__name__}")
                except (ValueError, KeyError, TypeError) as exc:  # say so in the log, never lose it silently
                    t, level = time.time_ns(), "error"
                    text, fields = f"log writer: an event record could not be decoded ({exc})", \
                        {"raw": whole[1][:2000].decode("utf-8", "replace")}
                h_event(t, level, text, fields)
        except Exception as exc:
            log.record_failed(exc, rtype)
            if log.failed:  # (an OSError): the rest of this drain is counted, never written
                log.discard(len(recs) - i - 1)
                break
    if written:
        assert cols is not None
        _meter_frames(log.load_meter, cols if len(written) == len(can_offs) else _can_columns(ring, written))
    ring.release()
    return len(recs)


def _built(ring: Ring, log: RunLogger, recs: list[tuple[int, int]], h_cycle: Any, h_cmd: Any,
           h_fb: Any) -> tuple[Any, Any, Any]:
    """The drain's cycle, command and feedback messages built together by numpy from the ring's slots (RunFile's
    cycle_records, command_records, feedback_payloads), each kind None where it goes one by one: the file does not
    build them (lockstep, ROS 2), or the logger's handler for it does more than the file's (a live view, a split
    run's roll after each feedback)."""
    rf = log.run_file
    if not rf.records_built():
        return None, None, None
    cyc = cmd = fb = None
    if h_cycle == rf.cycle:
        offs = [off for rtype, off in recs if rtype == T_CYCLE]
        if offs:
            raw = _slot_rows(ring, offs, F_CYCLE.size)
            t, v = raw[:, :8].copy().view("<i8")[:, 0], raw[:, 8:].copy().view("<f8")
            got = rf.cycle_records(t, v)
            cyc = None if got is None else (*got, v)
    if h_cmd == rf.wheel_command:
        offs = [off for rtype, off in recs if rtype == T_CMD]
        if offs:
            raw = _slot_rows(ring, offs, F_CMD.size)  # t, 4 torques, the counter (uint8)
            vals = np.empty((len(offs), 36), dtype=np.uint8)
            vals[:, :32] = raw[:, 8:40]
            vals[:, 32:] = raw[:, 40:41].astype("<u4").view(np.uint8)
            t = raw[:, :8].copy().view("<i8")[:, 0]
            got_c = rf.command_records(t, vals)
            cmd = None if got_c is None else (t.tolist(), got_c)
    if h_fb == rf.wheel_feedback:
        offs = [off for rtype, off in recs if rtype == T_FB]
        if offs:
            raw = _slot_rows(ring, offs, F_FB.size)  # t, 8 doubles, 4 counters and 4 status (uint8), 4 ages
            vals = np.empty((len(offs), 112), dtype=np.uint8)
            vals[:, :64] = raw[:, 8:72]
            vals[:, 64:80] = raw[:, 72:76].astype("<u4").view(np.uint8).reshape(len(offs), 16)
            vals[:, 80:96] = raw[:, 76:80].astype("<u4").view(np.uint8).reshape(len(offs), 16)
            vals[:, 96:] = raw[:, 80:96]
            got_f = rf.feedback_payloads(vals)
            fb = None if got_f is None else (raw[:, :8].copy().view("<i8")[:, 0].tolist(), got_f)
    return cyc, cmd, fb


def _slot_rows(ring: Ring, offs: list[int], nbytes: int) -> np.ndarray:
    """The first `nbytes` of the payloads at these offsets, one row each (a copy: the slots are released after)."""
    first = 64 + 16  # the payload of slot 0 (ring.py's layout)
    idx = (np.array(offs, dtype=np.int64) - first) // ring.slot
    view = np.ndarray((ring.n, nbytes), dtype=np.uint8, buffer=ring.mm, offset=first, strides=(ring.slot, 1))
    try:
        return view[idx]
    finally:
        del view  # (no export of the map outlives the drain: the ring can close)


#: the ring's CAN record (F_CAN: t_ns, id, tx, len, bus_t_ns, data, flags, dlc, bus length, bus), by field: (offset
#: in the payload, numpy type, count)
_CAN_FIELDS = {"t": (0, "<i8", 0), "id": (8, "<u4", 0), "tx": (12, "u1", 0), "n": (13, "u1", 0), "bt": (14, "<i8", 0),
               "data": (22, "u1", 64), "flags": (86, "<i2", 0), "dlc": (88, "<i2", 0), "nb": (90, "u1", 0),
               "name": (91, "u1", 63)}
assert struct.calcsize("<qIBBq64shhB") == 91 and 91 + 63 == F_CAN.size


def _can_columns(ring: Ring, offs: list[int]) -> dict[str, np.ndarray]:
    """The CAN records at these payload offsets, one array per field (copies: the slots are released after)."""
    first = 64 + 16  # the payload of slot 0 (ring.py's layout)
    idx = (np.array(offs, dtype=np.int64) - first) // ring.slot
    out = {}
    for name, (at, dt, count) in _CAN_FIELDS.items():
        shape, strides = ((ring.n, count), (ring.slot, 1)) if count else ((ring.n,), (ring.slot,))
        view = np.ndarray(shape, dtype=dt, buffer=ring.mm, offset=first + at, strides=strides)
        try:
            out[name] = view[idx]
        finally:
            del view  # (no export of the map outlives the drain: the ring can close)
    return out


def _one_bus(cols: dict[str, np.ndarray]) -> str | None:
    """The bus of every frame of the columns, or None if they are on several."""
    nb, name = cols["nb"], cols["name"]
    if not (bool((nb == nb[0]).all()) and bool((name == name[0]).all())):
        return None
    return name[0, :int(nb[0])].tobytes().decode("utf-8", "replace")


def _can_bulk(log: RunLogger, cols: dict[str, np.ndarray]) -> Callable[[], tuple[str, int, bytes]] | None:
    """The next (topic, log time, record) of the drain's CAN frames, built together (RunFile.can_records, one call
    per data length), or None where they go one by one: several buses, or a file that writes them one by one."""
    bus = _one_bus(cols)
    if bus is None:
        return None
    n = cols["n"]
    lengths = np.unique(n).tolist()
    if lengths[-1] > 64:
        return None
    rf = log.run_file

    def build(sel: slice | np.ndarray, k: int) -> tuple[list[str], list[int], list[bytes]] | None:
        c = cols
        return rf.can_records(c["t"][sel], c["id"][sel], c["tx"][sel], c["data"][sel, :k], c["bt"][sel],
                              c["flags"][sel], c["dlc"][sel], bus)

    if len(lengths) == 1:
        built = build(slice(None), lengths[0])
        return None if built is None else zip(*built).__next__
    topics: list[str] = []
    lts: list[int] = []
    recs: list[bytes] = []
    where = []
    for k in lengths:  # (a drain with frames of other lengths: each length together, then in the frames' order)
        sel = np.flatnonzero(n == k)
        built = build(sel, k)
        if built is None:
            return None
        topics += built[0]
        lts += built[1]
        recs += built[2]
        where.append(sel)
    order = np.argsort(np.concatenate(where), kind="stable").tolist()
    return zip([topics[i] for i in order], [lts[i] for i in order], [recs[i] for i in order]).__next__


def _meter_frames(meter: RunLoadMeter, cols: dict[str, np.ndarray]) -> None:
    """A drain's CAN frames into the bus-load meter, in order, as arrays (RunLoadMeter.add_classic: no tuple and
    no Python per frame); frames of several buses, FD frames or odd IDs one by one as RunLogger did (`can`)."""
    ids, lens = cols["id"].astype(np.int64), cols["n"].astype(np.int64)
    flags = cols["flags"].astype(np.int64)
    unknown = flags < 0  # (as RunLogger's meter: a 29-bit ID inferred from its value)
    flags[unknown] = np.where(ids[unknown] > 0x7FF, F_EXT, 0)
    bus = _one_bus(cols)
    if bus is not None and meter.classic_ok(ids, lens, flags):
        bt, t = cols["bt"], cols["t"]
        stamps = np.where(bt >= 0, bt, t).astype(np.float64) / 1e9
        meter.add_classic(stamps, ids, cols["data"][:, :8], lens, flags, cols["dlc"], bus)
        return
    for j in range(len(ids)):
        nj, nbj, btj = int(lens[j]), int(cols["nb"][j]), int(cols["bt"][j])
        meter.can(int(cols["t"][j]), int(cols["id"][j]), cols["data"][j, :nj].tobytes(), bool(cols["tx"][j]),
                  None if btj < 0 else btj, int(cols["flags"][j]), int(cols["dlc"][j]),
                  cols["name"][j, :nbj].tobytes().decode("utf-8", "replace"))


#: how often the ring is drained, and the chunk closed (the writer's flush interval): ~420 records at 1 kHz per
#: wake-up (the ring holds ~3 s). A SIGKILL of this process loses what the ring got since the last drain, at most
#: this (the open chunk is empty after each drain): docs/logging.md's ~100 ms. Measured against 20 ms drains with a
#: chunk every 50 ms: fewer wake-ups, ~0.9 of that process's CPU at 1 kHz (docs/performance.md)
DRAIN_S = 0.05


def main() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the controller decides when the log closes
    from mwov_hil.log.parts import SplitPolicy
    from mwov_hil.log.writer import open_run_log

    if sys.argv[1:2] != ["--fd"] or len(sys.argv) != 3:
        _reply({"error": "usage: python -m mwov_hil.log.process_writer --fd FD"})
        return 2
    ring = Ring.attach(int(sys.argv[2]))  # inherited from the controller (pass_fds): the ring has no name
    req = json.loads(sys.stdin.readline())
    live = None
    if req.get("rerun_url"):
        from mwov_hil.log.rerun_live import RerunLive

        live = RerunLive(url=req["rerun_url"], kind=req["mode"])
    fox = None
    try:
        if req.get("foxglove"):  # the live Foxglove server, fed with every message this process writes
            from mwov_hil.log.foxglove_live import FoxgloveLive

            fg = req["foxglove"]
            fox = FoxgloveLive(fg["host"], int(fg["port"]), fg.get("rate_hz"), name=f"mwov-hil {req['scenario']}")
        split = SplitPolicy(**req["split"]) if req.get("split") else None
        log = open_run_log(Path(req["log_dir"]), req["scenario"], req["controller"], mode=req["mode"],
                           config=req["config"], has_nn=req.get("has_nn"), live=live, split=split,
                           attachments={k: base64.b64decode(v) for k, v in req["attachments"].items()},
                           foxglove=fox, ros2=bool(req.get("ros2")), inline=True, flush_interval_s=DRAIN_S)
    except (LogError, OSError, ValueError) as e:
        if fox is not None:
            fox.close()
        _reply({"error": str(e)})
        return 2
    _reply({"path": str(log.path), **({"foxglove_url": fox.url} if fox is not None else {})})
    parent = os.getppid()
    summary, ring_dropped = None, 0
    # The ring is the one buffer that may overflow, and it counts its drops where the control loop sees
    # them: records move on only as fast as the file writer's queue has room, so that queue never drops.
    while True:
        n = drain(ring, log)
        log.pump()  # the chunk closes (each drain is at least one flush interval after the last)
        if select.select([sys.stdin], [], [], 0)[0]:
            line = sys.stdin.readline()
            if not line:  # the controller closed the pipe without saying close: it died
                break
            msg = json.loads(line)
            if msg.get("cmd") == "close":
                summary, ring_dropped = msg.get("summary"), int(msg.get("ring_dropped", 0))
                break
        if os.getppid() != parent:  # the controller was killed: finish what it handed us
            break
        if n < 1000:
            # Wake every DRAIN_S: ~420 records per wake-up at 1 kHz amortise the per-wake cost
            time.sleep(DRAIN_S)
    while ring.backlog:  # finish what was handed over
        if not drain(ring, log):
            time.sleep(0.001)
        log.pump()
    ring_dropped = max(ring_dropped, ring.dropped)
    if ring_dropped:
        log.event(time.time_ns(), "warning", f"log ring full: {ring_dropped} record(s) dropped by the control loop")
    if summary is None:
        summary = {"stopped_by": "controller process died; log finalised by the writer process"}
    summary["log_ring_dropped"] = ring_dropped
    log.set_summary(summary)
    res = log.close()
    ring.close()
    _reply({"path": str(res.path), "messages_written": res.messages_written, "dropped": res.dropped + ring_dropped,
            "bytes": res.bytes, "counts": res.counts, "error": res.error, "torn": res.torn,
            "bus_load": res.bus_load})
    return 0


if __name__ == "__main__":
    sys.exit(main())
