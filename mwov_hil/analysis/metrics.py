"""Tracking metrics. One definition, used by `mwov-hil sim`, the HIL end-of-run summary and
`mwov-hil analyze`, so the numbers are comparable everywhere.

Position/heading errors are reference minus *true* pose where the truth is known (simulation,
emulator ground truth), else reference minus estimated pose. "After 2 s" skips the initial
convergence from the paper's offset start poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

SETTLE_S = 2.0
#: metric keys in table order, with the header and format used to print them
COLUMNS: list[tuple[str, str, str]] = [
    ("rmse_pos_m", "RMSE pos m", "{:.4f}"),
    ("rmse_x_m", "RMSE x", "{:.4f}"),
    ("rmse_y_m", "RMSE y", "{:.4f}"),
    ("rmse_phi_rad", "RMSE phi", "{:.4f}"),
    ("max_pos_m", "max pos", "{:.4f}"),
    ("max_phi_rad", "max phi", "{:.4f}"),
    ("rmse_pos_all_m", "RMSE pos all", "{:.4f}"),
    ("rmse_wheel_rad_s", "RMSE wheel", "{:.3f}"),
    ("rms_torque_nm", "RMS torque", "{:.3f}"),
    ("chattering_nm", "chatter", "{:.4f}"),
    ("nn_activity", "NN act", "{:.3f}"),
    ("diverged", "diverged", "{}"),
]


@dataclass
class Series:
    """The time series the metrics need. Arrays are (N,) or (N, k)."""

    t: np.ndarray
    ref: np.ndarray  # (N, 3) x, y, phi
    pose: np.ndarray  # (N, 3) true pose if known, else estimate
    wheel_ref: np.ndarray  # (N, 4) q_d' rad/s
    wheel: np.ndarray  # (N, 4) q' rad/s
    torque: np.ndarray  # (N, 4) commanded (after the guard) N*m
    nn_active: np.ndarray | None = None  # (N,) bool, None for controllers without a network
    diverged: bool = False


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if a.size else math.nan


def compute_metrics(s: Series, settle_s: float = SETTLE_S) -> dict[str, Any]:
    if s.t.size == 0:
        raise ValueError("no samples to compute metrics from")
    ex = s.ref[:, 0] - s.pose[:, 0]
    ey = s.ref[:, 1] - s.pose[:, 1]
    ep = _wrap(s.ref[:, 2] - s.pose[:, 2])
    late = s.t >= settle_s
    if not late.any():
        late = np.ones_like(s.t, dtype=bool)
    rx, ry = _rms(ex[late]), _rms(ey[late])
    epos = np.hypot(ex, ey)
    du = np.abs(np.diff(s.torque, axis=0))
    m: dict[str, Any] = {
        "rmse_pos_m": math.hypot(rx, ry),
        "rmse_x_m": rx,
        "rmse_y_m": ry,
        "rmse_phi_rad": _rms(ep[late]),
        "max_pos_m": float(epos[late].max()),
        "max_x_m": float(np.abs(ex[late]).max()),
        "max_y_m": float(np.abs(ey[late]).max()),
        "max_phi_rad": float(np.abs(ep[late]).max()),
        "rmse_x_all_m": _rms(ex),
        "rmse_y_all_m": _rms(ey),
        "rmse_phi_all_rad": _rms(ep),
        "rmse_pos_all_m": math.hypot(_rms(ex), _rms(ey)),
        "max_pos_all_m": float(epos.max()),
        "rmse_wheel_rad_s": _rms((s.wheel_ref - s.wheel)[late]),
        "rms_torque_nm": _rms(s.torque),
        "chattering_nm": float(du.mean()) if du.size else 0.0,
        "nn_activity": None if s.nn_active is None else float(np.mean(s.nn_active)),
        "diverged": bool(s.diverged),
        "samples": int(s.t.size),
        "duration_s": float(s.t[-1] - s.t[0]) if s.t.size > 1 else 0.0,
    }
    for k, v in list(m.items()):
        if isinstance(v, float) and not math.isfinite(v):
            m[k] = None  # JSON has no NaN
    return m


def format_table(rows: list[dict[str, Any]], keys: tuple[str, ...] = ("scenario", "plant", "controller")) -> str:
    """A fixed-width text table of metric rows (each row: the `keys` plus the COLUMNS metrics)."""
    heads = list(keys) + [h for _, h, _ in COLUMNS]
    body = []
    for r in rows:
        line = [str(r.get(k, "")) for k in keys]
        for key, _, fmt in COLUMNS:
            v = r.get(key)
            line.append("-" if v is None else fmt.format(v))
        body.append(line)
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(heads)]
    out = ["  ".join(h.ljust(w) if i < len(keys) else h.rjust(w) for i, (h, w) in enumerate(zip(heads, widths)))]
    out.append("  ".join("-" * w for w in widths))
    for b in body:
        out.append("  ".join(c.ljust(w) if i < len(keys) else c.rjust(w) for i, (c, w) in enumerate(zip(b, widths))))
    return "\n".join(out)
