"""Simulation logs: log_sim_result channels, and metrics from the MCAP equal those `mwov-hil sim` prints."""

import dataclasses
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from mwov_hil.metrics.table import compute_metrics
from mwov_hil.log.reader import load_run
from mwov_hil.metrics.series import pose_on_cycles, series_from_arrays
from mwov_hil.log import channels as ch
from mwov_hil.log import log_sim_result
from mwov_hil.records import CYCLE_FIELDS, CYCLE_INDEX
from mwov_hil.scenarios import load_scenario
from mwov_hil.sim import simulate
from mwov_hil.sim.runner import COLS, IDX

EXE = [sys.executable, "-m", "mwov_hil"]


def _same(a, b, tol=1e-9):
    if a is None or b is None or isinstance(a, (bool, str)):
        return a == b
    return math.isclose(a, b, rel_tol=tol, abs_tol=tol)


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    sc = dataclasses.replace(load_scenario("case2"), duration_s=3.0)
    res = simulate(sc, "nnasmc-robust")
    return res, log_sim_result(res, tmp_path_factory.mktemp("sim"), {"note": "test"}, cols=COLS)


def test_sim_log_has_every_channel_at_every_step(sim_log):
    res, path = sim_log
    n = len(res.data)
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        got = {}
        for _, c, m, p in r.iter_decoded_messages(log_time_order=False):
            got.setdefault(c.topic, []).append((m, p))
        summary = r.get_summary()
    counts = {t: len(v) for t, v in got.items()}
    assert counts == {ch.CONTROL: n, ch.POSE_TRUTH: n, ch.WHEELS_COMMAND: n, ch.WHEELS_FEEDBACK: n,
                      ch.POSE_REFERENCE: 300, ch.POSE_ESTIMATE: 300, ch.TF: 300, ch.EVENTS: 2}
    assert {c.topic for c in summary.channels.values()} == set(ch.CHANNELS)  # /can/* exist, empty
    k = 1234
    cyc = got[ch.CONTROL][k][1]
    assert (
        cyc.cycle == k
        and cyc.t_s == res.data[k, IDX["t"]]
        and list(cyc.u) == list(res.data[k, IDX["u1"] : IDX["u1"] + 4])
    )
    assert cyc.lateness_us == 0 and math.isnan(cyc.ad[0])  # the sim has no loop timing, keeps no ad
    tm, tp = got[ch.POSE_TRUTH][k]
    # log and publish time: Unix-epoch ns of the instant described, t0 + t_s (the run's start + controller time)
    t0 = got[ch.CONTROL][0][0].log_time
    assert tm.log_time == tm.publish_time == t0 + round(res.data[k, IDX["t"]] * 1e9)
    assert t0 > 1_600_000_000 * 10**9 and got[ch.CONTROL][k][0].log_time == tm.log_time
    assert tp.timestamp.seconds * 10**9 + tp.timestamp.nanos == tm.log_time
    assert tp.pose.position.x == res.data[k, IDX["true_x"]]
    assert 2 * math.atan2(tp.pose.orientation.z, tp.pose.orientation.w) == pytest.approx(res.data[k, IDX["true_phi"]])
    assert list(got[ch.WHEELS_FEEDBACK][k][1].velocity_rad_s) == list(res.data[k, IDX["w1"]:IDX["w1"] + 4])
    assert [p.message.split(" | ")[0] for _, p in got[ch.EVENTS]] == ["simulation start", "simulation end"]
    run = load_run(path)
    assert run.run["mode"] == "sim" and run.has_nn and run.config["note"] == "test"
    assert run.attachments == ["scenario.json"] and run.summary["steps"] == n


def test_metrics_from_the_log_equal_the_run(sim_log):
    res, path = sim_log
    m = load_run(path).metrics()
    for k, v in res.metrics.items():
        assert _same(v, m[k]), k


