"""The one place a drive's frames cross the bus: send and receive, logged and counted, never raising.

`FrameIO` wraps a python-can bus for a `DriveSystem`:
- `send(id, data)` puts a classic data frame on the bus; a `CanError` is counted and reported as an
  event (at the 1st, 10th, 100th, 1000th failure), never raised into the control loop.
- `request(id, dlc)` puts a remote frame (RTR) on the bus: how CANopen-style protocols (ODrive
  CANSimple's `Get_*` messages) ask a node for one data frame with that ID. Counted and logged (with
  empty data) like a sent frame. A transport that cannot carry remote frames (python-can's socketcand
  client: its ASCII `< send >` has no RTR flag, so the project's loopback hub) gets an empty data
  frame instead, which ODrive documents as the alternative request (RTR=0, no payload; on a real
  bus it can collide with a cyclic frame of the same ID, which is why RTR is the default).
- `recv(timeout)` waits up to `timeout` for a frame, then drains every frame already pending (in one
  call where the bus has a batch receive), logs each, hands "sideband" frames to their taps (the
  emulator's ground-truth pose, which is not a drive's frame), counts error, remote and 29-bit frames
  (not protocol frames unless the drive accepts extended IDs) and returns the rest for the drive.
  A `CanError` (or OSError) from the bus (a transport that cannot parse what it got, a hub that
  died) is counted and reported like a send failure, never raised.
Every frame in either direction goes to `on_frame(t_ns, can_id, data, tx, bus_t_ns, flags, dlc, bus)`: the
run log (log/sink.py), with every bit of the frame: its flags (extended, remote, error, FD, BRS, ESI), the
DLC (a remote frame has one and no data), the bus it was on and the bus's receive stamp.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Mapping

import can

from mwov_hil.errors import first_line
from mwov_hil.protocol.frame_time import frame_bits_split

FrameSink = Callable[[int, int, bytes, bool, "int | None", int, int, str], None]
# log/schemas.py's F_* bits (drives must not import log/: the values are the schema's, checked by a test)
F_EXT, F_RTR, F_ERR, F_FD, F_BRS, F_ESI = 1, 2, 4, 8, 16, 32
EventSink = Callable[[str, str], None]


def _no_frame(t_ns: int, can_id: int, data: bytes, tx: bool, bus_t_ns: int | None, flags: int = -1,
              dlc: int = -1, bus: str = "") -> None:
    return None


_BITS: dict[tuple[int, bool, bool, bool], int] = {}
_CLASSIC_BITS: dict[int, int] = {}  # nominal_bits(length, False, False, False) by length


def nominal_bits(length: int, extended: bool, fd: bool, brs: bool, bitrate: int = 1_000_000,
                 data_bitrate: int = 5_000_000) -> int:
    """A frame's time on the bus without stuff bits, in nominal-rate bits (cached): the cheap lower
    bound the run's counters keep per bus (`mwov-hil analyze` measures with stuffing from the log)."""
    key = (length, extended, fd, brs)
    b = _BITS.get(key)
    if b is None:
        try:
            t = frame_bits_split(min(length, 64) if fd else min(length, 8), fd=fd, brs=brs and fd, extended=extended,
                                 worst=False)
            b = round(t.time_s(bitrate, data_bitrate if brs else None) * bitrate)
        except ValueError:
            b = 0
        _BITS[key] = b
    return b


def message_flags(m: can.Message) -> int:
    """The F_* bits of a python-can message."""
    return (F_EXT * m.is_extended_id | F_RTR * m.is_remote_frame | F_ERR * m.is_error_frame | F_FD * m.is_fd
            | F_BRS * m.bitrate_switch | F_ESI * m.error_state_indicator)


def _rx_dropped_of(bus: can.BusABC) -> Callable[[], int] | None:
    """A callable giving the bus's count of frames lost for this reader, where the bus keeps one."""
    inner: Any = getattr(bus, "__wrapped__", bus)  # can.ThreadSafeBus
    if hasattr(type(inner), "rx_dropped"):
        return lambda: int(inner.rx_dropped)
    return None


def bus_name(bus: can.BusABC) -> str:
    """The channel a bus was opened on (`can0`, a loopback channel, `localhost:29536/vcan0`...): one word."""
    inner: Any = getattr(bus, "__wrapped__", bus)  # can.ThreadSafeBus
    name: Any = None
    for attr in ("channel", "channel_id"):  # python-can's virtual bus keeps its queue list in .channel
        v = getattr(inner, attr, None)
        if isinstance(v, (str, int)) and not isinstance(v, bool):
            name = v
            break
    if name is None:
        name = getattr(inner, "channel_info", "") or ""
    return "_".join(str(name).split())


