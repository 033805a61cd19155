"""The measured bus load of a run: every CAN frame the log holds, timed from its real bits
(protocol/measured_load.py), per bus and per one-second window of the frames' bus stamps, beside
the `protocol` prediction the run recorded in its config ("bus_load_predicted").

The log writer measures as it writes (`RunLoadMeter.can`, the writer's thread, never the control
loop) and puts the result in the summary metadata ("bus_load"); `analyze` and the report measure
again from the frames in the file with the same code (`measure_file`), so both give the same figures
for the same log. Windows start at the first frame's stamp; the last, partial window is left out of
the per-second figures. Emulated buses have no bit rate: the frames are timed at the run's `-b`
bit rate, else 1 Mbit/s (the native protocol's).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

from mwov_hil.log import channels as ch
from mwov_hil.log import schemas
from mwov_hil.protocol.measured_load import DEFAULT_BUS, BusLoadMeter

DEFAULT_BITRATE = 1_000_000
BATCH = 4096  # frames kept before their bits are counted in one numpy pass (~1 us a frame instead of ~7)
METHOD = ("every frame in the log, its exact bits (CRC-15 and stuff bits) at the bus's bit rate, "
          "per second of bus time; the last partial second left out")


def _bitrate(config: Mapping[str, Any] | None) -> int:
    b = (config or {}).get("bitrate")
    return int(b) if isinstance(b, (int, float)) and b > 0 else DEFAULT_BITRATE


class RunLoadMeter:
    """One run's meter: frames in (the RunLogger's `can` arguments), the summary's "bus_load" out."""

    def __init__(self, config: Mapping[str, Any] | None = None) -> None:
        from mwov_hil.protocol.frame_time import fd_timing

        cfg = dict(config or {})
        self.bitrate = _bitrate(cfg)
        db = cfg.get("data_bitrate")
        self.predicted = cfg.get("bus_load_predicted")
        self.meter = BusLoadMeter(
            self.bitrate, data_bitrate=int(db) if isinstance(db, (int, float)) and db > 0 else None, fd_timing=fd_timing
        )
        self._closed: dict[str, Any] | None = None
        # frames not counted yet, in their order: column chunks (`add_classic`, and the tuples converted), then the
        # tuples `can` appended since (one append on the writer's path; numpy counts a batch)
        self._pending: list[tuple[int, int, bytes, int | None, int, int, str]] = []
        self._chunks: list[_Columns] = []
        self._queued = 0  # frames in _chunks

    def can(self, t_ns: int, can_id: int, data: bytes, tx: bool, bus_t_ns: int | None = None, flags: int = -1,
            dlc: int = -1, bus: str = "") -> None:
        """One frame (cheap: kept until a batch is full, whose bits numpy counts at once)."""
        p = self._pending
        p.append((t_ns, can_id, data, bus_t_ns, flags, dlc, bus))
        if len(p) + self._queued >= BATCH:
            self._count(False)

    def add_classic(self, t_s: Any, ids: Any, data8: Any, lens: Any, flags: Any, dlc: Any, bus: str) -> None:
        """Many frames of one bus at once, in their order, as numpy arrays: stamps in s (the bus's, else our own:
        as `can`), IDs, data as (k, 8) uint8 rows zero-padded, data lengths, flags (schemas.F_*, none unknown) and
        DLCs. Every frame must be classic with at most 8 bytes and a valid ID, or an error frame (`classic_ok`
        says); the same batches, the same counts as `can` one by one (the log writer process: a drain's frames)."""
        import numpy as np

        k = len(t_s)
        if not k:
            return
        self._tuples_to_chunk()
        self._chunks.append(_Columns(np.asarray(t_s, np.float64), np.asarray(ids, np.int64),
                                     np.asarray(flags, np.int64), np.asarray(lens, np.int64),
                                     np.asarray(dlc, np.int64), np.asarray(data8, np.uint8).reshape(k, 8),
                                     [bus] * k, None))
        self._queued += k
        if self._queued >= BATCH:
            self._count(False)

    @staticmethod
    def classic_ok(ids: Any, lens: Any, flags: Any) -> bool:
        """Do these frames suit `add_classic` (each classic, <= 8 bytes, a valid ID, known flags; or an error frame)?"""
        import numpy as np

        flags = np.asarray(flags)
        ids = np.asarray(ids)
        ext, err = (flags & schemas.F_EXT) != 0, (flags & schemas.F_ERR) != 0
        ok = ((flags & schemas.F_FD) == 0) & (np.asarray(lens) <= 8) & (ids >= 0) & np.where(ext, ids <= 0x1FFFFFFF,
                                                                                                 ids <= 0x7FF)
        return bool((flags >= 0).all() and (ok | err).all())

    def flush(self) -> None:
        """Count every frame kept so far, in their order (for the summary), in batches of BATCH as they came."""
        self._count(True)

    def _tuples_to_chunk(self) -> None:
        import numpy as np

        if not self._pending:
            return
        batch, self._pending = self._pending, []
        t_ns, ids_l, datas, bus_t, flags_l, dlcs, buses = zip(*batch)
        t = [(b if b is not None else w) / 1e9 for w, b in zip(t_ns, bus_t)]
        ids = np.array(ids_l, dtype=np.int64)
        flags = np.array(flags_l, dtype=np.int64)
        unknown = flags < 0  # a caller that predates the flags: a 29-bit ID is inferred from its value
        flags[unknown] = np.where(ids[unknown] > 0x7FF, schemas.F_EXT, 0)
        lens = np.array([len(d) for d in datas], dtype=np.int64)
        if all(type(d) is bytes for d in datas) and bool((lens == 8).all()):
            # (the usual batch: every frame a classic one with 8 data bytes; the same rows, joined in C)
            data = np.frombuffer(b"".join(datas), dtype=np.uint8).reshape(-1, 8)
        else:
            data = np.frombuffer(b"".join(bytes(d[:8]).ljust(8, b"\0") for d in datas), dtype=np.uint8).reshape(-1, 8)
        self._chunks.append(_Columns(np.array(t, dtype=np.float64), ids, flags, lens, np.array(dlcs, dtype=np.int64),
                                     data, list(buses), list(datas)))
        self._queued += len(batch)

    def _count(self, everything: bool) -> None:
        """Count the kept frames in batches of exactly BATCH (the remainder too when `everything`): the bits of
        each batch by numpy, then the windows (the batches of a log read back are the same: `measure_file`)."""
        import numpy as np

        self._tuples_to_chunk()
        while self._queued >= BATCH or (everything and self._queued):
            n = min(BATCH, self._queued)
            parts, got = [], 0
            while got < n:
                c = self._chunks[0]
                take = min(len(c.t), n - got)
                if take == len(c.t):
                    parts.append(self._chunks.pop(0))
                else:
                    parts.append(c.head(take))
                    self._chunks[0] = c.tail(take)
                got += take
            self._queued -= n
            b = parts[0] if len(parts) == 1 else _Columns(
                np.concatenate([p.t for p in parts]), np.concatenate([p.ids for p in parts]),
                np.concatenate([p.flags for p in parts]), np.concatenate([p.lens for p in parts]),
                np.concatenate([p.dlc for p in parts]), np.concatenate([p.data for p in parts]),
                [x for p in parts for x in p.buses],
                None if all(p.raw is None for p in parts) else [x for p in parts for x in p.rows_raw()])
            self._count_batch(b)

    def _count_batch(self, c: "_Columns") -> None:
        import numpy as np

        from mwov_hil.protocol.stuffing import ERROR_FRAME_BITS, frame_bits_many

        ts, ids, flags, lens, dl, buses = c.t, c.ids, c.flags, c.lens, c.dlc, c.buses
        n = len(ts)
        fd, err = (flags & schemas.F_FD) != 0, (flags & schemas.F_ERR) != 0
        ext, rtr = (flags & schemas.F_EXT) != 0, (flags & schemas.F_RTR) != 0
        ok = ~fd & ~err & (lens <= 8) & (ids >= 0) & np.where(ext, ids <= 0x1FFFFFFF, ids <= 0x7FF)
        dlc = np.where(rtr & (dl >= 0) & (dl <= 15), dl, np.minimum(lens, 8))
        bits = np.full(n, ERROR_FRAME_BITS, dtype=np.int64)
        if ok.any():
            sel = np.flatnonzero(ok)
            data = c.data if len(sel) == n else c.data[sel]
            bits[sel] = frame_bits_many(ids[sel], data, np.where(rtr[sel], 0, lens[sel]), extended=ext[sel],
                                        remote=rtr[sel], dlc=dlc[sel])
        m = self.meter
        one_bus = buses.count(buses[0]) == n  # (a list's count runs in C: this is every frame of the run)
        if one_bus and bool((ok | err).all()):  # the usual case: one bus, classic frames only
            m.add_batch(ts, bits, bus=buses[0] or DEFAULT_BUS, error=err, remote=rtr)
            return
        raw = c.rows_raw()
        for i in range(n):  # several buses, or FD frames: one by one, in order
            name = buses[i] or DEFAULT_BUS
            if ok[i] or err[i]:
                m.add_bits(float(ts[i]), int(bits[i]), bus=name, error=bool(err[i]), remote=bool(rtr[i]))
            else:
                m.add(float(ts[i]), int(ids[i]), raw[i], bus=name, extended=bool(ext[i]), remote=bool(rtr[i]),
                      is_fd=bool(fd[i]), bitrate_switch=bool(flags[i] & schemas.F_BRS),
                      dlc=int(dl[i]) if rtr[i] and dl[i] >= 0 else None)

    def record(self, r: schemas.CanRecord) -> None:
        """A frame read back from a log (schemas.decode_frame)."""
        self.can(r.bus_t_ns, r.id, r.data, r.tx, r.bus_t_ns, r.flags, r.dlc, r.bus)

    def summary(self) -> dict[str, Any]:
        """{"bitrate", "method", "buses": {name: LoadStats.to_dict()}, "predicted": what the run recorded}."""
        if self._closed is None:
            self.flush()
            self.meter.close()
            self._closed = {"bitrate": self.bitrate, "method": METHOD,
                            "buses": {b: self.meter.stats(b).to_dict() for b in self.meter.buses},
                            "predicted": self.predicted}
        return self._closed


