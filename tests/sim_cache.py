"""Simulations shared by several test modules (each 30 s run costs one to three seconds of CPU)."""

import dataclasses
from functools import lru_cache

from mwov_hil.scenarios import load_scenario
from mwov_hil.sim import simulate


def run(scenario: str, controller: str, plant: str = "paper", outer: str | None = None,
        duration_s: float | None = None):
    """One simulation, computed once per process; `duration_s` cuts the scenario short (the fast lane's
    versions of a property that holds on the first seconds of a run)."""
    return _run(scenario, controller, plant, outer, duration_s)  # one cache key however the call is spelled


@lru_cache(maxsize=None)
def _run(scenario: str, controller: str, plant: str, outer: str | None, duration_s: float | None):
    sc = load_scenario(scenario).with_plant(plant)
    sc = sc if outer is None else sc.with_outer(outer)
    return simulate(sc if duration_s is None else dataclasses.replace(sc, duration_s=duration_s), controller)
