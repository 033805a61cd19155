"""A sweep's output directory: one Parquet part per finished chunk, combined into runs.parquet.

    OUT/sweep.json        what this directory holds (the spec's digest: resuming another spec fails)
    OUT/spec.toml         the sweep file as given
    OUT/parts/c-V-P.parquet   one per finished chunk (variant V, first point P), written atomically
    OUT/runs.parquet      every run, one row each, streamed from the parts at the end

A part appears (by rename) only once all its rows are written, so after any interruption the parts
present are exactly the finished chunks; a resumed sweep skips them. Rows live only in the parts
and the combined file, never all in memory.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Iterable

from mwov_hil import __version__
from mwov_hil.sweep.spec import Dist, SweepError, SweepSpec
from mwov_hil.sweep.worker import METRIC_KEYS

_PART = re.compile(r"^c-(\d+)-(\d+)\.parquet$")


def _pa() -> Any:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:  # pragma: no cover - pyarrow comes with rerun-sdk
        raise SweepError("sweeps write Parquet and need pyarrow (pip install pyarrow)") from None
    return pa, pq


def _type_of(values: Iterable[Any]) -> Any:
    pa, _ = _pa()
    vals = list(values)
    if all(isinstance(v, bool) for v in vals):
        return pa.bool_()
    if all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
        return pa.int64()
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
        return pa.float64()
    return pa.string()


def _dist_type(d: Dist) -> Any:
    pa, _ = _pa()
    if d.kind in ("choice", "grid"):
        return _type_of(d.args)
    return pa.float64()


def schema_for(spec: SweepSpec) -> Any:
    """The Parquet schema of a sweep's rows (fixed before the first run, so every part agrees)."""
    pa, _ = _pa()
    fields = [("run_id", pa.int64()), ("variant", pa.string()), ("controller", pa.string()), ("point", pa.int64()),
              ("seed", pa.int64())]
    fields += [(d.key, _dist_type(d)) for d in spec.dists + spec.grids]
    gains: dict[str, list[Any]] = {}
    for c in spec.controllers:
        for k, v in c.fixed.items():
            gains.setdefault(k, []).append(v)
        for d in c.dists + c.grids:
            gains.setdefault(d.key, []).extend([1.0] if d.kind not in ("choice", "grid") else list(d.args))
    fields += [(f"gain.{k}", _type_of(v)) for k, v in gains.items()]
    for k in METRIC_KEYS:
        t = pa.bool_() if k == "diverged" else pa.int64() if k in ("samples", "error_samples") else pa.float64()
        fields.append((k, t))
    return pa.schema(fields)


class Store:
    """The output directory of one sweep. Raises SweepError when it holds another sweep."""

    def __init__(self, out: Path, spec: SweepSpec, restart: bool = False) -> None:
        self.out = Path(out)
        self.spec = spec
        self.parts = self.out / "parts"
        self.schema = schema_for(spec)
        man = self.out / "sweep.json"
        if man.exists() and not restart:
            try:
                old = json.loads(man.read_text())
            except (OSError, ValueError):
                raise SweepError(f"{man} is unreadable; use --restart to start this directory afresh") from None
            if old.get("digest") != spec.digest():
                raise SweepError(f"{self.out} holds another sweep ({old.get('name')!r}, digest {old.get('digest')}); "
                                 "use another --out or --restart")
        try:
            self.parts.mkdir(parents=True, exist_ok=True)
            if restart:
                for f in self.parts.iterdir():
                    f.unlink()
                for name in ("runs.parquet",):
                    (self.out / name).unlink(missing_ok=True)
            for f in self.parts.glob("*.tmp"):  # a part cut off by an interruption
                f.unlink()
            man.write_text(json.dumps({"name": spec.name, "digest": spec.digest(), "source": spec.source,
                                       "total_runs": spec.total_runs, "mwov_hil": __version__}, indent=2) + "\n")
            (self.out / "spec.toml").write_text(spec.text or "")
        except OSError as e:
            raise SweepError(f"cannot write the sweep directory {self.out}: {e.strerror}") from None

    def done(self) -> set[tuple[int, int]]:
        """(variant, first point) of every finished chunk."""
        out = set()
        for f in self.parts.iterdir():
            m = _PART.match(f.name)
            if m:
                out.add((int(m.group(1)), int(m.group(2))))
        return out

    def done_ranges(self) -> dict[int, list[tuple[int, int]]]:
        """{variant: [(first point, end point)]} of every finished chunk (a part's end is its row
        count, from its footer), so a sweep resumed with another chunking or worker count
        computes exactly the points no part holds."""
        _, pq = _pa()
        out: dict[int, list[tuple[int, int]]] = {}
        for f in self.parts.iterdir():
            m = _PART.match(f.name)
            if m:
                a = int(m.group(2))
                out.setdefault(int(m.group(1)), []).append((a, a + pq.read_metadata(f).num_rows))
        return out

    def part_path(self, chunk: tuple[int, int, int]) -> Path:
        return self.parts / f"c-{chunk[0]:04d}-{chunk[1]:08d}.parquet"

    def write_part(self, chunk: tuple[int, int, int], rows: list[dict[str, Any]]) -> None:
        pa, pq = _pa()
        path = self.part_path(chunk)
        if path.exists():  # a chunk finished twice (a retried task): its rows are counted once
            return
        table = pa.Table.from_pylist(rows, schema=self.schema)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, path)

    def combine(self) -> Path:
        """Stream the parts, in run order, into runs.parquet (one row group per part)."""
        _, pq = _pa()
        path = self.out / "runs.parquet"
        tmp = path.with_suffix(".tmp")
        parts = sorted(p for p in self.parts.iterdir() if _PART.match(p.name))
        with pq.ParquetWriter(tmp, self.schema) as w:
            for p in parts:
                w.write_table(pq.read_table(p, schema=self.schema))
        os.replace(tmp, path)
        return path

    def read(self, columns: list[str] | None = None) -> Any:
        """runs.parquet (or the parts so far) as a pyarrow Table."""
        _, pq = _pa()
        path = self.out / "runs.parquet"
        if path.exists():
            return pq.read_table(path, columns=columns)
        import pyarrow as pa

        tabs = [pq.read_table(p, columns=columns, schema=self.schema) for p in sorted(self.parts.glob("c-*.parquet"))]
        return pa.concat_tables(tabs) if tabs else self.schema.empty_table()
