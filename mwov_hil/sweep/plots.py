"""Sweep figures (matplotlib, Agg, small PNGs): RMSE CDF per variant, RMSE against each sampled
parameter, and the gain map of a gain-grid sweep (p95 RMSE per grid cell)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from mwov_hil.sweep.spec import SweepSpec

DPI = 72
MAX_CDF = 8  # variants drawn in the CDF (the best by p95, plus the first of each controller)
MAX_DOTS = 300  # points drawn per controller and panel (a fixed random subset; the medians use all)


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# Why the figures lay themselves out by hand: tight_layout draws the whole figure once to measure
# its texts before savefig draws it again, and a log axis's default labels are mathtext ("$10^{-3}$",
# parsed per label) with labelled minor ticks. Fixed margins in inches, plain labels on the decades
# and one shared RMSE axis per row of panels draw the same information at under half the CPU
# (bench/bench_sweep_math.py prints the plots' share of a command).


def _log_plain(axis: Any) -> None:
    """A log axis labelled in plain text (0.001, 0.02), no mathtext; within a decade or two its
    minor ticks are labelled too (as matplotlib's default does), so a narrow range still reads."""
    from matplotlib.ticker import LogFormatter

    class Plain(LogFormatter):
        def _num_to_string(self, x: float, vmin: float, vmax: float) -> str:
            return f"{x:.2g}"

    axis.set_major_formatter(Plain(labelOnlyBase=False))
    axis.set_minor_formatter(Plain(labelOnlyBase=False, minor_thresholds=(1.0, 0.4)))


def _margins(fig: Any, left: float, right: float, bottom: float, top: float, wspace: float = 0.0,
             hspace: float = 0.0) -> None:
    """subplots_adjust with the margins in inches (what tight_layout would find, without a draw)."""
    w, h = fig.get_size_inches()
    fig.subplots_adjust(left=left / w, right=1.0 - right / w, bottom=bottom / h, top=1.0 - top / h,
                        wspace=wspace, hspace=hspace)


def _arr(cols: dict[str, list[Any]], key: str) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in cols[key]], dtype=float)