class _Columns:
    """Frames kept by RunLoadMeter, as columns: stamps (s), IDs, flags, lengths, DLCs, data (k, 8) zero-padded, the
    bus of each, and (from `can`) the frames' own data, for the few counted one by one (FD frames)."""

    __slots__ = ("t", "ids", "flags", "lens", "dlc", "data", "buses", "raw")

    def __init__(self, t: Any, ids: Any, flags: Any, lens: Any, dlc: Any, data: Any, buses: list[str],
                 raw: list[Any] | None) -> None:
        self.t, self.ids, self.flags, self.lens, self.dlc, self.data = t, ids, flags, lens, dlc, data
        self.buses, self.raw = buses, raw

    def head(self, k: int) -> "_Columns":
        return _Columns(self.t[:k], self.ids[:k], self.flags[:k], self.lens[:k], self.dlc[:k], self.data[:k],
                        self.buses[:k], None if self.raw is None else self.raw[:k])

    def tail(self, k: int) -> "_Columns":
        return _Columns(self.t[k:], self.ids[k:], self.flags[k:], self.lens[k:], self.dlc[k:], self.data[k:],
                        self.buses[k:], None if self.raw is None else self.raw[k:])

    def rows_raw(self) -> list[Any]:
        """Each frame's data (from the rows where `add_classic` gave no other: classic frames, <= 8 bytes)."""
        if self.raw is not None:
            return self.raw
        return [bytes(r[:n]) for r, n in zip(self.data, self.lens.tolist())]


