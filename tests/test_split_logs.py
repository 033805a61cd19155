"""Runs of any length: split logs read as one run, streaming analysis equals the batch one,
a torn or missing part costs that part only, and `run` accepts a day-long run with its estimate.

Real subprocess runs through the CLI (embedded loopback bus, the plant emulator and the log writer as
child processes, lockstep so the runs are deterministic), real MCAP parts read back by a real reader."""

from __future__ import annotations

import filecmp
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mwov_hil.analysis.export import CycleExporter, export_cycles
from mwov_hil.log.reader import load_run
from mwov_hil.log.reader import scan_run
from mwov_hil.log import channels as ch
from mwov_hil.log import metadata as md
from mwov_hil.log.mcap_read import (
    check_file,
    read_metadata,
    read_summary,
    read_topics,
    topic_counts,
)
from mwov_hil.log.parts import SplitPolicy, resolve_run
from mwov_hil.records import CYCLE_INDEX as C
from mwov_hil.runtime.request import LogSection, RunRequest
from mwov_hil.runtime.run import HilRun

EXE = [sys.executable, "-m", "mwov_hil"]
METRICS = ("rmse_pos_m", "rmse_x_m", "rmse_y_m", "rmse_phi_rad", "max_pos_m", "max_phi_rad", "rmse_pos_all_m",
           "max_pos_all_m", "rmse_wheel_rad_s", "rms_torque_nm", "chattering_nm", "nn_activity")


def _run(log_dir: Path, duration_s: float, expect: int = 0, **log: float) -> tuple[dict, Path, str]:
    """A lockstep case2 run (the embedded bus, the emulator a child process) through HilRun, as `run`
    does it: (summary, the log's path, the lines the run said)."""
    req = RunRequest(scenario="case2", lockstep=True, duration_s=duration_s,
                     log=LogSection(directory=log_dir, **log), argv=["mwov-hil", "run"])
    out = HilRun(req).execute()
    assert out.exit_code == expect, (out.failure, out.events[-5:])
    assert out.summary is not None and out.log is not None and out.log.ok, out.log
    return out.summary, out.log.path, "\n".join(text for _, text in out.events)


def _cli(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(EXE + args, capture_output=True, text=True, timeout=600, check=False)


@pytest.fixture(scope="module")
def split_run(tmp_path_factory):
    """6 s of lockstep in parts of 1.5 s (0.025 min): four parts."""
    d = tmp_path_factory.mktemp("split")
    summary, run_dir, err = _run(d, 6.0, split_minutes=0.025)
    return summary, run_dir, err


def _close(a, b) -> bool:
    if a is None or b is None or isinstance(a, (bool, str)):
        return a == b
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9)


@pytest.mark.slow
def test_split_run_is_a_directory_of_valid_indexed_parts(split_run):
    summary, run_dir, err = split_run
    assert run_dir.is_dir() and "memory: controller" in err
    parts = sorted(run_dir.glob("*.part*.mcap"))
    assert [p.name for p in parts] == [f"{run_dir.name}.part{i:04d}.mcap" for i in range(1, 5)]
    idx = json.loads((run_dir / f"{run_dir.name}.parts.json").read_text())
    assert idx["complete"] is True and idx["stopped_by"] == "end" and len(idx["parts"]) == 4
    total_cycles = 0
    prev_last = None
    for i, p in enumerate(parts, start=1):
        check_file(p)  # footer present
        s = read_summary(p)
        assert s is not None and s.chunk_indexes and s.statistics is not None  # indexed
        meta = {k: md.decode(v) for k, v in read_metadata(p).items()}
        assert {"run", "config", "versions", "git", "part"} <= set(meta)
        assert meta["part"]["index"] == i and meta["part"]["previous"] == (parts[i - 2].name if i > 1 else None)
        assert ("summary" in meta) == (i == 4)  # the run's summary is in the last part only
        c = read_topics(p, [ch.CONTROL, ch.WHEELS_FEEDBACK])
        k = load_run(p, events=False, whole_run=False).cycles[:, C["cycle"]]
        # a part is a whole number of cycles: 1.5 s each, the cycle numbers follow on from the last part
        assert len(k) == 1500 and (prev_last is None or k[0] == prev_last + 1) and np.all(np.diff(k) == 1)
        assert len(c[ch.WHEELS_FEEDBACK]) == len(c[ch.CONTROL])  # each cycle's feedback in its own part
        assert idx["parts"][i - 1]["file"] == p.name and idx["parts"][i - 1]["state"] == "closed"
        prev_last = k[-1]
        total_cycles += len(k)
    assert total_cycles == summary["timing"]["cycles"] == 6000


