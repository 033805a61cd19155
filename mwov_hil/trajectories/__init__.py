"""Reference trajectories, found by name like python-can finds its interfaces."""

from __future__ import annotations

from typing import Any

from mwov_hil.trajectories.base import Trajectory
from mwov_hil.trajectories.circle_spin import CircleSpin
from mwov_hil.trajectories.lemniscate import Lemniscate
from mwov_hil.trajectories.rectangle import Rectangle
from mwov_hil.trajectories.s_curve import SCurve
from mwov_hil.trajectories.waypoints import WaypointError, Waypoints

TRAJECTORIES: dict[str, type[Trajectory]] = {
    "s-curve": SCurve,
    "lemniscate": Lemniscate,
    "rectangle": Rectangle,
    "circle-spin": CircleSpin,
    "csv": Waypoints,
}


def make_trajectory(name: str, **kwargs: Any) -> Trajectory:
    try:
        cls = TRAJECTORIES[name]
    except KeyError:
        raise ValueError(f"unknown trajectory {name!r}; choose one of {', '.join(TRAJECTORIES)}") from None
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ValueError(f"bad parameters for trajectory {name!r}: {e}") from None


__all__ = ["Trajectory", "TRAJECTORIES", "make_trajectory", "WaypointError"]
