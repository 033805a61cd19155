"""A run log as a Rerun recording (`mwov-hil view`): columnar sends plus a saved blueprint."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mwov_hil.analysis.reader import RunData
from mwov_hil.analysis.series import block, col, pose_on_cycles
from mwov_hil.log import rerun_layout as lay

#: time-series rows sent per entity at most (a 10-minute 1 kHz run is decimated 3x); paths are
#: drawn from at most PATH_POINTS points, markers at MARKER_HZ
MAX_ROWS = 200_000
PATH_POINTS = 20_000
MARKER_HZ = 100.0


@dataclass
class ViewInfo:
    rows: int
    step: int
    entities: list[str]


def _stride(n: int, limit: int) -> int:
    return max(1, math.ceil(n / limit))


def build_recording(run: RunData, rec: Any, max_rows: int = MAX_ROWS) -> ViewInfo:
    """Send a whole run to `rec` (a rerun.RecordingStream with its sinks set)."""
    import rerun as rr

    cyc = run.cycles
    lay.send_static(rec)
    pose, from_truth = pose_on_cycles(cyc, run.truth)
    step = _stride(len(cyc), max_rows)
    lay.send_cycles(rec, cyc[::step], pose[::step])
    entities = list(lay.ENTITIES)
    t = col(cyc, "t_s")
    ref, est = block(cyc, "ref", 3), block(cyc, "est", 3)
    paths = {"reference": ref[:, :2], "estimate": est[:, :2]}
    if run.truth is not None and len(run.truth):
        paths["truth"] = run.truth[:, 1:3]
    for name, xy in paths.items():
        s = _stride(len(xy), PATH_POINTS)
        xy_d = np.vstack([xy[::s], xy[-1:]]) if len(xy) else xy
        rec.log(f"/world/xy/{name}", rr.LineStrips2D([xy_d], colors=[lay.COLORS[name]], radii=[0.004]), static=True)
        entities.append(f"/world/xy/{name}")
    # moving markers at <= 100 Hz on the controller timeline
    b = np.floor(t * MARKER_HZ + 1e-6)
    keep = np.ones(len(t), dtype=bool)
    keep[1:] = b[1:] != b[:-1]
    markers = {"reference": ref[keep, :2], "estimate": est[keep, :2]}
    if from_truth.any():
        k2 = keep & from_truth
        lay.send_points(rec, "/world/xy/robot/truth", t[k2], pose[k2, :2])
        entities.append("/world/xy/robot/truth")
    for name, xy in markers.items():
        lay.send_points(rec, f"/world/xy/robot/{name}", t[keep], xy)
        entities.append(f"/world/xy/robot/{name}")
    if run.events and len(cyc):
        et = np.array([e.t_ns for e in run.events], dtype=float)
        ct = run.cycle_log_ns.astype(float)
        t_s = np.interp(et, ct, t) if len(ct) > 1 else np.full(len(et), t[0])
        lay.send_events(rec, t_s.tolist(), [e.level for e in run.events],
                        [e.message + (f" {e.fields}" if e.fields else "") for e in run.events])
        entities.append("/events")
    return ViewInfo(rows=len(cyc[::step]), step=step, entities=entities)


def save_rrd(run: RunData, out: Path, max_rows: int = MAX_ROWS) -> ViewInfo:
    """Write the recording with its blueprint to an .rrd file (headless)."""
    import rerun as rr

    rec = rr.RecordingStream("mwov_hil", recording_id=run.path.stem)
    rec.save(str(out), default_blueprint=lay.blueprint(live=False))
    try:
        info = build_recording(run, rec, max_rows)
        rec.flush()
    finally:
        rec.disconnect()
    return info


def send_to_viewer(run: RunData, url: str, save: Path | None = None, max_rows: int = MAX_ROWS) -> ViewInfo:
    """Stream the recording to a running viewer (and tee it to `save`)."""
    import rerun as rr

    rec = rr.RecordingStream("mwov_hil", recording_id=run.path.stem)
    sinks: list[Any] = [rr.GrpcSink(url)]
    if save is not None:
        sinks.append(rr.FileSink(str(save)))
    rec.set_sinks(*sinks, default_blueprint=lay.blueprint(live=False))
    try:
        info = build_recording(run, rec, max_rows)
        rec.flush(timeout_sec=20.0)
    finally:
        rec.disconnect()
    return info