def iter_frames(path: Path) -> Iterator[schemas.CanRecord]:
    """Every /can/tx and /can/rx frame of one file, decoded, in the order it was written (streaming)."""
    from mwov_hil.log.mcap_stream import iter_chunks

    for chunk in iter_chunks(Path(path), (ch.CAN_TX, ch.CAN_RX)):
        # both topics of a chunk in file order: a chunk holds them interleaved as written
        items = []
        for topic in (ch.CAN_TX, ch.CAN_RX):
            cm = chunk.get(topic)
            if cm is not None:
                items += list(zip(cm.offsets.tolist(), cm.payloads()))
        items.sort(key=lambda x: x[0])
        for _, b in items:
            yield schemas.decode_frame(b)


def measure_file(paths: Iterable[Path], config: Mapping[str, Any] | None) -> dict[str, Any]:
    """The measured load of the frames of a run's files (its parts, in order), as the writer measures it."""
    m = RunLoadMeter(config)
    for p in paths:
        for r in iter_frames(p):
            m.record(r)
    return m.summary()


def format_load(bl: Mapping[str, Any] | None) -> list[str]:
    """Lines for a summary: measured per bus beside the prediction."""
    if not bl:
        return []
    out = []
    for bus, s in (bl.get("buses") or {}).items():
        pred = predicted_for(bl.get("predicted"), bus)
        if not s.get("windows"):
            out.append(f"bus load {bus}: {s.get('frames', 0)} frames, less than one full second: no per-second figure")
            continue
        line = (
            f"bus load {bus} (measured, {s['frames']} frames, real bit stuffing, {bl['bitrate'] / 1e6:g} Mbit/s): "
            f"mean {s['mean_pct']:.1f} %, p50 {s['p50_pct']:.1f} %, p99 {s['p99_pct']:.1f} %, max {s['max_pct']:.1f} % "
            f"over {s['windows']} s"
        )
        if pred:
            line += (f"; predicted {pred['nominal_pct']:.1f} % nominal / {pred['worst_pct']:.1f} % worst case "
                     f"({pred.get('source', '')})")
        out.append(line)
    return out


def predicted_for(predicted: Mapping[str, Any] | None, bus: str) -> Mapping[str, Any] | None:
    """The prediction for one bus of a run's log: its own on a multi-bus run, else the run's."""
    if not predicted:
        return None
    per = predicted.get("buses") or {}
    return per.get(bus) or (None if per else predicted)

