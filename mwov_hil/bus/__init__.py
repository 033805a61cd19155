"""CAN buses: python-can everywhere, plus a loopback socketcand hub for machines without kernel CAN."""

from mwov_hil.bus.factory import BusError, BusSpec, open_bus
from mwov_hil.bus.hub import DEFAULT_PORT, Hub, HubError

__all__ = ["BusError", "BusSpec", "open_bus", "DEFAULT_PORT", "Hub", "HubError"]