def plot_cdf(cols: dict[str, list[Any]], summary: list[dict[str, Any]], path: Path, title: str) -> Path:
    plt = _plt()
    ranked = sorted(summary, key=lambda r: (r["p95_m"], r["median_m"]))
    keep = [r["variant"] for r in ranked[:MAX_CDF]]
    for r in summary:  # every controller appears at least once
        if r["controller"] not in {x.split("[")[0] for x in keep} and len(keep) < MAX_CDF + 4:
            keep.append(r["variant"])
    var = np.array(cols["variant"], dtype=object)
    rmse = _arr(cols, "rmse_pos_m")
    div = np.array(cols["diverged"], dtype=bool)
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    order = [r["variant"] for r in summary]  # colours follow the summary's order, as in the other plots
    for v in sorted(keep, key=order.index):
        sel = var == v
        e = np.sort(np.where(div[sel], np.inf, rmse[sel]))
        y = np.arange(1, e.size + 1) / e.size
        fin = np.isfinite(e)
        ax.step(e[fin], y[fin], where="post", color=f"C{order.index(v) % 10}",
                label=f"{v} ({int((~fin).sum())} div.)" if (~fin).any() else v)
    ax.set_xscale("log")
    _log_plain(ax.xaxis)
    ax.set_xlabel("position RMSE after 2 s (m)")
    ax.set_ylabel("fraction of runs")
    ax.axhline(0.95, color="0.6", lw=0.8, ls="--")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    _margins(fig, 0.75, 0.2, 0.6, 0.4)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_vs_params(cols: dict[str, list[Any]], spec: SweepSpec, path: Path, title: str) -> Path | None:
    dists = list(spec.dists + spec.grids)
    keys = [d.key for d in dists]
    if not keys:
        return None
    plt = _plt()
    n = len(keys)
    ncol = min(3, n)
    nrow = math.ceil(n / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.0 * ncol, 2.3 * nrow + 0.5), squeeze=False, sharey=True)
    ctl = np.array(cols["controller"], dtype=object)
    rmse = _arr(cols, "rmse_pos_m")
    div = np.array(cols["diverged"], dtype=bool)
    names = list(dict.fromkeys(cols["controller"]))
    rng = np.random.default_rng(0)
    for ax, d in zip(axes.flat, dists):
        key = d.key
        x = np.array(cols[key], dtype=float)
        discrete = d.kind in ("choice", "grid")
        width = 0.3 * (np.min(np.diff(np.unique(x))) if np.unique(x).size > 1 else 1.0)
        for ci, c in enumerate(names):
            sel = (ctl == c) & ~div
            idx = np.flatnonzero(sel)
            dots = idx if idx.size <= MAX_DOTS else rng.choice(idx, MAX_DOTS, replace=False)
            color = f"C{ci}"
            xd = x[dots] + (rng.uniform(-width, width, dots.size) if discrete else 0.0)  # jitter a discrete axis
            ax.scatter(xd, rmse[dots], s=1.5, alpha=0.3, color=color, label=c, rasterized=True)
            # the median in ten bins of the parameter, to read the trend through the cloud
            xs, ys = x[sel], rmse[sel]
            if discrete and xs.size:
                vals = np.unique(xs)
                ax.plot(vals, [np.median(ys[xs == v]) for v in vals], "o-", lw=1.4, ms=3, color=color)
            elif xs.size > 20 and np.ptp(xs) > 0:
                edges = np.quantile(xs, np.linspace(0, 1, 11))
                mid, med = [], []
                for a, b in zip(edges[:-1], edges[1:]):
                    m = (xs >= a) & (xs <= b)
                    if m.sum() > 3:
                        mid.append(np.median(xs[m]))
                        med.append(np.median(ys[m]))
                ax.plot(mid, med, lw=1.4, color=color)
        ax.set_yscale("log")
        _log_plain(ax.yaxis)
        ax.set_xlabel(key, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(True, alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    for row in axes:
        row[0].set_ylabel("RMSE (m)", fontsize=8)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    h_in = fig.get_size_inches()[1]
    fig.suptitle(title + " (lines: binned medians)", fontsize=9, y=1.0 - 0.05 / h_in, va="top")
    fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 1.0 - 0.25 / h_in), ncol=len(names),
               fontsize=7, markerscale=4, frameon=False)
    _margins(fig, 0.8, 0.15, 0.45, 0.7, wspace=0.08, hspace=0.45)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_gain_maps(summary: list[dict[str, Any]], spec: SweepSpec, out: Path) -> list[Path]:
    """For each controller with a gain grid: p95 RMSE over the first two grid gains (a line for one)."""
    plt = _plt()
    paths = []
    for c in spec.controllers:
        if not c.grids:
            continue
        by_label = {r["variant"]: r for r in summary if r["controller"] == c.name}
        combos = c.variants()
        from mwov_hil.sweep.design import _fmt

        def label(combo: dict[str, Any], name: str = c.name) -> str:
            return f"{name}[{','.join(f'{k}={_fmt(x)}' for k, x in combo.items())}]"

        g1 = c.grids[0]
        fig, ax = plt.subplots(figsize=(5.6, 4.2))
        if len(c.grids) == 1:
            ys = [by_label[label(cb)]["p95_m"] for cb in combos]
            ax.plot(list(g1.args), ys, "o-")
            ax.set_xlabel(g1.key)
            ax.set_ylabel("p95 RMSE (m)")
            ax.set_xscale("log")
        else:
            g2 = c.grids[1]
            grid = np.full((len(g2.args), len(g1.args)), np.nan)
            for cb in combos:  # further grid dims: the best over them per cell
                i, j = list(g2.args).index(cb[g2.key]), list(g1.args).index(cb[g1.key])
                v = by_label[label(cb)]["p95_m"]
                grid[i, j] = v if np.isnan(grid[i, j]) else min(grid[i, j], v)
            shown = np.where(np.isfinite(grid), grid, np.nan)
            im = ax.imshow(shown * 1e3, origin="lower", aspect="auto", cmap="viridis_r")
            ax.set_xticks(range(len(g1.args)), [_fmt(v) for v in g1.args], fontsize=7)
            ax.set_yticks(range(len(g2.args)), [_fmt(v) for v in g2.args], fontsize=7)
            ax.set_xlabel(g1.key)
            ax.set_ylabel(g2.key)
            fin = grid[np.isfinite(grid)]
            lo, hi = (float(fin.min()), float(fin.max())) if fin.size else (0.0, 1.0)
            for i in range(grid.shape[0]):
                for j in range(grid.shape[1]):
                    v = grid[i, j]
                    light = np.isfinite(v) and (v - lo) <= 0.5 * (hi - lo)  # viridis_r: low values are light
                    ax.text(j, i, "div" if math.isinf(v) else f"{v * 1e3:.2f}", ha="center", va="center", fontsize=6,
                            color="k" if light else "w")
            fig.colorbar(im, ax=ax, label="p95 RMSE (mm)")
            bi, bj = np.unravel_index(np.nanargmin(np.where(np.isfinite(grid), grid, np.nan)), grid.shape)
            ax.add_patch(plt.Rectangle((bj - 0.5, bi - 0.5), 1, 1, fill=False, ec="r", lw=2))
            d1, d2 = _default(c.name, g1.key), _default(c.name, g2.key)  # the controller's defaults, dashed
            if d1 in g1.args and d2 in g2.args:
                ax.add_patch(plt.Rectangle((list(g1.args).index(d1) - 0.45, list(g2.args).index(d2) - 0.45), 0.9, 0.9,
                                           fill=False, ec="w", lw=1.2, ls="--"))
        ax.set_title(f"{c.name}: p95 position RMSE over the gain grid\n(red: lowest p95; dashed: the defaults)",
                     fontsize=9)
        fig.tight_layout()
        p = out / f"gain_map_{c.name}.png"
        fig.savefig(p, dpi=DPI)
        plt.close(fig)
        paths.append(p)
    return paths


def _default(controller: str, key: str) -> Any:
    """The scalar controller's default for a parameter (None when its signature does not say)."""
    import inspect

    from mwov_hil.control import CONTROLLERS

    try:
        par = inspect.signature(CONTROLLERS[controller]).parameters.get(key)
    except (KeyError, TypeError, ValueError):
        return None
    return None if par is None or par.default is inspect.Parameter.empty else par.default


def write_plots(table: Any, summary: list[dict[str, Any]], spec: SweepSpec, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    cols = table.to_pydict()
    paths = [plot_cdf(cols, summary, out / "rmse_cdf.png", f"{spec.name}: position RMSE, {spec.points} scenarios")]
    p = plot_vs_params(cols, spec, out / "rmse_vs_params.png", f"{spec.name}: RMSE against each sampled parameter")
    if p is not None:
        paths.append(p)
    paths += plot_gain_maps(summary, spec, out)
    return paths
