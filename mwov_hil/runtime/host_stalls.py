"""Was it the host or us? Each hold and fault stop of a run, checked against the host-stall monitor.

A hold trips when no fresh feedback came for `stale_periods` periods; a watchdog fault stop when the
drivers got no command for `cmd_timeout_ms`. If the monitor (realtime/stall.py, at SCHED_FIFO) was
itself late by about that long on any CPU in the window just before the event, what ran there could
not run: the event coincided with a host stall (the whole host, or the virtual CPU the loop was on).
Otherwise the lateness was ours (or, without FIFO, CPU contention: the report says which monitor
priority was in force).
"""

from __future__ import annotations

from typing import Any, Iterable

from mwov_hil.realtime.stall import StallMonitor, verdict


def classify(mon: StallMonitor | None, marks: Iterable[tuple[str, int, str]], dt_s: float, stale_periods: int,
             cmd_timeout_ms: float | None, max_hold_s: float) -> dict[str, Any]:
    """Counts and per-event verdicts for the node's marks (kind, wall ns, text)."""
    period_ms = dt_s * 1e3
    wd = 20.0 if cmd_timeout_ms is None else float(cmd_timeout_ms)
    out: dict[str, Any] = {"monitor": mon.summary() if mon is not None else None,
                           "holds": 0, "holds_host": 0, "fault_stops": 0, "fault_stops_host": 0, "events": []}
    for kind, wall_ns, text in marks:
        if kind == "hold":
            trip = (stale_periods + 1) * period_ms
            window = trip + 2 * period_ms
        elif kind == "fault_stop":
            if "command timeout" in text or "watchdog" in text:
                trip = wd
            elif "for more than" in text:  # a hold that lasted max_hold_s
                trip = max_hold_s * 1e3
            else:  # a driver fault, reset, e-stop: not a matter of timing, but say what the host did
                trip = wd
            window = trip + 10 * period_ms
        else:
            continue
        who, ms = verdict(mon, wall_ns, window, trip)
        out[kind + "s"] += 1
        if who == "host":
            out[kind + "s_host"] += 1
        out["events"].append({"kind": kind, "wall_ns": wall_ns, "verdict": who, "stall_ms": round(ms, 2),
                              "trip_ms": trip, "text": text})
    return out


def describe(rep: dict[str, Any]) -> str:
    """One summary line: both counts (host / ours) for holds and fault stops, and the monitor's view."""
    m = rep.get("monitor")
    if m is None:
        return "host stalls: not monitored (lockstep, or the monitor could not start)"
    pri = "SCHED_FIFO" if m["fifo"] else "normal priority: includes CPU contention"
    n = m.get("cpus", 1)
    pri += f", {n} CPU{'s' if n != 1 else ''}"
    h, hh = rep["holds"], rep["holds_host"]
    f, fh = rep["fault_stops"], rep["fault_stops_host"]
    return (
        f"host stalls: {m['stalls']} over {m['threshold_ms']:g} ms (longest {m['longest_ms']:.1f} ms, monitor {pri}); "
        f"holds {h}: {hh} during a host stall, {h - hh} ours; fault stops {f}: {fh} during a host stall, {f - fh} ours"
    )
