"""`mwov-hil sweep`: spec errors, sampling, determinism, Parquet rows, resume, worst runs, summary."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mwov_hil.cli.main import main
from mwov_hil.sweep import Design, SweepError, load_spec, run_sweep, spec_from_mapping
from mwov_hil.sweep.design import unit_samples
from mwov_hil.sweep.summary import summarize
from mwov_hil.sweep.worker import METRIC_KEYS

PY = sys.executable

SPEC = """
[sweep]
name = "t"
base = "case2"
samples = {samples}
sampler = "{sampler}"
seed = 5
chunk = {chunk}
worst = 1

[scenario]
duration_s = {duration}

[params]
"plant.mass_scale" = {{ uniform = [0.7, 1.3] }}
"plant.friction_scale" = {{ log_uniform = [0.5, 3.0] }}
"disturbance.amplitude_nm" = {{ uniform = [5.0, 30.0] }}
"disturbance.frequency_rad_s" = {{ log_uniform = [0.5, 5.0] }}
"sensing.speed_noise_rad_s" = {{ normal = [0.01, 0.005], clip = [0.0, 0.05] }}
"sensing.delay_samples" = {{ choice = [0, 1, 2, 3] }}

{controllers}"""

#: three variants of the shipped default, whose compiled engine the fast lane compiles anyway (each other
#: controller's engine costs 20-30 s of CPU to compile cold: the plant, sensors and metrics are inlined in it)
ROBUST = """[controllers.nnasmc-robust]
gamma = { grid = [100.0, 200.0, 300.0] }
"""
#: two controllers in one sweep: their variants in order, pid's engine beside robust NNASMC's (the spec's
#: design in the fast lane; a sweep of it on both backends in the slow tier)
MIXED = """[controllers.pid]
[controllers.nnasmc-robust]
gamma = { grid = [100.0, 300.0] }
"""


def write_spec(tmp_path: Path, samples=6, sampler="lhs", chunk=4, duration=2.5, name="spec.toml",
               controllers=ROBUST) -> Path:
    p = tmp_path / name
    p.write_text(SPEC.format(samples=samples, sampler=sampler, chunk=chunk, duration=duration,
                             controllers=controllers))
    return p


def sim_rows(scenario: str, controller: str, **fields) -> list[dict]:
    """What `mwov-hil sim -s SCENARIO -C CONTROLLER` prints as --json: the study's rows (sim/study.py)."""
    from mwov_hil.sim.study import SimRequest, SimStudy

    return SimStudy(SimRequest(scenarios=[scenario], controllers=[controller], log=False, **fields)).execute().rows


