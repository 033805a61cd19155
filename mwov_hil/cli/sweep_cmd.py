"""`mwov-hil sweep SPEC.toml`: Monte Carlo robustness and gain sweeps over the batched simulator."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mwov_hil.cli.common import CliError, Progress


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep",
        help="Monte Carlo robustness / gain sweep: Parquet of every run, summary, plots, worst runs",
        description="Run a sweep file (docs/sweeps.md): sampled scenarios x controllers x gains through the "
                    "batched simulator. Resumable: run it again on the same --out to finish an interrupted sweep.",
    )
    p.add_argument("spec", type=Path, help="the sweep file (TOML)")
    p.add_argument("-o", "--out", type=Path, default=None, help="output directory (default sweeps/<name>)")
    p.add_argument(
        "--engine",
        choices=("local", "dask"),
        default="local",
        help="local: this process or a process pool (default); dask: a Dask cluster (pip install -e '.[scale]')",
    )
    p.add_argument("--address", default=None, metavar="tcp://HOST:PORT",
                   help="Dask scheduler to use (default with --engine dask: a LocalCluster on 127.0.0.1)")
    p.add_argument("-j", "--workers", type=int, default=None, help="worker processes (default: the CPUs available)")
    p.add_argument("--backend", choices=("auto", "numpy", "compiled"), default="auto",
                   help="batched simulator: compiled (numba kernels) where available, else numpy (default auto)")
    p.add_argument(
        "--math",
        choices=("exact", "fast"),
        default="exact",
        help="exact: bit for bit with `mwov-hil sim` (default); fast: cheaper algebra on the compiled backend "
        "(rotation recurrences, factorised Gaussians, vector exp): metrics within 1e-6 relative of exact "
        "except in rare runs where a sensor LSB flips (docs/sweeps.md)",
    )
    p.add_argument("--chunk", type=int, default=None, help="runs per task (default: the spec's, 128)")
    p.add_argument("--samples", type=int, default=None, help="override the spec's sample count")
    p.add_argument("--restart", action="store_true", help="discard what --out holds and start afresh")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--json", action="store_true", help="print the summary as JSON instead of the table")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from mwov_hil.sweep import SweepError, load_spec, run_sweep
    from mwov_hil.sweep.spec import spec_from_mapping
    from mwov_hil.sweep.store import Store
    from mwov_hil.sweep.summary import format_summary, summarize, write_summary

    figures = None
    try:
        spec = load_spec(args.spec)
        changes = {}
        if args.chunk is not None:
            if args.chunk < 1:
                raise CliError(f"--chunk must be >= 1, got {args.chunk}")
            changes["chunk"] = args.chunk
        if args.samples is not None:
            if args.samples < 1:
                raise CliError(f"--samples must be >= 1, got {args.samples}")
            import tomllib

            data = tomllib.loads(spec.text)
            data.setdefault("sweep", {})["samples"] = args.samples
            spec = spec_from_mapping(data, source=spec.source, base_dir=args.spec.parent.resolve(), text=spec.text)
        if changes:
            spec = dataclasses.replace(spec, **changes)
        if args.workers is not None and args.workers < 1:
            raise CliError(f"--workers must be >= 1, got {args.workers}")
        out = args.out or Path("sweeps") / spec.name
        store = Store(out, spec, restart=args.restart)  # fails early on a directory of another sweep
        n_done = len(store.done())
        if not args.no_plots:  # matplotlib's import and first draw, on the core the engine load leaves idle
            from mwov_hil.sweep.figproc import FigureProcess

            figures = FigureProcess.start()
        bar = Progress(spec.total_runs, delay_s=0.5, rate_unit="runs")
        first = {"x": True}

        def progress(st) -> None:
            if first["x"]:
                bar.start_at(st.resumed_runs)
                first["x"] = False
            bar.update(st.resumed_runs + st.computed_runs, f"{st.computed_runs} computed")

        if n_done:
            print(f"resuming {out}: {n_done} chunk(s) already done", file=sys.stderr)
        st = run_sweep(spec, out, engine=args.engine, workers=args.workers, address=args.address,
                       backend=args.backend, restart=False, progress=progress, math=args.math)
        bar.close()
        if args.math == "fast":
            from mwov_hil.sim.batch.member_major import CONTROLLERS as MEMBER_MAJOR

            others = sorted({c.name for c in spec.controllers} - set(MEMBER_MAJOR))
            if others:
                print(f"note: --math fast runs {', '.join(MEMBER_MAJOR)} member-major (the runs in the vector lanes); "
                      f"{', '.join(others)} run(s) one at a time, with the same fast arithmetic (docs/sweeps.md)",
                      file=sys.stderr)
        if args.math == "fast" and st.maths.get("exact"):
            print(f"note: {st.maths['exact']} run(s) ran with --math exact: the fast arithmetic needs the compiled "
                  "backend (numba: pip install -e '.[sweep]', and not --backend numpy)", file=sys.stderr)
        table = Store(out, spec).read()
        rows = summarize(table)
        write_summary(rows, out)
        written = []
        if figures is not None:
            figures.send(table, spec, rows, out / "plots")  # drawn there while the worst runs are written here
        elif not args.no_plots:
            from mwov_hil.sweep.plots import write_plots

            written = write_plots(table, rows, spec, out / "plots")
        from mwov_hil.sweep.worst import write_worst

        worst = write_worst(table, spec, out / "worst")
        if figures is not None:
            written = figures.result()
    except SweepError as e:
        raise CliError(str(e)) from None
    except OSError as e:
        raise CliError(f"{e.filename or ''}: {e.strerror}") from None
    finally:
        if figures is not None:
            figures.close()
    rate = st.computed_runs / st.wall_s * 60 if st.wall_s > 0 and st.computed_runs else 0.0
    if args.json:
        json.dump({"summary": rows, "stats": st.to_dict(), "out": str(out)}, sys.stdout, indent=2,
                  default=lambda x: None)
        sys.stdout.write("\n")
    else:
        print(format_summary(rows))
        print(
            f"\n{spec.total_runs} runs ({st.resumed_runs} resumed, {st.computed_runs} computed in {st.wall_s:.1f} s, "
            f"{rate:.0f} runs/min, engine {args.engine}, backend "
            f"{', '.join(f'{k} {v}' for k, v in st.backends.items()) or '-'}, "
            f"math {', '.join(f'{k} {v}' for k, v in st.maths.items()) or '-'}). "
            f"* robust winner: lowest p95 (diverged runs count as infinite)."
        )
        print(f"runs: {out / 'runs.parquet'}; summary: {out / 'summary.md'}; "
              f"{len(written)} plot(s) in {out / 'plots'}; {len(worst)} worst-run scenario(s) in {out / 'worst'}")
    return 0
