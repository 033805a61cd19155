"""Offline simulation: the control stack and the RK4 plant in one loop, no CAN, no clock."""

from mwov_hil.sim.runner import SimResult, simulate

__all__ = ["SimResult", "simulate"]