@pytest.mark.slow
def test_every_command_takes_the_split_run_as_one(split_run, tmp_path):
    summary, run_dir, _ = split_run
    first = min(run_dir.glob("*.part*.mcap"))
    index = run_dir / f"{run_dir.name}.parts.json"
    reps = []
    for arg in (run_dir, index, first):
        a = _cli(["analyze", "--json", str(arg)])
        assert a.returncode == 0, a.stderr
        reps.append(json.loads(a.stdout)[0])
    for rep in reps:
        assert rep["parts"]["read"] == 4 and rep["timing"]["cycles"] == 6000
        for k in METRICS:  # the streaming analysis of the parts = the run's own streaming summary
            assert _close(summary[k], rep["metrics"][k]), (k, summary[k], rep["metrics"][k])
        for k in ("lateness_p99_us", "compute_p50_us", "compute_p99_us", "compute_max_us"):
            assert _close(summary["timing"][k], rep["timing"][k]), k
    r = _cli(["replay", str(run_dir)])
    assert r.returncode == 0 and "every torque identical" in r.stdout, r.stdout + r.stderr
    out = tmp_path / "frames.log"
    e = _cli(["export", "--candump", str(out), str(run_dir)])
    assert e.returncode == 0, e.stderr
    assert len(out.read_text().splitlines()) == sum(
        topic_counts(read_summary(p))[t] for p in run_dir.glob("*.part*.mcap") for t in (ch.CAN_TX, ch.CAN_RX))
    v = _cli(["view", str(run_dir), "--save", str(tmp_path / "r.rrd")])
    assert v.returncode == 0 and (tmp_path / "r.rrd").stat().st_size > 0, v.stderr
    h = _cli(["report", str(run_dir), "-o", str(tmp_path / "r.html")])
    assert h.returncode == 0, h.stderr
    assert "Tracking metrics" in (tmp_path / "r.html").read_text()
    # load_run of the directory: the whole run's arrays, the same as the streaming pass saw
    full = load_run(run_dir)
    assert len(full.cycles) == 6000 and np.all(np.diff(full.cycles[:, C["cycle"]]) == 1)


