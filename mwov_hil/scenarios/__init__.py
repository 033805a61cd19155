"""Scenarios: trajectory, start pose, run length, disturbance, uncertainty and plant, by name or TOML."""

from mwov_hil.scenarios.scenario import BUILTIN, Scenario, ScenarioError, load_scenario

__all__ = ["BUILTIN", "Scenario", "ScenarioError", "load_scenario"]
