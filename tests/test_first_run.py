"""The first run after an install: every compiled kernel is compiled (or loaded) before the drivers are enabled.

A kernel first met inside the 1 kHz loop compiles there for 0.3-3 s; the drivers see no command for that long
and stop on their watchdog, and the run ends in a fault (exit 3) before its second cycle. This is the README's
main job with empty caches (numba's and the generated kernels'), as on a fresh machine.
"""

import json
import os
import subprocess
import sys

import pytest

from mwov_hil.control import compiled

pytestmark = [pytest.mark.realtime, pytest.mark.slow,
              pytest.mark.skipif(not compiled.available("nnasmc-ripple"), reason="numba is not installed: no kernels")]


def test_first_run_after_install_compiles_before_the_loop(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"), MWOV_HIL_KERNEL_DIR=str(tmp_path / "kernels"))
    p = subprocess.run([sys.executable, "-m", "mwov_hil", "run", "--scenario", "case2", "--controller", "nnasmc-ripple",
                        "--duration", "3", "--json", "--log-dir", str(tmp_path / "logs"),
                        # a freeze of this VM (20-44 ms) must not end the run; a compile in the loop (>= 300 ms) does
                        "--cmd-timeout-ms", "100"],
                       capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    s = json.loads(p.stdout)
    t = s["timing"]
    assert s["stopped_by"] == "end", s["stopped_by"]
    assert t["cycles"] + t["skipped"] == 3000
    # no deadline of the loop waited for a compile
    assert t["period_error_max_us"] < 100_000, t
    # it said that it compiles, once per kernel family, before it did
    assert "compiling" in p.stderr, p.stderr[-2000:]
    # and the caches it filled are used: the second run compiles nothing
    q = subprocess.run([sys.executable, "-m", "mwov_hil", "run", "--scenario", "case2", "--controller", "nnasmc-ripple",
                        "--duration", "1", "--json", "--no-log", "--cmd-timeout-ms", "100"],
                       capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)
    assert q.returncode == 0, q.stderr[-3000:]
    assert "compiling" not in q.stderr, q.stderr[-2000:]