@pytest.mark.slow
def test_a_torn_middle_part_costs_that_part_only(split_run, tmp_path):
    _, run_dir, _ = split_run
    d = tmp_path / run_dir.name
    d.mkdir()
    for p in run_dir.iterdir():
        (d / p.name).write_bytes(p.read_bytes())
    torn = d / f"{d.name}.part0002.mcap"
    os.truncate(torn, torn.stat().st_size // 2)  # the writer killed mid-part (no footer)
    a = _cli(["analyze", "--json", str(d)])
    assert a.returncode == 0, a.stderr
    rep = json.loads(a.stdout)[0]
    assert rep["parts"]["read"] == 3 and rep["timing"]["cycles"] == 4500
    assert [f["readable"] for f in rep["parts"]["files"]] == [True, False, True, True]
    (line,) = rep["problems"]
    assert "part 2 of 4" in line and "truncated MCAP" in line and "t = 1.500..2.999 s" in line and "recover" in line
    txt = _cli(["analyze", str(d)])
    assert "split run, 3 of 4 parts read" in txt.stdout and "part 2 of 4" in txt.stdout
    # the whole-run counters the run logged are labelled as such beside the tables of the parts read
    assert f"{d.name}: the run's logged summary (whole run; the tables above: the parts read): " in txt.stdout
    # the report reads the other three and warns once about the torn one (it used to print it twice)
    rp = _cli(["report", str(d), "-o", str(tmp_path / "report.html")])
    assert rp.returncode == 0, rp.stderr
    assert rp.stderr.count("part 2 of 4") == 1 and "warning:" in rp.stderr, rp.stderr
    for i in (1, 3, 4):  # the others are intact, each on its own too
        p = d / f"{d.name}.part{i:04d}.mcap"
        check_file(p)
        assert filecmp.cmp(p, run_dir / p.name, shallow=False)
        assert len(load_run(p, events=False, whole_run=False).cycles) == 1500
    # replay stops at the gap (the controller's state depends on every cycle) and says so
    r = _cli(["replay", str(d)])
    assert r.returncode == 1 and "unreadable part" in r.stderr and "replayed 1500 of 1500" in r.stdout, r.stderr
    # recover rewrites the torn part next to itself; the readers then use the copy
    rc = _cli(["recover", str(d)])
    assert rc.returncode == 0 and "1 part(s) recovered" in rc.stderr, rc.stderr
    rep2 = json.loads(_cli(["analyze", "--json", str(d)]).stdout)[0]
    assert rep2["parts"]["read"] == 4 and 4500 < rep2["timing"]["cycles"] < 6000
    assert "recovered copy" in rep2["problems"][0]
    # a missing part: the same, the others say so
    torn.unlink()
    (d / f"{d.name}.part0002.recovered.mcap").unlink()
    rep3 = json.loads(_cli(["analyze", "--json", str(d)]).stdout)[0]
    assert rep3["parts"]["read"] == 3 and "missing" in rep3["problems"][0]


@pytest.mark.slow
def test_split_by_size(tmp_path):
    summary, run_dir, _ = _run(tmp_path, 4.0, split_mb=0.5)
    parts = sorted(run_dir.glob("*.part*.mcap"))
    assert len(parts) >= 3
    from mcap.reader import make_reader

    for p in parts[:-1]:  # rolled at the first cycle boundary after 0.5 MB
        assert p.stat().st_size >= 0.5e6, (p.name, p.stat().st_size)
        with open(p, "rb") as f:
            starts = sorted(ci.chunk_start_offset for ci in make_reader(f).get_summary().chunk_indexes)
        # The size counts closed chunks, and the writer closes one per drain (50 ms of wall clock: a lockstep run
        # goes faster than real time, and a loaded machine makes a drain late and large), so a part can end a whole
        # drain past 0.5 MB. What holds: the part rolled once its chunks reached 0.5 MB, with at most the rest of
        # that cycle in one more chunk after them.
        assert sum(1 for x in starts if x >= 0.5e6) <= 1, (p.name, p.stat().st_size, starts)
    rep = json.loads(_cli(["analyze", "--json", str(run_dir)]).stdout)[0]
    assert rep["timing"]["cycles"] == summary["timing"]["cycles"] == 4000


def _here(args: list[str], cwd) -> subprocess.CompletedProcess:
    """A refusal (it ends before any bus, child or file): the entry point in this process (tests/inproc.py)."""
    from inproc import cli

    return cli(*args, cwd=cwd)


def test_split_flags_are_checked(tmp_path):
    for args, text in ((["--split-minutes", "0"], "--split-minutes must be"),
                       (["--split-mb", "nan"], "--split-mb must be"),
                       (["--split-minutes", "1", "--no-log"], "cannot be combined with --no-log")):
        p = _here(["run", "--duration", "1"] + args, tmp_path)
        assert p.returncode == 2 and text in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    with pytest.raises(ValueError):
        SplitPolicy(minutes=-1)


def test_a_day_long_run_is_accepted_and_its_estimate_printed(tmp_path):
    """`run --duration 86400` starts (the estimate printed: constant memory, the log on disk); stopped
    after a few seconds with SIGINT like a user would, it ends with a readable log. Its log would take
    ~49 GB: where the disk has less, the run is rightly refused (that refusal is the next test)."""
    import shutil

    from mwov_hil.runtime.resources import LOG_BYTES_PER_CYCLE

    need, free = 86_400_000 * LOG_BYTES_PER_CYCLE, shutil.disk_usage(tmp_path).free
    if free < need:
        pytest.skip(f"a day-long run's log needs ~{need / 1e9:.0f} GB; {tmp_path} has {free / 1e9:.1f} GB free")
    p = subprocess.Popen(
        EXE
        + [
            "run",
            "--scenario",
            "case2",
            "--lockstep",
            "--duration",
            "86400",
            "--split-minutes",
            "60",
            "--log-dir",
            str(tmp_path),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(p.stderr), daemon=True)  # type: ignore[arg-type]
    reader.start()
    try:  # until the loop runs (a loaded machine takes long to start the emulator: no fixed sleep)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not any("drivers enabled" in ln for ln in lines):
            time.sleep(0.2)
        time.sleep(1)
        p.send_signal(signal.SIGINT)
        p.wait(120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    reader.join(10)
    err = "".join(lines)
    assert p.returncode == 128 + signal.SIGINT, err[-2000:]
    line = next(ln for ln in err.splitlines() if "memory: controller" in ln)
    assert "constant in the run's length" in line and "GB on disk" in line and "parts of up to 60 min" in line
    rp = resolve_run(next(tmp_path.glob("*/")))
    assert not rp.problems and len(rp.readable) == 1
    assert scan_run(rp.directory).summary["stopped_by"] == "signal"


def test_a_log_that_cannot_fit_on_its_disk_is_refused(tmp_path):
    p = _here(["run", "--duration", "1e7", "--log-dir", str(tmp_path / "logs")], tmp_path)  # 115 days: ~5.7 TB
    assert p.returncode == 2 and "GB free" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert not list(tmp_path.iterdir())  # refused before anything was created (no logs/, nothing in the cwd)


@pytest.mark.slow
def test_streaming_pass_equals_the_full_load(tmp_path):
    """scan_run (one pass, bounded memory) gives load_run's arrays and the batch metrics; decimated rows
    are every stride-th row; the streaming CSV export is byte for byte the full-load export."""
    _, log, _ = _run(tmp_path, 20.0)
    full = load_run(log)
    s = scan_run(log, keep_rows=None)
    assert np.array_equal(full.cycles, s.cycles) and np.array_equal(full.truth, s.truth)
    assert np.array_equal(full.cycle_log_ns, s.cycle_log_ns) and np.array_equal(full.truth_log_ns, s.truth_log_ns)
    assert full.counts == s.counts and full.metadata == s.metadata and len(full.events) == len(s.events)
    batch = full.accumulate()
    streamed = scan_run(log).stats
    for k in METRICS:
        assert _close(batch["metrics"][k], streamed["metrics"][k]), k
    assert batch["timing"]["compute_p99_us"] == streamed["timing"]["compute_p99_us"]
    d = scan_run(log, keep_rows=3000)
    assert len(d.cycles) <= 3000 and np.array_equal(d.cycles, full.cycles[::d.stride])
    assert d.kept_pose is not None and len(d.kept_pose[0]) == len(d.cycles)
    a = export_cycles(full, tmp_path / "old", "csv")
    ex = CycleExporter(tmp_path / "new", log.stem, "csv")
    scan_run(log, on_resolved=ex)
    assert filecmp.cmp(a, ex.close(), shallow=False)


def test_decimated_rows_own_their_memory():
    """analyze --plot keeps every stride-th row (stream._Keep): the kept rows must be copies, not strided views
    of the reader's batches (a view keeps its whole 16,384-row batch alive: a 35-minute run peaked at 528 MB
    instead of 266 MB, and the pinned memory grew with the stride, i.e. with the run's length)."""
    from mwov_hil.log.stream import _Keep

    k = _Keep(1000, 3)
    stream = np.arange(100 * 16384 * 3, dtype=float).reshape(-1, 3)
    for i in range(0, len(stream), 16384):
        k.add(stream[i:i + 16384])
    assert k.stride > 1 and 500 <= k.n <= 1000
    assert all(p.base is None for p in k.parts)  # each part owns its rows
    assert np.array_equal(k.array(), stream[::k.stride])
