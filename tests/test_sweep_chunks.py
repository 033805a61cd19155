"""The local engine's chunks and forked workers: balanced chunks, resuming across a change of
chunking, a chunk's error and a worker's death reported, no worker left behind."""

from __future__ import annotations

import multiprocessing
import os
import signal
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from mwov_hil.sweep import Design, SweepError, load_spec, run_sweep
from mwov_hil.sweep.design import split
from mwov_hil.sweep.forkpool import fork_available, run_forked
from mwov_hil.sweep.store import Store

SPEC = """
[sweep]
name = "c"
base = "case2"
samples = {samples}
seed = 5
chunk = {chunk}

[scenario]
duration_s = 0.3

[params]
"plant.mass_scale" = {{ uniform = [0.7, 1.3] }}
"sensing.speed_noise_rad_s" = {{ uniform = [0.0, 0.05] }}

[controllers.nnasmc-robust]
"""


def spec_at(tmp_path: Path, samples: int, chunk: int, name: str = "s.toml"):
    p = tmp_path / name
    p.write_text(SPEC.format(samples=samples, chunk=chunk))
    return load_spec(p)


def test_chunks_are_equal_and_a_multiple_of_the_workers():
    assert split(0, 200, 128, 2) == [(0, 100), (100, 200)]  # not 128 + 72
    assert [b - a for a, b in split(0, 1000, 128, 2)] == [125] * 8
    pieces = split(0, 10_000, 128, 2)
    assert len(pieces) % 2 == 0 and max(b - a for a, b in pieces) <= 128
    assert max(b - a for a, b in pieces) - min(b - a for a, b in pieces) <= 1
    assert split(0, 3, 128, 4) == [(0, 1), (1, 2), (2, 3)]  # fewer points than workers
    assert split(5, 5, 128, 2) == []
    for a, b, c, w in ((0, 7, 3, 1), (3, 50, 7, 3), (0, 1, 1, 2)):
        got = split(a, b, c, w)
        assert got[0][0] == a and got[-1][1] == b and all(x[1] == y[0] for x, y in zip(got, got[1:]))


def test_chunks_cover_exactly_what_no_part_holds(tmp_path):
    d = Design(spec_at(tmp_path, samples=20, chunk=4))
    todo = d.chunks(2, {0: [(0, 3), (10, 12)]})
    covered = [p for _, a, b in todo for p in range(a, b)]
    assert covered == list(range(3, 10)) + list(range(12, 20))
    assert all(b - a <= 4 for _, a, b in todo)


def test_resumed_with_another_chunking_computes_only_the_missing_runs(tmp_path):
    """Parts of chunk 3 (one deleted), resumed with chunk 2 on 2 workers: the missing 3 runs only,
    no run twice, the numbers of an uninterrupted sweep."""
    out = tmp_path / "o"
    run_sweep(spec_at(tmp_path, 9, 3), out, workers=1)
    (out / "parts" / "c-0000-00000003.parquet").unlink()
    (out / "runs.parquet").unlink()
    st = run_sweep(spec_at(tmp_path, 9, 2, "b.toml"), out, workers=2)
    assert (st.resumed_runs, st.computed_runs) == (6, 3)
    assert sorted(Store(out, spec_at(tmp_path, 9, 2, "b.toml")).done_ranges()[0]) == [(0, 3), (3, 4), (4, 6), (6, 9)]
    t = pq.read_table(out / "runs.parquet")
    assert t.column("run_id").to_pylist() == list(range(9))
    run_sweep(spec_at(tmp_path, 9, 9, "r.toml"), tmp_path / "ref", workers=1)
    assert t.equals(pq.read_table(tmp_path / "ref" / "runs.parquet"))


needs_fork = pytest.mark.skipif(not fork_available(), reason="the forked pool is Linux-only")


@needs_fork
def test_a_chunks_error_reaches_the_parent_and_no_worker_is_left(tmp_path):
    spec = spec_at(tmp_path, 4, 2)
    got = []
    with pytest.raises(IndexError):  # point 100 of a 4-point sweep
        run_forked(spec, [(0, 0, 2), (0, 100, 101), (0, 2, 4)], 2, "auto", got.append)
    assert multiprocessing.active_children() == []


@needs_fork
def test_a_dead_worker_is_one_clear_error_and_no_worker_is_left(tmp_path):
    spec = spec_at(tmp_path, 8, 1)

    def kill_workers(res):
        for p in multiprocessing.active_children():
            if p.name == "mwov-sweep":
                os.kill(p.pid, signal.SIGKILL)

    with pytest.raises(SweepError, match="a sweep worker died"):
        run_forked(spec, Design(spec).chunks(2), 2, "auto", kill_workers)
    assert multiprocessing.active_children() == []