@pytest.mark.parametrize(
    "text,msg",
    [
        ("[sweep]\nsamples = 0\n[controllers.pid]\n", "samples must be an integer >= 1"),
        ('[sweep]\nsampler = "grid"\n[controllers.pid]\n', "sampler must be one of"),
        ('[params]\n"plant.mass_scale" = { uniform = [2, 1] }\n[controllers.pid]\n', "needs low < high"),
        ('[params]\n"plant.mass_scale" = { gauss = [1, 2] }\n[controllers.pid]\n', "a distribution is one of"),
        ('[params]\n"plant.mass_scale" = 1.2\n[controllers.pid]\n', "fixed values go in [scenario]"),
        ('[params]\n"plant.bogus" = { uniform = [0, 1] }\n[controllers.pid]\n', "unknown key(s) in [plant]"),
        ('[params]\n"wheels.x" = { uniform = [0, 1] }\n[controllers.pid]\n', "unknown top-level key"),
        ("[controllers.adrc9]\n", "unknown controller 'adrc9'"),
        ("[controllers.pid]\nkq = 3.0\n", "bad parameters for controller 'pid'"),
        ('[sweep]\nbase = "nowhere"\n[controllers.pid]\n', "neither a built-in"),
        ("[sweep]\n", "at least one [controllers.NAME]"),
        (
            '[params]\n"sensing.delay_samples" = { uniform = [0, 3] }\n[controllers.pid]\n',
            "delay_samples must be an integer",
        ),
    ],
)
def test_bad_spec_is_one_line_error_exit_2(tmp_path, capsys, text, msg):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(SweepError, match=None) as e:
        load_spec(p)
    assert msg in str(e.value) and "\n" not in str(e.value)
    assert main(["sweep", str(p), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0]


def test_samplers_are_seeded_and_lhs_stratifies():
    for s in ("random", "lhs", "sobol"):
        a, b = unit_samples(64, 3, s, 7, 0), unit_samples(64, 3, s, 7, 0)
        assert np.array_equal(a, b) and not np.array_equal(a, unit_samples(64, 3, s, 8, 0))
        assert a.shape == (64, 3) and ((a >= 0) & (a < 1)).all()
    lhs = unit_samples(50, 4, "lhs", 1, 0)
    for d in range(4):  # one point in each of the 50 strata of every dimension
        assert sorted(np.floor(lhs[:, d] * 50).astype(int)) == list(range(50))


def test_distributions_map_to_their_ranges(tmp_path):
    spec = load_spec(write_spec(tmp_path, samples=200, sampler="random", controllers=MIXED))
    d = Design(spec)
    vals = {k: np.array([d.point_params(p)[k] for p in range(d.points)]) for k in d.point_params(0)}
    assert vals["plant.mass_scale"].min() >= 0.7 and vals["plant.mass_scale"].max() <= 1.3
    f = vals["disturbance.frequency_rad_s"]
    assert f.min() >= 0.5 and f.max() <= 5.0 and np.median(f) < 2.0  # log-uniform: median sqrt(0.5*5) = 1.6
    assert set(vals["sensing.delay_samples"].tolist()) == {0, 1, 2, 3}
    n = vals["sensing.speed_noise_rad_s"]
    assert n.min() >= 0.0 and abs(np.median(n) - 0.01) < 0.002
    assert spec.total_runs == 200 * 3 and [d.label(v) for v in range(3)] == [
        "pid", "nnasmc-robust[gamma=100]", "nnasmc-robust[gamma=300]"]


def test_rows_carry_every_sampled_value_and_every_sim_metric(tmp_path):
    spec = load_spec(write_spec(tmp_path, samples=3, chunk=2))
    st = run_sweep(spec, tmp_path / "out", workers=1)
    assert (st.total_runs, st.computed_runs, st.resumed_runs) == (9, 9, 0)
    t = pq.read_table(tmp_path / "out" / "runs.parquet")
    assert t.num_rows == 9 and sorted(t.column("run_id").to_pylist()) == list(range(9))
    for k in ("plant.mass_scale", "disturbance.frequency_rad_s", "sensing.delay_samples", "gain.gamma", "seed"):
        assert k in t.column_names
    row = sim_rows("case2", "nnasmc-robust", duration_s=0.01)[0]
    sim_keys = set(row) - {"scenario", "plant", "outer", "controller"}
    assert sim_keys == set(METRIC_KEYS) and sim_keys <= set(t.column_names)


def test_same_results_whatever_the_chunking_and_the_worker_count(tmp_path):
    a = load_spec(write_spec(tmp_path, samples=5, chunk=5, name="a.toml"))
    b = load_spec(write_spec(tmp_path, samples=5, chunk=2, name="b.toml"))
    run_sweep(a, tmp_path / "a", workers=1)
    run_sweep(b, tmp_path / "b", workers=2)
    ta = pq.read_table(tmp_path / "a" / "runs.parquet").sort_by("run_id")
    tb = pq.read_table(tmp_path / "b" / "runs.parquet").sort_by("run_id")
    assert ta.equals(tb)


@pytest.mark.parametrize("duration,controllers", [(0.6, ROBUST), pytest.param(2.2, MIXED, marks=pytest.mark.slow)],
                         ids=["0.6", "2.2"])
def test_numpy_and_compiled_backends_give_the_same_sweep(tmp_path, duration, controllers):
    """Bit for bit: same trajectories and the metric sums accumulated in the same order. (Each member of a
    batch on either backend is the single run bit for bit, over 2.5 s: tests/test_batch_equivalence.py;
    here the sweep's rows: the fast lane's 0.6 s runs cost a fifth of the numpy engine's time; the slow
    tier's sweep has pid beside robust NNASMC.)"""
    from mwov_hil.control.batch.jit import HAVE_NUMBA

    if not HAVE_NUMBA:
        pytest.skip("numba is not installed (pip install -e '.[sweep]')")
    spec = load_spec(write_spec(tmp_path, samples=3, chunk=3, duration=duration, controllers=controllers))
    run_sweep(spec, tmp_path / "n", workers=1, backend="numpy")
    run_sweep(spec, tmp_path / "c", workers=1, backend="compiled")
    tn = pq.read_table(tmp_path / "n" / "runs.parquet").sort_by("run_id")
    tc = pq.read_table(tmp_path / "c" / "runs.parquet").sort_by("run_id")
    assert tn.equals(tc)


def test_interrupted_sweep_resumes_without_recomputing(tmp_path):
    """A real interruption: the sweep process is killed (SIGKILL) after some chunks, then run again."""
    spec_path = write_spec(tmp_path, samples=6, chunk=3, duration=1.0)  # a chunk: ~3000 steps on numpy
    out = tmp_path / "out"
    cmd = [PY, "-m", "mwov_hil", "sweep", str(spec_path), "-o", str(out), "-j", "1", "--backend", "numpy",
           "--no-plots", "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    parts = out / "parts"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and len(list(parts.glob("c-*.parquet")) if parts.exists() else []) < 2:
        time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in parts.glob("c-*.parquet")}
    total_chunks = 3 * 2
    assert 2 <= len(first) < total_chunks, "the sweep must be cut off part-way"
    assert not (out / "runs.parquet").exists()
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    st = json.loads(res.stdout)["stats"]
    assert f"{len(first)} chunk(s) already done" in res.stderr
    assert st["resumed_runs"] == 3 * len(first) and st["computed_runs"] == 18 - 3 * len(first)
    assert st["chunks"] == total_chunks - len(first)
    for name, key in first.items():  # never rewritten
        p = parts / name
        assert (p.stat().st_ino, p.stat().st_mtime_ns) == key
    t = pq.read_table(out / "runs.parquet").sort_by("run_id")
    assert t.column("run_id").to_pylist() == list(range(18))
    # and the numbers are those of an uninterrupted sweep
    ref = tmp_path / "ref"  # (the backends agree bit for bit, see above; auto is the fast one)
    run_sweep(load_spec(spec_path), ref, workers=1)
    assert t.equals(pq.read_table(ref / "runs.parquet").sort_by("run_id"))
    # a finished sweep run again computes nothing (in this process: the command's resume was shown above)
    again = run_sweep(load_spec(spec_path), out, workers=1, backend="numpy")
    assert (again.computed_runs, again.resumed_runs) == (0, 18)


def test_other_sweep_in_the_directory_is_refused(tmp_path, capsys):
    run_sweep(load_spec(write_spec(tmp_path, samples=1, name="a.toml")), tmp_path / "o", workers=1)
    other = write_spec(tmp_path, samples=2, name="b.toml")
    assert main(["sweep", str(other), "-o", str(tmp_path / "o"), "--no-plots"]) == 2
    assert "holds another sweep" in capsys.readouterr().err


def test_worst_runs_are_scenarios_that_sim_reproduces_exactly(tmp_path):
    spec_path = write_spec(tmp_path, samples=4, chunk=4, duration=2.5)
    out = tmp_path / "out"
    assert main(["sweep", str(spec_path), "-o", str(out), "-j", "1"]) == 0
    worst = sorted((out / "worst").glob("*.toml"))
    assert len(worst) == 3  # one per variant
    rows = {r["run_id"]: r for r in pq.read_table(out / "runs.parquet").to_pylist()}
    for w in worst:
        rid = int(w.stem.rsplit("run", 1)[1])
        row = rows[rid]
        got = sim_rows(str(w), row["controller"])[0]
        for k in METRIC_KEYS:
            v = row[k]
            assert got[k] == (pytest.approx(v, rel=1e-9, abs=1e-12) if isinstance(v, float) else v), (w.name, k)
        # it is the worst of its variant
        same = [r["rmse_pos_m"] for r in rows.values() if r["variant"] == row["variant"]]
        assert row["rmse_pos_m"] == max(same)
    for p in (out / "plots").glob("*.png"):
        assert 5_000 < p.stat().st_size < 300_000
    assert {p.name for p in (out / "plots").glob("*.png")} == {"rmse_cdf.png", "rmse_vs_params.png",
                                                              "gain_map_nnasmc-robust.png"}
    assert "robust winner" in (out / "summary.md").read_text()


def test_summary_counts_diverged_as_infinite_and_picks_the_lowest_p95():
    import pyarrow as pa

    n = 40
    rows = []
    for v, base, div in (("a", 0.01, 0), ("b", 0.005, 3), ("c", 0.02, 0)):
        for i in range(n):
            rows.append({"variant": v, "controller": v, "rmse_pos_m": base * (1 + i / n), "max_pos_m": 2 * base,
                         "rms_torque_nm": 1.0, "chattering_nm": 0.1, "diverged": i < div})
    s = {r["variant"]: r for r in summarize(pa.Table.from_pylist(rows))}
    assert s["b"]["diverged"] == 3 and math.isinf(s["b"]["p95_m"])  # 3 of 40 > 5 %: p95 is a divergence
    assert s["a"]["winner"] and not s["b"]["winner"] and not s["c"]["winner"]
    assert s["a"]["median_m"] == pytest.approx(0.01 * (1 + 19 / n))
    assert s["b"]["worst_m"] == pytest.approx(0.005 * (1 + 39 / n))


def test_progress_bar_shows_rate_and_time_left():
    import io

    from mwov_hil.cli.common import Progress

    buf = io.StringIO()
    bar = Progress(100, delay_s=0.0, stream=buf, force=True, rate_unit="runs")
    bar.start_at(20)
    time.sleep(0.05)
    bar.update(60)
    line = buf.getvalue()
    assert "60/100 runs" in line and "/min" in line and "left" in line


def test_spec_digest_ignores_formatting_but_not_meaning(tmp_path):
    a = load_spec(write_spec(tmp_path, name="a.toml"))
    b = spec_from_mapping({**__import__("tomllib").loads((tmp_path / "a.toml").read_text())})
    assert a.digest() == b.digest()
    c = load_spec(write_spec(tmp_path, samples=7, name="c.toml"))
    assert c.digest() != a.digest()


def test_docs_sweep_specs_load():
    root = Path(__file__).resolve().parent.parent / "docs" / "sweeps"
    files = sorted(root.glob("*.toml"))
    assert files, "docs/sweeps/*.toml: the committed study specs"
    for f in files:
        s = load_spec(f)
        assert s.total_runs > 0
    assert os.path.exists(root.parent / "sweeps.md")


@pytest.mark.slow  # two 30 s runs: a documented figure (the study's worst runs, docs/sweeps.md)
@pytest.mark.parametrize("name,controller", [("nnasmc-robust-worst1-run7869.toml", "nnasmc-robust"),
                                             ("pid-worst1-run1869.toml", "pid")])
def test_committed_worst_runs_of_the_study_reproduce(name, controller):
    """docs/sweeps/worst/*.toml came out of the study's Parquet; sim gives the RMSE in their header."""
    import re

    path = Path(__file__).resolve().parent.parent / "docs" / "sweeps" / "worst" / name
    m = re.search(r"position RMSE ([0-9.e-]+) m, max error ([0-9.e-]+) m", path.read_text())
    assert m
    got = sim_rows(str(path), controller)[0]
    assert got["rmse_pos_m"] == pytest.approx(float(m.group(1)), rel=1e-9)
    assert got["max_pos_m"] == pytest.approx(float(m.group(2)), rel=1e-9)