def _no_event(level: str, text: str) -> None:
    return None


def _first_line(e: BaseException) -> str:
    return first_line(e)


class FrameIO:
    """Frames in and out of one bus for one drive system.

    :param bus: an open python-can bus (the caller owns it and shuts it down).
    :param on_frame: called for every frame sent or received (the run log); must not raise.
    :param on_event: (level, text) for send failures.
    :param taps: CAN ID -> callable(msg) for sideband frames the drive must not see.
    :param accept_extended: pass 29-bit data frames to the drive (protocols that use them).
    :param fd: send CAN FD frames (the bus must be open with `fd=True`); `brs`: with bit-rate switching.
    """

    def __init__(self, bus: can.BusABC, on_frame: FrameSink | None = None, on_event: EventSink | None = None,
                 taps: Mapping[int, Callable[[can.Message], None]] | None = None,
                 accept_extended: bool = False, fd: bool = False, brs: bool = False) -> None:
        self.bus = bus
        self.on_frame = on_frame or _no_frame
        self.on_event = on_event or _no_event
        self.taps = dict(taps or {})
        self.accept_extended = accept_extended
        self.fd, self.brs = fd, fd and brs
        self._tx_fd_flags = (F_FD if fd else 0) | (F_BRS if self.brs else 0)  # for the log of sent frames
        self._batch = getattr(bus, "recv_batch", None)  # a bus that can drain in one call (bus/)
        # a bus that packs classic frames without a can.Message (the loopback bus): the same frame on the wire,
        # without building and unpacking a Message for the command every cycle
        self._classic = None if fd else getattr(bus, "send_classic_batch", None)
        self._classic1 = None if self._classic is None else getattr(bus, "send_classic", None)  # (one frame)
        self.frames_tx = 0
        self.frames_rx = 0
        self.send_errors = 0
        self.other_frames = 0  # error, remote and (unless accepted) 29-bit frames
        self.recv_errors = 0
        self.log_errors = 0  # frames the log sink failed on (they were sent/received all the same)
        self.bits = 0  # both directions, without stuff bits, in nominal-rate bits (nominal_bits)
        #: the transport carries remote frames (RTR); see `request`
        self.remote_frames = "socketcand" not in type(bus).__module__
        self.bus_name = bus_name(bus)
        # frames the bus lost for us before we read them (a reader that fell behind: the loopback bus's
        # rx_dropped, SocketCAN's SO_RXQ_OVFL): reported as events, counted in `rx_dropped`
        self._rx_dropped = _rx_dropped_of(bus)
        self.rx_dropped = 0
        self._rx_dropped_said = 0.0
        self._channel_names: dict[Any, str] = {}
        # a bus that hands plain classic frames over as (stamp ns, CAN ID, data) tuples, no Message built (the
        # loopback bus's recv_frames): `recv_frames` takes them the short way; their bus name, as `recv` says it
        self._raw = getattr(bus, "recv_frames", None)
        self._raw_message: Any = getattr(bus, "frame_message", None)
        if self._raw is not None and self._raw_message is None:
            self._raw = None
        ch = getattr(bus, "message_channel", None)
        self._raw_bus = self.bus_name if ch is None else "_".join(str(ch).split())
        # a log sink that takes a receive's plain classic frames at once (log/process_logger.py
        # ProcessRunLogger.can_rx_frames, beside its `can`): `recv_frames` hands them over in one call
        self._log_rx_for = self.on_frame
        owner = getattr(self.on_frame, "__self__", None)
        batch = getattr(owner, "can_rx_frames", None)
        self._log_rx_batch: Callable[[list[Any], str], int] | None = (
            batch if self._raw is not None and batch is not None and getattr(owner, "can", None) == self.on_frame
            else None)

    def send(self, can_id: int, data: bytes, extended: bool = False) -> bool:
        try:
            if self._classic1 is not None and not extended:
                self._classic1(can_id, data)
            elif self._classic is not None and not extended:
                self._classic(((can_id, data),))
            else:
                self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=extended, is_fd=self.fd,
                                          bitrate_switch=self.brs))
        except (can.CanError, OSError) as e:  # python-can's socketcand raises BrokenPipeError when the hub dies
            self.send_errors += 1
            if self.send_errors in (1, 10, 100, 1000):
                self.on_event("error", f"CAN send failed ({self.send_errors} so far): {_first_line(e)}")
            return False
        self.frames_tx += 1
        b = _BITS.get((len(data), extended, self.fd, self.brs))  # (nominal_bits' cache, inline: every command)
        self.bits += b if b is not None else nominal_bits(len(data), extended, self.fd, self.brs)
        try:  # the log must never stop a frame: a failing sink (a broken log ring) is counted, not raised
            self.on_frame(time.time_ns(), can_id, data, True, None, (F_EXT if extended else 0) | self._tx_fd_flags,
                          len(data), self.bus_name)
        except Exception:
            self.log_errors += 1
        return True

    def request(self, can_id: int, dlc: int, extended: bool = False) -> bool:
        """Send a remote frame (RTR) for `can_id` with data length code `dlc`; never raises."""
        if self.remote_frames:
            msg = can.Message(arbitration_id=can_id, is_remote_frame=True, dlc=dlc, is_extended_id=extended)
        else:
            msg = can.Message(arbitration_id=can_id, data=b"", is_extended_id=extended)
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as e:
            self.send_errors += 1
            if self.send_errors in (1, 10, 100, 1000):
                self.on_event("error", f"CAN send failed ({self.send_errors} so far): {_first_line(e)}")
            return False
        self.frames_tx += 1
        try:
            if self.remote_frames:  # what went on the wire: a remote frame with its DLC, no data
                self.on_frame(time.time_ns(), can_id, b"", True, None, F_RTR | (F_EXT if extended else 0), dlc,
                              self.bus_name)
            else:
                self.on_frame(time.time_ns(), can_id, b"", True, None, F_EXT if extended else 0, 0, self.bus_name)
        except Exception:
            self.log_errors += 1
        return True

    def recv(self, timeout_s: float = 0.0) -> list[can.Message]:
        """Every frame for the drive that arrived within `timeout_s` (all pending ones, at least one if
        any came). Sideband frames go to their taps; the rest of the bookkeeping is here."""
        msgs = []
        try:
            if self._batch is not None:
                msgs = self._batch(timeout_s)
            else:
                m = self.bus.recv(timeout_s)
                while m is not None:
                    msgs.append(m)
                    m = self.bus.recv(0.0)
        except (can.CanError, OSError) as e:
            self._recv_failed(e)
        if self._rx_dropped is not None:
            self._check_rx_dropped()
        if not msgs:
            return msgs
        self.frames_rx += len(msgs)
        return self._take(msgs)

    def _recv_failed(self, e: Exception) -> None:
        """Count a failed receive; say so at the 1st, 10th, 100th and 1000th (a bus gone bad must not flood the log)."""
        self.recv_errors += 1
        if self.recv_errors in (1, 10, 100, 1000):
            self.on_event("error", f"CAN receive failed ({self.recv_errors} so far): {_first_line(e)}")

    def recv_frames(self, timeout_s: float = 0.0) -> list[tuple[int, bytes]]:
        """`recv`, with the frames for the drive as (CAN ID, data bytes): the same frames, logged, tapped and counted
        the same. On a bus with `recv_frames` (the loopback bus) a plain classic frame arrives as a tuple and no
        Message is built for it (one is, for a tap); on any other bus this is `recv`'s frames as pairs."""
        raw = self._raw
        if raw is None:
            return [(m.arbitration_id, bytes(m.data)) for m in self.recv(timeout_s)]
        items: list[Any] = []
        try:
            items = raw(timeout_s)
        except (can.CanError, OSError) as e:
            self._recv_failed(e)
        if self._rx_dropped is not None:
            self._check_rx_dropped()
        if not items:
            return []
        self.frames_rx += len(items)
        batch = self._log_rx_batch
        if batch is not None and self.on_frame is self._log_rx_for:  # (not when on_frame was replaced since)
            # the common case, every frame a plain classic tuple for the drive (no tap): the log gets them in one call
            out = []
            taps, cbits = self.taps, _CLASSIC_BITS
            n_bits = 0
            for it in items:
                if type(it) is not tuple or it[1] in taps:
                    break
                data = it[2]
                b = cbits.get(len(data))
                if b is None:
                    b = cbits[len(data)] = nominal_bits(len(data), False, False, False)
                n_bits += b
                out.append((it[1], data))
            else:
                try:
                    self.log_errors += batch(items, self._raw_bus)
                except Exception:
                    self.log_errors += len(items)
                self.bits += n_bits
                return out
        out = []
        log, taps, bus, clock, bits = self.on_frame, self.taps, self._raw_bus, time.time_ns, _BITS
        n_bits = 0
        for it in items:
            if type(it) is tuple:
                ts, cid, data = it
                b = bits.get((len(data), False, False, False))
                n_bits += b if b is not None else nominal_bits(len(data), False, False, False)
                try:  # (the stamp as recv logs it: from the Message's timestamp, stamp / 1e9)
                    log(clock(), cid, data, False, int(ts / 1e9 * 1e9) if ts else None, 0, len(data), bus)
                except Exception:
                    self.log_errors += 1
                tap = taps.get(cid)
                if tap is not None:
                    tap(self._raw_message(ts, cid, data))
                    continue
                out.append((cid, data))
            else:
                for m in self._take([it]):
                    out.append((m.arbitration_id, m.data if type(m.data) is bytes else bytes(m.data)))
        self.bits += n_bits
        return out

    def _take(self, msgs: list[can.Message]) -> list[can.Message]:
        """Log, count and tap received frames; the rest, for the drive."""
        out = []
        log, taps, name, clock = self.on_frame, self.taps, self.bus_name, time.time_ns
        names = self._channel_names
        bits = _BITS
        n_bits = 0
        last_ch: Any = None  # (a batch comes from one channel: its name is looked up once)
        last_name = name
        for m in msgs:
            data: Any = m.data
            if type(data) is not bytes:
                data = bytes(data)
            ch = m.channel
            if ch is None:
                bus = name
            elif ch is last_ch:
                bus = last_name
            else:
                try:
                    got = names.get(ch)  # (a channel's one-word name, once per channel, not once per frame)
                    if got is None:
                        got = names[ch] = "_".join(str(ch).split())
                except TypeError:  # (a channel python-can cannot hash)
                    got = "_".join(str(ch).split())
                bus = last_name = got
                last_ch = ch
            ext, fd, brs, err, rtr = m.is_extended_id, m.is_fd, m.bitrate_switch, m.is_error_frame, m.is_remote_frame
            esi = m.error_state_indicator
            ts = m.timestamp
            if not (ext or fd or brs or err or rtr or esi):
                # a plain classic data frame, nearly every frame: flags 0, and no frame kind to count apart
                b = bits.get((len(data), False, False, False))  # (nominal_bits' cache, inline)
                n_bits += b if b is not None else nominal_bits(len(data), False, False, False)
                try:
                    log(clock(), m.arbitration_id, data, False, int(ts * 1e9) if ts else None, 0, m.dlc, bus)
                except Exception:
                    self.log_errors += 1
                tap = taps.get(m.arbitration_id)
                if tap is not None:
                    tap(m)
                    continue
                out.append(m)
                continue
            b = bits.get((len(data), ext, fd, brs))
            n_bits += b if b is not None else nominal_bits(len(data), ext, fd, brs)
            try:
                log(clock(), m.arbitration_id, data, False, int(ts * 1e9) if ts else None,
                    F_EXT * ext | F_RTR * rtr | F_ERR * err | F_FD * fd | F_BRS * brs | F_ESI * esi, m.dlc, bus)
            except Exception:
                self.log_errors += 1
            if err or rtr or (ext and not self.accept_extended):
                self.other_frames += 1  # a 29-bit ID equal to one of ours is another node's frame
                continue
            tap = taps.get(m.arbitration_id) if not (ext or fd) else None  # sidebands are classic
            if tap is not None:
                tap(m)
                continue
            out.append(m)
        self.bits += n_bits
        return out

    def _check_rx_dropped(self) -> None:
        assert self._rx_dropped is not None
        try:
            n = int(self._rx_dropped())
        except Exception:
            return
        if n > self.rx_dropped:
            new, self.rx_dropped = n - self.rx_dropped, n
            now = time.monotonic()
            if now - self._rx_dropped_said >= 1.0:  # at most one event a second
                self._rx_dropped_said = now
                self.on_event("warning", f"the bus lost {new} frame(s) before this host read them (it fell behind); "
                                         f"{n} so far")

    def counters(self) -> dict[str, int]:
        return {"frames_tx": self.frames_tx, "frames_rx": self.frames_rx, "send_errors": self.send_errors,
                "recv_errors": self.recv_errors, "other_frames": self.other_frames, "log_errors": self.log_errors,
                "rx_dropped": self.rx_dropped, "bits": self.bits}
