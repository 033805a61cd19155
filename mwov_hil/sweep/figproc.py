"""The sweep's figures drawn by a process forked before the compiled engines load (Linux).

Why: importing matplotlib costs ~0.5 s of CPU, which the command paid on one core after the last
chunk, with the other core idle. The figure process is forked once the spec is read and the store
opened (pyarrow is imported by then); it imports matplotlib and the plotting code while the parent
loads the compiled engines on the other core, then waits. Once the runs are combined, the parent
sends it the runs table and the summary (send) and writes the worst runs meanwhile; the figure
process draws the same figures with the same function (`plots.write_plots`), into the same files.
Without fork (not Linux) the parent draws them.

The process ignores SIGINT (the parent, which gets the Ctrl-C, ends it) and ends when the parent
sends None or its pipe closes.
"""

from __future__ import annotations

import multiprocessing
import signal
import sys
from pathlib import Path
from typing import Any, NoReturn

from mwov_hil.sweep.spec import SweepError, SweepSpec


def _warm() -> None:
    """What the first figure of a fresh interpreter pays before drawing: matplotlib's import (a warm-up
    draw was measured too: it cost ~0.2 s of CPU to save less than half of that at the draw)."""
    from mwov_hil.sweep.plots import _plt

    _plt()


def _serve(conn: Any) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for sig in (signal.SIGTERM, signal.SIGHUP):  # not the parent's handlers (cli/main.py raises on them)
        signal.signal(sig, signal.SIG_DFL)
    try:
        _warm()
    except Exception:  # drawing will raise the same thing, where the parent sees it
        pass
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if job is None:
            return
        table, spec, summary, plots_dir = job
        try:
            from mwov_hil.sweep.plots import write_plots

            res: tuple[str, Any] = ("ok", write_plots(table, summary, spec, plots_dir))
        except Exception as e:
            res = ("error", e)
        try:
            conn.send(res)
        except Exception as e:  # an exception that does not pickle
            conn.send(("error", RuntimeError(f"{type(res[1]).__name__}: {res[1]} ({e})")))


class FigureProcess:
    """The figure process of one command: start() early, draw() once the store is combined, close()
    in a finally."""

    def __init__(self, proc: Any, conn: Any) -> None:
        self._proc = proc
        self._conn = conn

    @classmethod
    def start(cls) -> FigureProcess | None:
        """Fork it, or None where fork is not safe (not Linux): then plots.write_plots in the parent."""
        if not sys.platform.startswith("linux") or "fork" not in multiprocessing.get_all_start_methods():
            return None
        ctx = multiprocessing.get_context("fork")
        here, there = ctx.Pipe()
        p = ctx.Process(target=_serve, args=(there,), daemon=True, name="mwov-sweep-figures")
        p.start()
        there.close()
        return cls(p, here)

    def send(self, table: Any, spec: SweepSpec, summary: list[dict[str, Any]], plots_dir: Path) -> None:
        """Start drawing the figures of the runs `table` (pyarrow, the store's) into plots_dir."""
        try:
            self._conn.send((table, spec, summary, plots_dir))
        except OSError:
            self._died()

    def result(self) -> list[Path]:
        """The figures' paths, once drawn (write_plots' order); raises what drawing raised."""
        try:
            kind, res = self._conn.recv()
        except (EOFError, OSError):
            self._died()
        if kind != "ok":
            raise res
        return list(res)

    def _died(self) -> NoReturn:
        self._proc.join(1.0)
        raise SweepError(f"the figure process died (exit code {self._proc.exitcode}); "
                         "run the command again, or add --no-plots") from None

    def close(self) -> None:
        """Ask it to end; SIGTERM then SIGKILL if it does not within a second."""
        try:
            self._conn.send(None)
        except OSError:
            pass
        self._proc.join(1.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(2.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        self._conn.close()
