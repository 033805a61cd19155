"""Reference trajectories: world-frame pose, velocity and acceleration as functions of time."""

from __future__ import annotations

from abc import ABC, abstractmethod

Triple = tuple[float, float, float]


class Trajectory(ABC):
    """A reference r(t) = (x, y, phi) with analytic first and second derivatives.

    Subclasses are pure functions of t (no state), so the same object serves the simulation, the HIL
    controller and a replay. `sample` returns three (x, y, phi) triples: pose, velocity, acceleration.
    """

    name: str = "trajectory"
    #: a natural run length for this reference (s); scenarios may override it
    default_duration_s: float = 30.0

    @abstractmethod
    def sample(self, t: float) -> tuple[Triple, Triple, Triple]:
        ...

    def pose(self, t: float) -> Triple:
        return self.sample(t)[0]

    def describe(self) -> str:
        return self.name
