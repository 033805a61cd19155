"""`mwov-hil sim` end to end: the table and figures through the real console script (a `python -m
mwov_hil` process); the JSON and the bad-input answers through the same entry point in this process
(tests/inproc.py: exit code, stdout and stderr as a subprocess gives them, without an interpreter's
start-up each; test_bad_input keeps one true subprocess per command and class)."""

import json
import subprocess
import sys

import pytest
from inproc import cli

EXE = [sys.executable, "-m", "mwov_hil"]


def sh(*args, **kw):
    return subprocess.run(EXE + list(args), capture_output=True, text=True, timeout=300, **kw)


def test_sim_json_has_the_documented_keys_and_values():
    p = cli(
        "sim",
        "--scenario",
        "case2",
        "--controller",
        "pid,nnasmc-robust",
        "--plant",
        "paper,mismatch",
        "--duration",
        "4",
        "--json",
        # the reference loop (the same numbers bit for bit: test_sim_backends): pid's compiled engine is not the
        # subject here and costs ~25 s of CPU to compile on a new machine (the scalar run: ~0.1 s)
        "--backend",
        "scalar",
    )
    assert p.returncode == 0, p.stderr
    rows = json.loads(p.stdout)
    assert [(r["plant"], r["controller"]) for r in rows] == [
        ("paper", "pid"),
        ("paper", "nnasmc-robust"),
        ("mismatch", "pid"),
        ("mismatch", "nnasmc-robust"),
    ]
    for r in rows:
        for k in ("scenario", "plant", "controller", "rmse_pos_m", "rmse_phi_rad", "max_pos_m", "rmse_wheel_rad_s",
                  "rms_torque_nm", "chattering_nm", "nn_activity", "diverged"):
            assert k in r
        assert r["scenario"] == "case2" and r["diverged"] is False and 0 < r["rmse_pos_m"] < 0.2
    assert rows[0]["nn_activity"] is None and 0.0 <= rows[1]["nn_activity"] <= 1.0


def test_sim_table_and_plots(tmp_path):
    p = sh(
        "sim", "--scenario", "case1", "--controller", "pid,nnasmc-robust", "--duration", "3", "--plot", str(tmp_path),
        "--backend", "scalar",  # (the figures, not the compiled engine, are the subject: see above)
    )
    assert p.returncode == 0, p.stderr
    assert "nnasmc-robust" in p.stdout and "RMSE pos m" in p.stdout
    # the paper's Figs 6-9 (9a: vehicle speed), plus torques and internals; PNG at 200 dpi and PDF
    names = ("fig8_errors", "fig9a_speed", "fig9b_wheels", "fig7_tracking", "fig6_xy", "internals", "torques")
    pngs = sorted(x.name for x in tmp_path.glob("*.png"))
    assert pngs == sorted(f"case1_paper_{k}.png" for k in names)
    assert sorted(x.name for x in tmp_path.glob("*.pdf")) == sorted(f"case1_paper_{k}.pdf" for k in names)
    assert all((tmp_path / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in pngs)
    assert all((tmp_path / n.replace(".png", ".pdf")).read_bytes()[:5] == b"%PDF-" for n in pngs)
    from PIL import Image

    for n in pngs:  # 200 dpi, as the file says and as its size shows (the figures are >= 5.5 in wide)
        with Image.open(tmp_path / n) as im:
            assert round(im.info["dpi"][0]) >= 200 and im.size[0] >= 1100 and im.size[1] >= 1000, (n, im.size, im.info)


@pytest.mark.parametrize(
    "args, match",
    [
        (["--scenario", "case9"], "unknown scenario 'case9'"),
        (["--controller", "lqr"], "unknown controller 'lqr'"),
        (["--plant", "moon"], "unknown plant 'moon'"),
        (["--rate", "0"], "--rate must be > 0"),
        (["--rate", "-5"], "--rate must be > 0"),
        (["--duration", "0"], "--duration must be > 0"),
        (["--rate", "abc"], "invalid float value"),
    ],
)
def test_sim_bad_input_is_one_line_and_exit_2(args, match):
    p = cli("sim", *args)
    assert p.returncode == 2
    assert match in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_sim_bad_toml_exit_2(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("rate_hz = [")
    p = cli("sim", "--scenario", str(f))
    assert p.returncode == 2 and "not valid TOML" in p.stderr and len(p.stderr.strip().splitlines()) == 1
