"""Build a controller node from its parts: the one place that wires stack, recorder, drive and bus.

`Session` uses it for `mwov-hil run`; tests and benches use it directly on their own buses.
"""

from __future__ import annotations

from typing import Callable, Sequence

import can

from mwov_hil.control.stack import ControlStack
from mwov_hil.drives import DEFAULT_DRIVE, DriveConfig, FrameIO, build_config, get_drive_class
from mwov_hil.drives.base import DriveConfigError, DriveSystem
from mwov_hil.drives.buses import check_bus_of_wheel, default_bus_of_wheel
from mwov_hil.drives.multibus import MultiFrameIO, make_route
from mwov_hil.drives.fake import FakeDrive
from mwov_hil.drives.truth import TRUTH_ID, TruthTap
from mwov_hil.log.sink import RunSink
from mwov_hil.model.plant import Plant
from mwov_hil.runtime.node import ControllerNode, NodeConfig
from mwov_hil.runtime.recorder import Recorder
from mwov_hil.runtime.stop_latch import StopLatch
from mwov_hil.scenarios import Scenario
from mwov_hil.scenarios.build import build_stack


def make_node(bus: can.BusABC | Sequence[can.BusABC] | None, sc: Scenario, controller: str | ControlStack, *,
              drives: DriveConfig | None = None, node: NodeConfig | None = None, sink: RunSink | None = None,
              bus_of_wheel: Sequence[int] | None = None,
              on_event: Callable[[str, str], None] | None = None,
              progress: Callable[[int, int, ControllerNode], None] | None = None,
              keep_cycles_s: float | None = None, latch: StopLatch | None = None,
              control: str = "auto", **node_kw: object) -> ControllerNode:
    """A ControllerNode for scenario `sc` over `bus` (None for the in-process fake drive).

    :param controller: a controller name (built by `build_stack`) or a ready ControlStack.
    :param drives: the drive configuration (default: native with its defaults).
    :param bus: one bus, or several (the drives spread over them; `bus_of_wheel[i]` is wheel i+1's bus,
        default: the wheels split in order, `drives.buses.default_bus_of_wheel`).
    :param keep_cycles_s: keep the last this many seconds of cycle rows (and truth) in memory for
        `RunResult.cycles` (default none: a run of any length holds constant memory; math.inf: all).
    :param latch: the operator stop; its CAN frames (if any) are taken off the bus before the drive
        sees them.
    :param control: "auto": the inner controller steps through its compiled kernel where one runs here
        (control/compiled.py: the same numbers bit for bit; the first run after an install compiles it
        once, said on `on_event`), else the Python reference; "python": always the Python reference.
    :raises ValueError: a stop frame's ID that the drives use.
    """
    node = node or NodeConfig()
    drives = drives or build_config(DEFAULT_DRIVE)
    cls = get_drive_class(drives.kind)
    stack = controller if isinstance(controller, ControlStack) else build_stack(sc, controller)
    if control not in ("auto", "python"):
        raise ValueError(f"control must be 'auto' or 'python', got {control!r}")
    if control == "auto":
        compile_control(stack, on_event)
    rec = Recorder(stack, sc.steps, sink, keep_s=keep_cycles_s)
    drive: DriveSystem
    if cls is FakeDrive:  # in-process, no bus: the true plant behind the drive interface
        drive = FakeDrive(None, drives, sc.dt, lockstep=node.lockstep, plant=Plant(sc.plant, sc.start_pose))
    else:
        if bus is None:
            raise ValueError(f"drive {drives.kind!r} needs a bus")
        # classic frames only: the sideband is classic, so an FD frame with its ID is told apart
        drive_ids = {m.frame_id for m in cls.schedule(drives, sc.rate_hz) if m.sender != "EMULATOR" and not m.fd}
        taps: dict[int, Callable[[can.Message], None]] = (
            {} if TRUTH_ID in drive_ids else {TRUTH_ID: TruthTap(rec.on_truth).tap}
        )
        if latch is not None:  # the operator stop's frames: off the bus before the drive sees them
            all_ids = {m.frame_id for m in cls.schedule(drives, sc.rate_hz)} | {TRUTH_ID}
            for cid in latch.can_ids():
                if cid in all_ids:
                    raise ValueError(f"the operator stop frame 0x{cid:03X} is an ID the {drives.kind} drives "
                                     f"use (or the emulator's ground truth); choose another in [stop]")
                taps[cid] = _stop_tap(latch)
        fd, brs = cls.fd_mode(drives)
        buses = [bus] if isinstance(bus, can.BusABC) else list(bus)

        def frame_io(b: can.BusABC) -> FrameIO:
            return FrameIO(b, on_frame=sink.can if sink is not None else None, taps=taps,
                           accept_extended=cls.accepts_extended, fd=fd, brs=brs)

        io: FrameIO | MultiFrameIO
        if len(buses) == 1:
            io = frame_io(buses[0])
        else:
            if not cls.multi_bus:
                raise DriveConfigError(f"drive {drives.kind!r} runs on one bus (several buses: odrive, moteus)")
            try:
                wheel_bus = check_bus_of_wheel(bus_of_wheel or default_bus_of_wheel(len(buses)), len(buses))
            except ValueError as e:
                raise DriveConfigError(f"buses: {e}") from None
            io = MultiFrameIO([frame_io(b) for b in buses], make_route(cls, drives, wheel_bus))
        drive = cls(io, drives, sc.dt, lockstep=node.lockstep)  # type: ignore[arg-type]
    n = ControllerNode(drive, stack, sc.steps, node, recorder=rec, on_event=on_event, progress=progress,
                       latch=latch, **node_kw)  # type: ignore[arg-type]
    if drive.io is not None:
        drive.io.on_event = n.event
    return n


def compile_control(stack: ControlStack, on_event: Callable[[str, str], None] | None) -> None:
    """The compiled inner controller, saying so once when this install has to compile it first."""
    from mwov_hil.control import compiled

    name = stack.inner.name
    if stack.compiled is not None or isinstance(stack.inner, compiled.CompiledInner) or not compiled.available(name):
        return  # (already compiled: a stack built before the node, as `run` does, comes here twice)
    if on_event is not None and not compiled.warm(name):
        from mwov_hil.control.batch.jit import cache_dir

        on_event("info", f"compiling the {name} control kernel once (10-60 s; cached in {cache_dir()}, "
                         "later runs start at once)")
    compiled.compile_stack(stack)


def _stop_tap(latch: StopLatch) -> Callable[[can.Message], None]:
    def tap(m: can.Message) -> None:
        latch.can_frame(m.arbitration_id, bytes(m.data))

    return tap
