"""The HIL controller node: read -> update -> write at a fixed rate over CAN, and the session that
starts the hub and the plant emulator around it."""

from mwov_hil.runtime.node import ControllerNode, NodeConfig, NodeError, RunResult

__all__ = ["ControllerNode", "NodeConfig", "NodeError", "RunResult"]
