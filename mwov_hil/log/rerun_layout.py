"""The Rerun recording layout shared by `mwov-hil view` (after the run) and `RerunLive` (during it):
entity paths, the blueprint, and column senders. Everything is sent with `send_columns` (one call
per entity per batch), never `rr.log` per cycle (~30 us per call, DESIGN.md).

Entities (timeline "time" = controller time t_s):
  /world/xy/{reference,estimate,truth}        path: LineStrips2D (view) or Points2D trail (live)
  /world/xy/robot/{reference,estimate,truth}  current position, Points2D at <= 100 Hz (view)
  /errors          reference minus pose (truth where known, else estimate): x m, y m, phi rad
  /wheels/speed, /wheels/speed_ref, /wheels/torque   4 series each (wheels 1..4)
  /internals/s_norm, /internals/w_norm        |s| and |W|
  /timing/lateness_us, /timing/compute_us     loop timing
  /events          TextLog
Rerun's 2D views put +y down; /world/xy carries a static mirror transform so +y is up on screen.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from mwov_hil.log.records import CYCLE_INDEX

TIMELINE = "time"
PATHS = ("reference", "estimate", "truth")
COLORS = {"reference": (200, 200, 200), "estimate": (255, 150, 40), "truth": (60, 200, 90)}
WHEEL_COLORS = [(230, 80, 80), (80, 160, 230), (90, 200, 120), (220, 180, 60)]
ENTITIES = ("/errors", "/wheels/speed", "/wheels/speed_ref", "/wheels/torque", "/internals/s_norm",
            "/internals/w_norm", "/timing/lateness_us", "/timing/compute_us")


def _cols(cycles: np.ndarray, prefix: str, n: int) -> np.ndarray:
    i = CYCLE_INDEX[f"{prefix}1"] if n == 4 else CYCLE_INDEX[f"{prefix}_x"]
    return cycles[:, i:i + n]


def blueprint(live: bool = False) -> Any:
    import rerun.blueprint as rrb

    xy_kw: dict[str, Any] = {}
    if live:  # paths arrive as batches of points over time: keep the whole history visible
        xy_kw["time_ranges"] = rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.infinite(),
                                                    end=rrb.TimeRangeBoundary.cursor_relative())
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin="/world", name="x-y path (reference, estimate, truth)", **xy_kw),
                rrb.TextLogView(origin="/events", name="events"),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/errors", name="tracking error (reference - pose)"),
                rrb.TimeSeriesView(origin="/wheels", contents=["/wheels/speed", "/wheels/speed_ref"],
                                   name="wheel speed and reference (rad/s)"),
                rrb.TimeSeriesView(origin="/wheels/torque", name="wheel torque (N m)"),
                rrb.TimeSeriesView(origin="/internals", name="|s| and |W|"),
                rrb.TimeSeriesView(origin="/timing", name="loop timing (us)"),
            ),
            column_shares=[2, 3],
        ),
        rrb.TimePanel(state="collapsed"),
        collapse_panels=False,
    )


def send_static(rec: Any) -> None:
    """Series names/colours and the y-up mirror: logged once, static."""
    import rerun as rr

    rec.log("/world/xy", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    rec.log("/errors", rr.SeriesLines(names=["x (m)", "y (m)", "phi (rad)"],
                                      colors=[(230, 80, 80), (80, 160, 230), (220, 180, 60)]), static=True)
    for ent, tag in (("/wheels/speed", "w"), ("/wheels/speed_ref", "ref w"), ("/wheels/torque", "u")):
        rec.log(ent, rr.SeriesLines(names=[f"{tag}{i}" for i in range(1, 5)], colors=WHEEL_COLORS,
                                    widths=[1.0 if tag == "ref w" else 1.5] * 4), static=True)
    for ent, name in (("/internals/s_norm", "|s| (rad/s)"), ("/internals/w_norm", "|W|"),
                      ("/timing/lateness_us", "lateness (us)"), ("/timing/compute_us", "compute (us)")):
        rec.log(ent, rr.SeriesLines(names=[name]), static=True)
    for p in PATHS:
        rec.log(f"/world/xy/robot/{p}", rr.Points2D.from_fields(radii=[0.03], colors=[COLORS[p]], labels=[p]),
                static=True)


def wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def send_cycles(rec: Any, cycles: np.ndarray, pose: np.ndarray | None = None) -> None:
    """Time series of a block of cycles (N, len(CYCLE_FIELDS)); `pose` (N, 3) defaults to the estimate."""
    import rerun as rr

    if len(cycles) == 0:
        return
    t = cycles[:, CYCLE_INDEX["t_s"]]
    idx = [rr.TimeColumn(TIMELINE, duration=t)]
    ref = _cols(cycles, "ref", 3)
    p = _cols(cycles, "est", 3) if pose is None else pose
    err = ref - p
    err[:, 2] = wrap(err[:, 2])
    series = {
        "/errors": err,
        "/wheels/speed": _cols(cycles, "w", 4),
        "/wheels/speed_ref": _cols(cycles, "wd", 4),
        "/wheels/torque": _cols(cycles, "u", 4),
        "/internals/s_norm": np.linalg.norm(_cols(cycles, "s", 4), axis=1),
        "/internals/w_norm": cycles[:, CYCLE_INDEX["w_norm"]],
        "/timing/lateness_us": cycles[:, CYCLE_INDEX["lateness_us"]],
        "/timing/compute_us": cycles[:, CYCLE_INDEX["compute_us"]],
    }
    for ent, v in series.items():
        rec.send_columns(ent, indexes=idx, columns=rr.Scalars.columns(scalars=np.ascontiguousarray(v, dtype=float)))


def send_points(rec: Any, entity: str, t: np.ndarray, xy: np.ndarray) -> None:
    """One point per time stamp (a moving marker, or a trail when the view shows history)."""
    import rerun as rr

    if len(t) == 0:
        return
    rec.send_columns(entity, indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                     columns=rr.Points2D.columns(positions=np.ascontiguousarray(xy, dtype=float)).partition([1] * len(t)))


def send_events(rec: Any, t_s: Sequence[float], levels: Sequence[str], texts: Sequence[str]) -> None:
    import rerun as rr

    if not len(t_s):
        return
    lv = {"debug": "DEBUG", "info": "INFO", "warning": "WARN", "error": "ERROR", "fatal": "CRITICAL"}
    rec.send_columns("/events", indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(t_s, dtype=float))],
                     columns=rr.TextLog.columns(text=list(texts), level=[lv.get(x, "INFO") for x in levels]))
