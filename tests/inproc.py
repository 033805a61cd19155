"""Run a command's entry point (`mwov_hil.cli.main.main`, `plant_emulator.cli.main`) inside the test
process, as `python -m ...` would, and give back what a subprocess would: exit code, stdout, stderr.

Bad-input cases end before any bus, thread or child is started, so they need no interpreter of their
own; starting ~150 interpreters was most of the fast lane's time. Output is captured at the file
descriptors too (a library that writes to fd 2 directly is seen), the working directory and the
environment are the case's own, and the signal handlers a command installs are put back afterwards.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextlib.contextmanager
def _captured_fds() -> Iterator[list[str]]:
    out: list[str] = ["", ""]
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    files = [tempfile.TemporaryFile(), tempfile.TemporaryFile()]
    try:
        os.dup2(files[0].fileno(), 1)
        os.dup2(files[1].fileno(), 2)
        yield out
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for i, f in enumerate(files):
            f.seek(0)
            out[i] = f.read().decode(errors="replace")
            f.close()
        for fd in saved:
            os.close(fd)


def run_inprocess(argv: list[str], cwd: Path | str, env: dict[str, str] | None = None,
                  unset: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    """`argv` as after `python -m`: ["mwov_hil", "run", ...] or ["plant_emulator", ...]."""
    if argv[0] == "mwov_hil":
        from mwov_hil.cli.main import main
    elif argv[0] == "plant_emulator":
        from plant_emulator.cli import main
    else:
        raise ValueError(f"no in-process entry point for {argv[0]!r}")
    old_env = dict(os.environ)
    old_cwd = os.getcwd()
    old_handlers = {s: signal.getsignal(s) for s in _SIGNALS}
    old_streams = sys.stdout, sys.stderr, sys.stdin
    py_out, py_err = io.StringIO(), io.StringIO()
    try:
        os.environ.update(env or {})
        for k in unset:
            os.environ.pop(k, None)
        os.chdir(cwd)
        with _captured_fds() as fd_text:
            sys.stdout, sys.stderr, sys.stdin = py_out, py_err, io.StringIO()
            try:
                code = main(argv[1:])
            except SystemExit as e:  # argparse: --help, bad flags
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
                if not isinstance(e.code, int | None):
                    print(e.code, file=sys.stderr)
            finally:
                sys.stdout, sys.stderr, sys.stdin = old_streams
    finally:
        os.chdir(old_cwd)
        os.environ.clear()
        os.environ.update(old_env)
        for s, h in old_handlers.items():
            if h is not None:
                signal.signal(s, h)
    return subprocess.CompletedProcess(argv, int(code or 0), fd_text[0] + py_out.getvalue(),
                                       fd_text[1] + py_err.getvalue())


def cli(*args: str, cwd: Path | str | None = None) -> subprocess.CompletedProcess:
    """`python -m mwov_hil ARGS` through `main()` in this process (see run_inprocess), in `cwd` or a scratch
    directory: for tests of what a command does, where the interpreter's start-up is not the subject (each
    command keeps at least one test through a real `python -m mwov_hil` process)."""
    if cwd is not None:
        return run_inprocess(["mwov_hil", *args], cwd)
    with tempfile.TemporaryDirectory(prefix="cli-") as d:
        return run_inprocess(["mwov_hil", *args], d)
