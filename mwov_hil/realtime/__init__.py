"""Fixed-rate timing and process scheduling, shared by the controller node and the plant emulator."""

from mwov_hil.realtime.loop import RateLoop, TimingStats
from mwov_hil.realtime.sched import RealtimeSetup, apply_realtime

__all__ = ["RateLoop", "TimingStats", "RealtimeSetup", "apply_realtime"]