def test_sim_json_metrics_equal_metrics_from_its_mcap(tmp_path):
    """Real subprocesses: `sim --json` writes logs; load_run -> series_from_arrays -> compute_metrics and
    `analyze --json` give the printed numbers (to 1e-9)."""
    env = {**os.environ, "MWOV_HIL_LOG_DIR": str(tmp_path / "env-dir")}
    # (the reference loop, the same numbers bit for bit (test_sim_backends): the log, not a compiled engine, is
    # the subject, and pid's engine costs ~25 s of CPU to compile on a new machine)
    p = subprocess.run(EXE + ["sim", "--scenario", "case1", "--controller", "pid,nnasmc-robust", "--plant",
                              "paper,mismatch", "--backend", "scalar",
                              "--duration", "3", "--json", "--log-dir", str(tmp_path)],
                       capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 0, p.stderr
    rows = json.loads(p.stdout)
    paths = [line[5:] for line in p.stderr.splitlines() if line.startswith("log: ")]
    assert len(paths) == len(rows) == 4 and not (tmp_path / "env-dir").exists()
    for row, path in zip(rows, paths):
        run = load_run(path)
        assert (run.run["scenario"], run.run["controller"], run.config["plant"]) == (
            row["scenario"],
            row["controller"],
            row["plant"],
        )
        s = series_from_arrays(run.cycles, run.truth, has_nn=run.has_nn, diverged=run.diverged)
        m = compute_metrics(s)
        for k, v in row.items():
            if k not in ("scenario", "plant", "outer", "controller"):
                assert _same(v, m[k]), (path, k, v, m[k])
    a = subprocess.run(EXE + ["analyze", "--json", *paths], capture_output=True, text=True, timeout=120)
    assert a.returncode == 0, a.stderr
    for row, rep in zip(rows, json.loads(a.stdout)):
        assert rep["plant"] == row["plant"] and all(
            _same(row[k], rep["metrics"][k]) for k in rep["metrics"] if k in row
        )


def test_sim_no_log_and_env_dir(tmp_path):
    """$MWOV_HIL_LOG_DIR and --no-log, through sim's entry point in this process (tests/inproc.py; the test
    above runs `sim` as a real process)."""
    from inproc import run_inprocess

    env = {"MWOV_HIL_LOG_DIR": str(tmp_path / "from-env")}
    # (the shipped default's controller, whose engine the fast lane compiles anyway)
    p = run_inprocess(["mwov_hil", "sim", "-C", "nnasmc-robust", "--duration", "0.5", "--no-log"], tmp_path, env=env)
    assert p.returncode == 0 and "log:" not in p.stderr and not any(tmp_path.iterdir())
    p = run_inprocess(["mwov_hil", "sim", "-C", "nnasmc-robust", "--duration", "0.5"], tmp_path, env=env)
    assert p.returncode == 0 and len(list((tmp_path / "from-env").glob("*_case1_nnasmc-robust.mcap"))) == 1


def _cycles(t):
    c = np.zeros((len(t), len(CYCLE_FIELDS)))
    c[:, CYCLE_INDEX["t_s"]] = t
    c[:, CYCLE_INDEX["est_x"]] = 100.0  # recognisable: the estimate
    return c


def test_series_interpolates_truth_and_falls_back_to_the_estimate():
    t = np.arange(0, 1.0, 0.001)
    tt = np.arange(0.1, 0.9001, 0.01)
    truth = np.column_stack([tt, 2 * tt, -tt, np.unwrap(np.mod(5 * tt, 2 * np.pi) - np.pi)])
    pose, from_truth = pose_on_cycles(_cycles(t), truth)
    inside = (t >= 0.1 - 1e-6) & (t <= 0.9 + 1e-6)
    assert np.array_equal(from_truth, inside)
    assert np.allclose(pose[inside, 0], 2 * t[inside]) and np.allclose(pose[inside, 1], -t[inside])
    assert np.allclose(pose[inside, 2], 5 * t[inside] - np.pi + truth[0, 3] - (5 * 0.1 - np.pi))
    assert np.all(pose[~inside, 0] == 100.0)
    # truth at exactly the cycles' times (within 1 us): used as is, no interpolation
    exact = np.column_stack([t + 3e-10, t, t, t])
    pose2, ft2 = pose_on_cycles(_cycles(t), exact)
    assert ft2.all() and np.array_equal(pose2[:, 0], t)
    s = series_from_arrays(_cycles(t), None, has_nn=False)
    assert s.nn_active is None and np.all(s.pose[:, 0] == 100.0)
    assert series_from_arrays(_cycles(t), None, has_nn=True).nn_active.shape == t.shape
