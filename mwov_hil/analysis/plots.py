"""Figures in the style of the paper's figs 6-9 (case 1) and 10-13 (case 2), for any set of runs.

Input is a list of (label, PlotData); every figure overlays all labels against the reference. Headless
(Agg backend): files only, never a window.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

COLORS = {"reference": "black", "pid": "tab:green", "smc": "tab:blue", "smc-sat": "tab:cyan",
          "smc-tanh": "tab:purple", "nnasmc": "tab:orange", "nnasmc-robust": "tab:red"}
MAX_POINTS = 4000


@dataclass
class PlotData:
    t: np.ndarray
    ref: np.ndarray  # (N, 3)
    pose: np.ndarray  # (N, 3) true (or estimated) pose
    wheel: np.ndarray  # (N, 4) rad/s
    wheel_ref: np.ndarray  # (N, 4) rad/s
    torque: np.ndarray  # (N, 4) N*m
    s: np.ndarray | None = None  # (N, 4)
    w_norm: np.ndarray | None = None  # (N,)


def _dec(a: np.ndarray, step: int) -> np.ndarray:
    return a[::step]


def _color(label: str, i: int) -> str:
    base = label.split(" ")[0].split("@")[0]
    return COLORS.get(base, f"C{i % 10}")


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def write_figures(runs: list[tuple[str, PlotData]], out_dir: Path, stem: str, title: str) -> list[Path]:
    """Write stem_{xy,tracking,errors,wheels,torques,internals}.png into out_dir; return the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def save(fig, name: str) -> None:
        p = out_dir / f"{stem}_{name}.png"
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

    d0 = runs[0][1]
    step = max(1, len(d0.t) // MAX_POINTS)

    # fig 6 / 10: x-y path
    fig, ax = plt.subplots(figsize=(6.5, 6))
    ax.plot(_dec(d0.ref[:, 0], step), _dec(d0.ref[:, 1], step), color="black", lw=2.2, ls="--", label="reference")
    for i, (lab, d) in enumerate(runs):
        st = max(1, len(d.t) // MAX_POINTS)
        ax.plot(_dec(d.pose[:, 0], st), _dec(d.pose[:, 1], st), color=_color(lab, i), lw=1.2, label=lab)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{title}: x-y path")
    save(fig, "xy")

    # fig 7 / 11: tracking per axis; fig 8 / 12: errors per axis
    names = ["x (m)", "y (m)", "phi (rad)"]
    for kind in ("tracking", "errors"):
        fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
        for k, ax in enumerate(axes):
            if kind == "tracking":
                ax.plot(_dec(d0.t, step), _dec(d0.ref[:, k], step), color="black", lw=2, ls="--", label="reference")
            for i, (lab, d) in enumerate(runs):
                st = max(1, len(d.t) // MAX_POINTS)
                if kind == "tracking":
                    y = d.pose[:, k]
                else:
                    y = d.ref[:, k] - d.pose[:, k]
                    if k == 2:
                        y = _wrap(y)
                ax.plot(_dec(d.t, st), _dec(y, st), color=_color(lab, i), lw=1, label=lab)
            ax.set_ylabel(("" if kind == "tracking" else "error ") + names[k])
            ax.grid(alpha=0.3)
            if kind == "errors":
                # the first 2 s are the convergence from the offset start; show the steady part
                late = [np.abs(d.ref[:, k] - d.pose[:, k])[d.t >= 2.0] for _, d in runs]
                lim = max((float(np.max(v)) for v in late if v.size), default=0.0)
                if k == 2:
                    lim = max((float(np.max(np.abs(_wrap(d.ref[:, 2] - d.pose[:, 2]))[d.t >= 2.0])) for _, d in runs if (d.t >= 2).any()), default=0.0)
                if lim > 0:
                    ax.set_ylim(-1.2 * lim, 1.2 * lim)
        axes[0].legend(fontsize=8, ncol=3)
        axes[-1].set_xlabel("t (s)")
        axes[0].set_title(f"{title}: {'tracking' if kind == 'tracking' else 'tracking error (t >= 2 s scale)'}")
        save(fig, kind)

    # fig 9 / 13 (b): wheel speeds; torques
    for kind, attr, unit in (("wheels", "wheel", "rad/s"), ("torques", "torque", "N m")):
        fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
        for w, ax in enumerate(axes.flat):
            if kind == "wheels":
                ax.plot(_dec(d0.t, step), _dec(d0.wheel_ref[:, w], step), color="black", lw=1.6, ls="--", label="reference (outer loop)")
            for i, (lab, d) in enumerate(runs):
                st = max(1, len(d.t) // MAX_POINTS)
                ax.plot(_dec(d.t, st), _dec(getattr(d, attr)[:, w], st), color=_color(lab, i), lw=0.9, label=lab)
            ax.set_title(f"wheel {w + 1}")
            ax.set_ylabel(unit)
            ax.grid(alpha=0.3)
        axes[0, 0].legend(fontsize=7)
        for ax in axes[1]:
            ax.set_xlabel("t (s)")
        fig.suptitle(f"{title}: {'wheel angular velocity' if kind == 'wheels' else 'wheel torque command'}")
        save(fig, kind)

    nn = [(lab, d) for lab, d in runs if d.s is not None]
    if nn:
        fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        for i, (lab, d) in enumerate(nn):
            st = max(1, len(d.t) // MAX_POINTS)
            axes[0].plot(_dec(d.t, st), _dec(np.linalg.norm(d.s, axis=1), st), color=_color(lab, i), lw=0.9, label=lab)
            if d.w_norm is not None:
                axes[1].plot(_dec(d.t, st), _dec(d.w_norm, st), color=_color(lab, i), lw=0.9, label=lab)
        axes[0].set_ylabel("|s| (rad/s)")
        axes[0].set_yscale("symlog", linthresh=0.1)
        axes[1].set_ylabel("|W| (Frobenius)")
        axes[1].set_xlabel("t (s)")
        for ax in axes:
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        axes[0].set_title(f"{title}: sliding variable and network weights")
        save(fig, "internals")
    return written
