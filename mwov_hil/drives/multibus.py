"""Several buses for one robot: a drive system's `FrameIO` per bus, and a router for the emulator.

`MultiFrameIO` holds one `FrameIO` per bus (each logs its frames with its own bus name and keeps its
own counters) and gives the drive the one `send / request / recv / counters` it knows: a frame goes
to the bus of the drive it addresses (`DriveSystem.frame_address` and the wheel -> bus map), a
frame that addresses no one drive goes to every bus; `recv` returns what arrived on any bus, waiting
on all of them at once (`wait_any`: `select()` on their file descriptors where every bus has one,
SocketCAN and the loopback bus, else short slices: python-can's `virtual` bus has none). The drive's
code does not change.

`RoutedBus` is a python-can-like bus over several buses, routed the same way, each received
message's `channel` naming its bus: the plant emulator serves every bus of the robot through one
(one process, because the robot is one plant).
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence

import select
import time

import can

from mwov_hil.drives.io import EventSink, FrameIO, FrameSink

__all__ = ["MultiFrameIO", "RoutedBus", "wait_any", "make_route"]

SLICE_S = 0.0002  # the polling slice where a bus has no file descriptor


def _filenos(buses: Sequence[can.BusABC]) -> list[int] | None:
    out = []
    for b in buses:
        try:
            fd = b.fileno()
        except (NotImplementedError, AttributeError, OSError, ValueError):
            return None
        if not isinstance(fd, int) or fd < 0:
            return None
        out.append(fd)
    return out


def wait_any(buses: Sequence[can.BusABC], timeout_s: float, filenos: list[int] | None = None) -> None:
    """Return when any bus may have a frame, or after `timeout_s` (the caller then reads each bus
    without waiting)."""
    if timeout_s <= 0:
        return
    fds = filenos if filenos is not None else _filenos(buses)
    if fds is not None:
        try:
            select.select(fds, [], [], timeout_s)
        except (OSError, ValueError):
            pass
        return
    time.sleep(min(timeout_s, SLICE_S))




class MultiFrameIO:
    """Frames in and out of several buses for one drive system.

    :param ios: one FrameIO per bus, in bus order.
    :param route: CAN ID -> bus index, or None for every bus.
    """

    def __init__(self, ios: Sequence[FrameIO], route: Callable[[int], int | None]) -> None:
        if not ios:
            raise ValueError("at least one bus")
        self.ios = list(ios)
        self.route = route
        self._fds = _filenos([io.bus for io in self.ios])
        self.remote_frames = all(io.remote_frames for io in self.ios)

    # the attributes a drive or the node reads or sets on its FrameIO
    @property
    def bus(self) -> can.BusABC:
        return self.ios[0].bus

    @property
    def on_event(self) -> EventSink:
        return self.ios[0].on_event

    @on_event.setter
    def on_event(self, fn: EventSink) -> None:
        for io in self.ios:
            io.on_event = fn

    @property
    def on_frame(self) -> FrameSink:
        return self.ios[0].on_frame

    @on_frame.setter
    def on_frame(self, fn: FrameSink) -> None:
        # every bus's frames go to one hook (the run log, a stream meter); each FrameIO passes its bus name
        for io in self.ios:
            io.on_frame = fn

    @property
    def taps(self) -> Mapping[int, Callable[[can.Message], None]]:
        return self.ios[0].taps

    def _targets(self, can_id: int) -> Sequence[FrameIO]:
        b = self.route(can_id)
        return self.ios if b is None else (self.ios[b],)

    def send(self, can_id: int, data: bytes, extended: bool = False) -> bool:
        ok = True
        for io in self._targets(can_id):
            ok = io.send(can_id, data, extended) and ok
        return ok

    def request(self, can_id: int, dlc: int, extended: bool = False) -> bool:
        ok = True
        for io in self._targets(can_id):
            ok = io.request(can_id, dlc, extended) and ok
        return ok

    def recv(self, timeout_s: float = 0.0) -> list[can.Message]:
        out: list[can.Message] = []
        for io in self.ios:
            out += io.recv(0.0)
        if out or timeout_s <= 0:
            return out
        if self._fds is None and len(self.ios) == 1:
            return self.ios[0].recv(timeout_s)
        end = time.monotonic() + timeout_s
        while not out:
            left = end - time.monotonic()
            if left <= 0:
                break
            wait_any([io.bus for io in self.ios], left, self._fds)
            for io in self.ios:
                out += io.recv(0.0)
        return out

    def recv_frames(self, timeout_s: float = 0.0) -> list[tuple[int, bytes]]:
        """`recv`'s frames as (CAN ID, data bytes) pairs (FrameIO.recv_frames)."""
        return [(m.arbitration_id, m.data if type(m.data) is bytes else bytes(m.data)) for m in self.recv(timeout_s)]

    def counters(self) -> dict[str, Any]:
        """The sums over the buses, and `buses`: each bus's name and counters."""
        per = [io.counters() for io in self.ios]
        total: dict[str, Any] = {k: sum(c[k] for c in per) for k in per[0]}
        total["buses"] = [{"bus": io.bus_name, **c} for io, c in zip(self.ios, per)]
        return total


