"""The sweep's figure process (sweep/figproc.py): the same files as drawing in the parent, a drawing
error and a dead figure process reported in the parent, no process left behind."""

from __future__ import annotations

import multiprocessing
import os
import signal

import pytest

from mwov_hil.sweep import load_spec, run_sweep
from mwov_hil.sweep.figproc import FigureProcess
from mwov_hil.sweep.forkpool import fork_available
from mwov_hil.sweep.plots import write_plots
from mwov_hil.sweep.spec import SweepError
from mwov_hil.sweep.store import Store
from mwov_hil.sweep.summary import summarize

pytestmark = pytest.mark.skipif(not fork_available(), reason="the figure process is forked (Linux)")

SPEC = """
[sweep]
name = "f"
base = "case2"
samples = 6
seed = 5
chunk = 6

[scenario]
duration_s = 0.2

[params]
"plant.mass_scale" = { uniform = [0.7, 1.3] }
"sensing.delay_samples" = { choice = [0, 1, 2] }

[controllers.pid]
kp = { grid = [4.0, 8.0] }
ki = { grid = [0.5, 1.0] }
"""


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    d = tmp_path_factory.mktemp("fig")
    (d / "s.toml").write_text(SPEC)
    spec = load_spec(d / "s.toml")
    run_sweep(spec, d / "out", workers=1, backend="numpy")
    table = Store(d / "out", spec).read()
    return spec, table, summarize(table), d


def test_the_figure_process_draws_the_files_the_parent_draws(swept):
    spec, table, rows, d = swept
    here = write_plots(table, rows, spec, d / "here")
    fp = FigureProcess.start()
    assert fp is not None
    try:
        fp.send(table, spec, rows, d / "there")
        there = fp.result()
    finally:
        fp.close()
    assert [p.name for p in there] == [p.name for p in here] == ["rmse_cdf.png", "rmse_vs_params.png",
                                                                 "gain_map_pid.png"]
    for a, b in zip(here, there):
        assert a.read_bytes() == b.read_bytes(), a.name
    assert multiprocessing.active_children() == []


def test_a_drawing_error_reaches_the_parent_and_the_process_ends(swept):
    spec, table, rows, d = swept
    (d / "a_file").write_text("not a directory")
    fp = FigureProcess.start()
    assert fp is not None
    try:
        fp.send(table, spec, rows, d / "a_file")
        with pytest.raises(FileExistsError):
            fp.result()
    finally:
        fp.close()
    assert multiprocessing.active_children() == []


def test_a_dead_figure_process_is_one_clear_error(swept):
    spec, table, rows, d = swept
    fp = FigureProcess.start()
    assert fp is not None
    try:
        os.kill(fp._proc.pid, signal.SIGKILL)
        fp._proc.join(5.0)
        with pytest.raises(SweepError, match="the figure process died"):
            fp.send(table, spec, rows, d / "dead")
            fp.result()
    finally:
        fp.close()
    assert multiprocessing.active_children() == []
