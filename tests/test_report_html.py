"""`mwov-hil report`: one self-contained HTML file (no network reference), runs side by side, every section."""

from __future__ import annotations

import re
import subprocess
import sys

from mwov_hil.log.reader import load_run
from mwov_hil.log import open_run_log
from mwov_hil.log.synthetic import run_synthetic

EXE = [sys.executable, "-m", "mwov_hil"]


def _log(d, controller, mode, n=2500):
    log = open_run_log(d, "synthetic", controller, mode=mode, config={"argv": ["mwov-hil", "run"]}, attachments={})
    run_synthetic(log, n, realtime=False)
    log.set_summary({"stopped_by": "end"})
    return log.close().path


def _sim(d):
    import dataclasses

    from mwov_hil.log import log_sim_result
    from mwov_hil.scenarios import load_scenario
    from mwov_hil.sim import simulate
    from mwov_hil.sim.runner import COLS

    return log_sim_result(simulate(dataclasses.replace(load_scenario("case2"), duration_s=3.0), "pid"), d, cols=COLS)


def test_report_of_two_runs_is_self_contained_and_complete(tmp_path):
    a, b = _log(tmp_path, "nnasmc", "hil"), _sim(tmp_path)
    out = tmp_path / "r.html"
    p = subprocess.run(EXE + ["report", str(a), str(b), "-o", str(out), "--title", "two runs"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    text = out.read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:|//)""", text) and "<script" not in text
    # the one <link> is the empty icon, inline (a browser would otherwise ask the server for /favicon.ico)
    assert re.findall(r"<link[^>]*>", text) == ["<link rel=icon href='data:,'>"]
    assert text.count("data:image/png;base64,") >= 8  # figures and the timing histogram, inline
    for section in ("Runs", "Tracking metrics", "Figures", "Loop timing", "Frames and log", "Events"):
        assert f"<h2>{section}</h2>" in text
    assert "<h1>two runs</h1>" in text and a.name in text and b.name in text
    assert "nnasmc" in text and "pid" in text and "0x100" in text and "0x201" in text  # frames per CAN ID
    ra = load_run(a)
    assert f"{ra.metrics()['rms_torque_nm']:.3f}" in text  # the metric table holds analyze's numbers
    assert "run end: end" in text  # the event list, with the closing event
    # the sim's own numbers, and analyze's
    assert re.search(r"pid: max \|summary - analysis\| over 1[5-9] metrics = 0<", text)
    assert "nnasmc: the log&#x27;s summary holds no metrics to compare" in text  # (HTML-escaped)


def test_report_bad_input_is_one_line_exit_2(tmp_path):
    from inproc import cli  # report's entry point in this process (the test above runs the real process)

    p = cli("report", str(tmp_path / "missing.mcap"), "-o", str(tmp_path / "r.html"))
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "no such file" in p.stderr
    p = cli("report", str(tmp_path / "x.mcap"), "-o", str(tmp_path / "nodir" / "r.html"))
    assert p.returncode == 2 and "no such directory" in p.stderr