class RoutedBus:
    """Several open buses as one (the caller owns them; `shutdown` closes them all).

    :param route: CAN ID -> index of the bus that frame travels on, or None for every bus.
    :param names: a name per bus, set as the `channel` of every message received from it.
    :param sideband_id: a classic frame with this ID goes to the first bus only (the emulator's ground
        truth: the host records each pose once; an FD frame with the same ID is routed as usual).
    """

    def __init__(self, buses: Sequence[can.BusABC], route: Callable[[int], int | None],
                 names: Sequence[str] | None = None, sideband_id: int | None = None) -> None:
        if not buses:
            raise ValueError("a routed bus needs at least one bus")
        self.buses = list(buses)
        self.route = route
        self.names = (
            list(names) if names is not None else [str(getattr(b, "channel_info", i)) for i, b in enumerate(buses)]
        )
        self._fds = _filenos(self.buses)
        self.sent = [0] * len(self.buses)
        self.received = [0] * len(self.buses)
        self.channel_info = "routed: " + ", ".join(self.names)
        self._pending: list[can.Message] = []  # received by `recv` beyond the one it returned
        self.sideband_id = sideband_id

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        b = 0 if msg.arbitration_id == self.sideband_id and not msg.is_fd else self.route(msg.arbitration_id)
        targets = range(len(self.buses)) if b is None else (b,)
        for i in targets:
            self.buses[i].send(msg, timeout)
            self.sent[i] += 1

    def _drain(self, limit: int = 4096) -> list[can.Message]:
        out: list[can.Message] = []
        for i, b in enumerate(self.buses):
            batch = getattr(b, "recv_batch", None)
            got = batch(0.0) if batch is not None else []
            if batch is None:
                m = b.recv(0.0)
                while m is not None and len(got) < limit:
                    got.append(m)
                    m = b.recv(0.0)
            for m in got:
                m.channel = self.names[i]
            self.received[i] += len(got)
            out += got
        return out

    def recv_batch(self, timeout: float | None = 0.0) -> list[can.Message]:
        out, self._pending = self._pending + self._drain(), []
        if out or not timeout:
            return out
        end = time.monotonic() + (timeout if timeout is not None else 1e9)
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return []
            wait_any(self.buses, left, self._fds)
            out = self._drain()
            if out:
                return out

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self._pending:
            return self._pending.pop(0)
        got = self.recv_batch(timeout)
        if not got:
            return None
        self._pending = got[1:]
        return got[0]

    def shutdown(self) -> None:
        for b in self.buses:
            b.shutdown()

    def stats(self) -> dict[str, list[int]]:
        return {"sent": list(self.sent), "received": list(self.received)}


def make_route(cls: Any, config: Any, bus_of_wheel: Sequence[int]) -> Callable[[int], int | None]:
    """CAN ID -> bus index for a drive kind's frames: the bus of the wheel whose drive the frame
    addresses (`frame_address`); None (every bus) for a broadcast or an address no wheel's drive has
    (a CANopen host heartbeat), as `buses.split_schedule` counts them."""
    wheel_of = config.wheels.wheel_of()
    cache: dict[int, int | None] = {}

    def route(can_id: int) -> int | None:
        try:
            return cache[can_id]
        except KeyError:
            pass
        addr = cls.frame_address(config, can_id)
        b = bus_of_wheel[wheel_of[addr]] if addr is not None and addr in wheel_of else None
        cache[can_id] = b
        return b

    return route
