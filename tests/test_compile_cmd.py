"""`mwov-hil compile` (sim/precompile.py): what it would compile, and that it compiles in child processes."""

from __future__ import annotations

import pytest
from inproc import run_inprocess

from mwov_hil.control.batch.jit import HAVE_NUMBA
from mwov_hil.sim.precompile import precompile, tasks


def test_list_names_every_kernel_family(tmp_path):
    r = run_inprocess(["mwov_hil", "compile", "--list"], tmp_path)
    assert r.returncode == 0, r.stderr
    if not HAVE_NUMBA:
        assert "nothing to compile" in r.stdout
        return
    rows = [line.split() for line in r.stdout.splitlines()]
    assert [tuple(row + [""])[:2] for row in rows] == tasks()
    assert {row[0] for row in rows} == {"engine", "engine-fast", "engine-mm", "engine-mmx", "stack", "cycle", "plant",
                                        "native-rx"}
    assert ["engine", "nnasmc-robust"] in rows and ["stack", "nnasmc-robust"] in rows


@pytest.mark.skipif(not HAVE_NUMBA, reason="nothing to compile without numba")
def test_precompile_runs_each_kernel_once_in_child_processes():
    # two of the cheapest kernels (a few seconds each cold), which tests/test_control_compiled.py uses too
    seen = []
    pair = [("cycle", "pid"), ("cycle", "smc")]
    wall = precompile(jobs=2, on_done=lambda t, s, k, n: seen.append((t, k, n)), only=pair)
    assert sorted(t for t, _, _ in seen) == [("cycle", "pid"), ("cycle", "smc")]
    assert [k for _, k, _ in seen] == [1, 2] and {n for _, _, n in seen} == {2}
    assert wall > 0
