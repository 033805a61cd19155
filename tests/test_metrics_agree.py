"""One truth about a run: the end-of-run summary and `mwov-hil analyze` of its log agree to 1e-9, on
every kind of log the project writes (real subprocesses, real CAN frames, real MCAP read back):
HIL real time, HIL lockstep, a fault-stopped HIL run, and the simulation. The stamps follow the MCAP
convention (Unix-epoch ns of the instant described), no truth is logged after the last cycle, and
every log ends with a closing event."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mwov_hil.log.reader import load_run
from mwov_hil.log import channels as ch
from mwov_hil.log.mcap_read import read_topics

EXE = [sys.executable, "-m", "mwov_hil"]
TIMING_KEYS = ("lateness_p50_us", "lateness_p99_us", "lateness_max_us", "compute_p50_us", "compute_p99_us")


def _run(args: list[str], tmp_path, expect: int = 0) -> tuple[dict, str]:
    p = subprocess.run(EXE + args + ["--log-dir", str(tmp_path), "--json"], capture_output=True, text=True, timeout=300)
    assert p.returncode == expect, p.stderr[-2000:]
    paths = [ln.split("log written to ", 1)[1].split(" ")[0] for ln in p.stderr.splitlines() if "log written to " in ln]
    paths += [ln[5:] for ln in p.stderr.splitlines() if ln.startswith("log: ")]
    assert len(paths) == 1, p.stderr[-2000:]
    out = json.loads(p.stdout)
    return (out[0] if isinstance(out, list) else out), paths[0]


def _analyze(path: str) -> dict:
    """What `mwov-hil analyze --json PATH` prints for the run: its report (analysis/analyze.py)."""
    from mwov_hil.analysis.analyze import AnalyzeRequest, analyze

    (rep,) = analyze(AnalyzeRequest([Path(path)])).reports
    return rep


def _close(a, b) -> bool:
    if a is None or b is None or isinstance(a, (bool, str)):
        return a == b
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9)


def _check_stamps(path: str, run) -> None:
    msgs = read_topics(path, [ch.CONTROL, ch.POSE_TRUTH, ch.EVENTS, ch.CAN_RX])
    c, tr = msgs[ch.CONTROL], msgs[ch.POSE_TRUTH]
    start = run.run["start_ns"]
    assert abs(int(c.log_time[0]) - start) < 60e9  # epoch ns from the run's start, not 1970
    assert np.array_equal(c.log_time, c.publish_time)
    t_s = run.cycles[:, 1]
    assert np.array_equal(c.log_time.astype(np.int64) - run.t0_ns, np.round(t_s * 1e9).astype(np.int64))
    if len(tr):  # each truth sample carries the stamp of a cycle; none after the last cycle
        assert int(tr.log_time.max()) <= int(c.log_time[-1])
        assert np.isin(tr.log_time, c.log_time).all()
    ev = run.events
    assert ev[-1].message.startswith(("run end: ", "simulation end")) and "stopped_by" in ev[-1].fields


@pytest.mark.slow
@pytest.mark.parametrize("kind", [pytest.param("realtime", marks=pytest.mark.realtime), "lockstep", "fault"])
def test_hil_summary_equals_analyze_of_its_log(tmp_path, kind):
    # (real time: SCHED_FIFO where allowed, and a watchdog that a 20-44 ms freeze of this shared VM does not
    # trip: the point is the summary against its log, as in tests/test_hil_realtime.py)
    args = {"realtime": ["run", "--scenario", "case2", "--duration", "3", "-q",
                         "--rt", "20", "--cmd-timeout-ms", "100"],
            "lockstep": ["run", "--scenario", "case2", "--duration", "3", "--lockstep", "-q"],
            "fault": ["run", "--scenario", "case2", "--duration", "3", "-q",
                      "--fault", "silence_at_s=1.5", "--fault", "silence_ms=800"]}[kind]
    summary, path = _run(args, tmp_path, expect=3 if kind == "fault" else 0)
    if kind == "fault":
        assert summary["stopped_by"] == "fault"
    run = load_run(path)
    assert run.summary["rmse_pos_m"] == summary["rmse_pos_m"]  # the log keeps the printed summary
    rep = _analyze(path)
    m = rep["metrics"]
    worst = max(abs(summary[k] - v) for k, v in m.items() if isinstance(v, float) and summary.get(k) is not None)
    for k, v in m.items():
        assert _close(summary[k], v), (kind, k, summary[k], v)
    for k in TIMING_KEYS:
        assert _close(summary["timing"][k], rep["timing"][k]), (kind, k)
    assert summary["truth_samples"] == run.counts[ch.POSE_TRUTH] == len(run.truth)
    assert summary["truth_cycles"] == rep["truth_cycles"] > 0
    _check_stamps(path, run)
    print(f"{kind}: worst |summary - analyze| = {worst:.3g}; truth after end dropped: "
          f"{run.summary['log']['truth_after_end']}")


def test_sim_metrics_equal_analyze_of_its_log(sim_study, analyze_logs):
    out = sim_study(scenarios=["case2"], controllers=["nnasmc-robust"], duration_s=3, log=True)
    (row,), (path,) = out.rows, [str(p) for p in out.logs]
    (rep,) = analyze_logs(path).reports
    for k, v in rep["metrics"].items():
        if k in row:
            assert _close(row[k], v), (k, row[k], v)
    run = load_run(path)
    for k, v in run.summary["metrics"].items():
        assert _close(v, rep["metrics"][k]), k
    _check_stamps(path, run)
