"""The cycle record packed once (runtime/recorder.py): a sink with `cycle_packed` (log/process_logger.py) gets the
row's bytes from the recorder's block, the same little-endian float64s `cycle` would pack from the row's values,
and the log ring holds the same record either way."""

from __future__ import annotations

import dataclasses
import struct
from typing import Any

import pytest

from mwov_hil.drives.base import WheelHealth, WheelState
from mwov_hil.log.process_logger import F_CYCLE, T_CYCLE, ProcessRunLogger
from mwov_hil.log.ring import Ring
from mwov_hil.records import CYCLE_FIELDS
from mwov_hil.runtime.recorder import Recorder
from mwov_hil.scenarios import load_scenario
from mwov_hil.scenarios.build import build_stack


class Both:
    """A sink that takes the record both ways, and keeps them."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []
        self.packed: list[bytes] = []

    def cycle(self, t_ns: int, values: tuple) -> None:
        self.rows.append(values)

    def cycle_packed(self, t_ns: int, row: Any) -> None:
        self.packed.append(bytes(row))

    def __getattr__(self, name: str) -> Any:
        return lambda *a, **k: None


class RowsOnly(Both):
    cycle_packed = None  # type: ignore[assignment]


def _run(sink: Any, cycles: int = 450) -> Recorder:
    sc = dataclasses.replace(load_scenario("case2"), duration_s=cycles / 1000.0)
    stack = build_stack(sc, "nnasmc-robust")
    rec = Recorder(stack, sc.steps, sink, block=200)
    rec.recording = True
    wheels = [WheelState(wheel=i + 1) for i in range(4)]
    for k in range(cycles):
        for i, w in enumerate(wheels):
            w.health, w.angle_rad, w.velocity_rad_s, w.last_cycle = WheelHealth.OK, 1e-4 * k * (i + 1), 0.1 * i, k
        u = stack.step(k * sc.dt, [w.angle_rad for w in wheels], [w.velocity_rad_s for w in wheels])
        rec.cycle_row(k, wheels, u, 1e-5, float("nan") if k == 7 else 1e-4, k == 3, k == 5)
        rec.step()
    return rec


def test_the_packed_row_is_the_rows_values_packed_little_endian():
    packed, rows = Both(), RowsOnly()
    _run(packed)
    _run(rows)
    le = struct.Struct(f"<{len(CYCLE_FIELDS)}d")
    assert not packed.rows and len(packed.packed) == len(rows.rows) == 450  # (across two block hand-overs)
    assert packed.packed == [le.pack(*r) for r in rows.rows]


@pytest.mark.parametrize("kind", ["packed", "values"])
def test_the_log_ring_holds_the_same_cycle_record(kind):
    ring = Ring.create(slot_size=512, slots=1024)
    try:
        log = ProcessRunLogger(None, ring, None)  # type: ignore[arg-type]  # (the put side only: no writer)
        if kind == "values":
            log.cycle_packed = None  # type: ignore[assignment,method-assign]
        rec = _run(log, 300)
        got = [(t, off) for t, off in ring.take(10_000) if t == T_CYCLE]
        vals = [F_CYCLE.unpack_from(ring.mm, off)[1:] for _t, off in got]
        assert len(vals) == rec.n == 300 and [v[0] for v in vals] == list(range(300))
        want = RowsOnly()
        _run(want, 300)
        assert [struct.pack(f"<{len(CYCLE_FIELDS)}d", *v) for v in vals] == [
            struct.pack(f"<{len(CYCLE_FIELDS)}d", *r) for r in want.rows]
    finally:
        ring.close()
