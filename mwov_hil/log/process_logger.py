"""The run log written by a separate process, fed from the control loop through a shared-memory ring.

`ProcessRunLogger` has the RunLogger API the runtime calls (can, cycle, wheel_command,
wheel_feedback, truth, event, set_summary, close, path). Each call packs one fixed-layout record into
the ring (about 1-2 us); `python -m mwov_hil.log.process_writer` drains the ring into an ordinary
RunLogger in its own process, so serialisation, compression and Rerun streaming never take the
controller's GIL.

Crash behaviour: the writer survives its parent. If the controller is SIGKILLed, the writer notices
(its parent changes), drains what is in the ring and finalises a valid indexed MCAP: nothing that
reached the ring is lost. If the writer itself is killed, the file is torn at its last 100 ms flush
and `mwov-hil recover` applies; `close()` then says so in `LogSummary.error`, with how many records
never reached the writer, and the run's last line and exit code tell the user (cli/run_cmd.py).
The ring is an anonymous memfd (log/ring.py): nothing is left in /dev/shm whoever dies.
"""

from __future__ import annotations

import base64
import json
import os
import select
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

from mwov_hil.log.errors import LogError
from mwov_hil.log.parts import SplitPolicy
from mwov_hil.records import CYCLE_FIELDS
from mwov_hil.log.ring import Ring
from mwov_hil.log.writer import LogSummary

T_CAN, T_CYCLE, T_CMD, T_FB, T_TRUTH, T_EVENT = 1, 2, 3, 4, 5, 6
F_CAN = struct.Struct("<qIBBq64shhB63s")  # t_ns, id, tx, len, bus_t_ns (-1: none), data, flags, dlc (-1: none), bus
F_CYCLE = struct.Struct(f"<q{len(CYCLE_FIELDS)}d")
F_CMD = struct.Struct("<q4dB")
F_FB = struct.Struct("<q4d4d4B4B4i")
F_TRUTH = struct.Struct("<q4d")
LEVELS = ("debug", "info", "warning", "error", "fatal")
#: slot = 16 header bytes + the largest payload (the cycle record), rounded up to 64 bytes
SLOT_SIZE = (16 + max(f.size for f in (F_CAN, F_CYCLE, F_CMD, F_FB, F_TRUTH)) + 63) // 64 * 64
assert all(16 + f.size <= SLOT_SIZE for f in (F_CAN, F_CYCLE, F_CMD, F_FB, F_TRUTH))


_I32_MIN, _I32_MAX = -(1 << 31), (1 << 31) - 1


class ProcessRunLogger:
    """Control-process side. Construct with `open_process_run_log`."""

    def __init__(self, proc: subprocess.Popen, ring: Ring, path: Path, foxglove_url: str | None = None) -> None:
        self.proc, self.ring, self.path = proc, ring, path
        #: where the live Foxglove server of the writer process listens (None without one)
        self.foxglove_url = foxglove_url
        self._summary: dict | None = None
        self._closed: LogSummary | None = None
        self._final_dropped = 0
        self._names: dict[str, bytes] = {}  # bus name -> its bytes (encoded once, not once per frame)
        w = ring.writer
        self._put_can, self._put_cycle = w(T_CAN, F_CAN), w(T_CYCLE, F_CYCLE)
        self._put_cmd, self._put_fb = w(T_CMD, F_CMD), w(T_FB, F_FB)
        self._put_cycle_packed = ring.stamped_copier(T_CYCLE, F_CYCLE)

    # -- the hot path: one pack_into each ---------------------------------------------------------
    def can(self, t_ns: int, can_id: int, data: bytes, tx: bool, bus_t_ns: int | None = None, flags: int = -1,
            dlc: int = -1, bus: str = "") -> None:
        name = self._names.get(bus)  # a channel name is at most 63 bytes here (loopback's limit is 64 characters)
        if name is None:
            name = self._names[bus] = bus.encode()
        self._put_can(t_ns, can_id, tx, len(data), -1 if bus_t_ns is None else bus_t_ns, data,
                      flags, dlc, len(name), name)

    def can_rx_frames(self, frames: list[tuple[int, int, bytes]], bus: str) -> int:
        """`can(time.time_ns(), can_id, data, False, stamp, 0, len(data), bus)` for each received plain classic
        frame (stamp ns, CAN ID, data) of the loopback bus (drives/io.py FrameIO.recv_frames hands a cycle's
        frames over at once), in order, the stamp as FrameIO gives it: the same records, one call. Returns how
        many failed (each is skipped, as a failing `can` would be)."""
        name = self._names.get(bus)
        if name is None:
            name = self._names[bus] = bus.encode()
        put, clock, ln, bad = self._put_can, time.time_ns, len(name), 0
        for ts, cid, data in frames:
            try:
                n = len(data)
                put(clock(), cid, False, n, int(ts / 1e9 * 1e9) if ts else -1, data, 0, n, ln, name)
            except Exception:
                bad += 1
        return bad

    def cycle(self, t_ns: int, values: tuple) -> None:
        self._put_cycle(t_ns, *values)

    def cycle_packed(self, t_ns: int, row: Any) -> None:
        """`cycle(t_ns, values)` of the values packed already as little-endian float64s (runtime/recorder.py packs
        the row once, into its block): the same record, copied."""
        self._put_cycle_packed(t_ns, row)

    def wheel_command(self, t_ns: int, torques_nm: Sequence[float], counter: int) -> None:
        self._put_cmd(t_ns, *torques_nm, counter & 0xFF)

    def wheel_feedback(self, t_ns: int, angles_rad, velocities_rad_s, counters, status, age_cycles) -> None:
        if isinstance(status, int):  # one status for all four wheels, as RunLogger accepts
            status = (status, status, status, status)
        try:  # the four wheels written out (every cycle); anything else goes the general way below
            c0, c1, c2, c3 = counters
            s0, s1, s2, s3 = status
            g0, g1, g2, g3 = age_cycles
            lo, hi = _I32_MIN, _I32_MAX
            if lo <= g0 <= hi and lo <= g1 <= hi and lo <= g2 <= hi and lo <= g3 <= hi:
                self._put_fb(t_ns, *angles_rad, *velocities_rad_s, c0 & 0xFF, c1 & 0xFF, c2 & 0xFF,
                              c3 & 0xFF, s0 & 0xFF, s1 & 0xFF, s2 & 0xFF, s3 & 0xFF, g0, g1, g2, g3)
                return
        except (TypeError, ValueError):
            pass
        self.ring.put(T_FB, F_FB, t_ns, *angles_rad, *velocities_rad_s, *(c & 0xFF for c in counters),
                      *(s & 0xFF for s in status), *(max(-(1 << 31), min(a, (1 << 31) - 1)) for a in age_cycles))

    def wheel_feedback_values(self, t_ns: int, a0: float, a1: float, a2: float, a3: float, v0: float, v1: float,
                              v2: float, v3: float, c0: int, c1: int, c2: int, c3: int, s0: int, s1: int, s2: int,
                              s3: int, g0: int, g1: int, g2: int, g3: int) -> None:
        """`wheel_feedback(t_ns, (a0..a3), (v0..v3), (c0..c3), (s0..s3), (g0..g3))` with the values one by one (the
        recorder's cycle row, every cycle: no tuples built and taken apart): the same record."""
        lo, hi = _I32_MIN, _I32_MAX
        try:
            if lo <= g0 <= hi and lo <= g1 <= hi and lo <= g2 <= hi and lo <= g3 <= hi:
                self._put_fb(t_ns, a0, a1, a2, a3, v0, v1, v2, v3, c0 & 0xFF, c1 & 0xFF, c2 & 0xFF, c3 & 0xFF,
                             s0 & 0xFF, s1 & 0xFF, s2 & 0xFF, s3 & 0xFF, g0, g1, g2, g3)
                return
        except (TypeError, ValueError):
            pass
        self.wheel_feedback(t_ns, (a0, a1, a2, a3), (v0, v1, v2, v3), (c0, c1, c2, c3), (s0, s1, s2, s3),
                            (g0, g1, g2, g3))

    def truth(self, t_ns: int, t_s: float, x: float, y: float, phi: float) -> None:
        self.ring.put(T_TRUTH, F_TRUTH, t_ns, t_s, x, y, phi)

    def event(self, t_ns: int, level: str, message: str, **fields: Any) -> None:
        blob = json.dumps({"t": t_ns, "l": level, "m": message, "f": fields}, default=str).encode()
        self.ring.put_bytes(T_EVENT, blob)

    # -- control ----------------------------------------------------------------------------------
    def set_summary(self, summary: dict) -> None:
        self._summary = summary

    @property
    def dropped(self) -> int:
        """Records the control loop could not put in the ring (it was full)."""
        return self._final_dropped if self._closed is not None else self.ring.dropped

    def close(self, timeout_s: float = 60.0) -> LogSummary:
        """Tell the writer to finish, wait for its answer, and return what it wrote. Never raises: a
        writer that died or did not answer is reported in `LogSummary.error` with what was lost."""
        if self._closed is not None:
            return self._closed
        p = self.proc
        died_before = p.poll()  # the writer died during the run (killed, out of memory, a bug)
        info: dict[str, Any] = {}
        try:
            if died_before is None:
                msg = {"cmd": "close", "summary": self._summary, "ring_dropped": self.ring.dropped}
                assert p.stdin is not None
                p.stdin.write(json.dumps(msg, default=str) + "\n")
                p.stdin.flush()
                line = _readline(p, timeout_s)
                info = json.loads(line) if line else {}
                if not isinstance(info, dict):
                    info = {}
        except (OSError, ValueError, LogError) as e:
            info = {"error": f"log writer process failed: {e}"}
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
        q = self.ring.q
        handed, taken = int(q[3]), int(q[4])  # records the loop put in the ring / the writer took out
        self._final_dropped = self.ring.dropped
        self.ring.close()
        if "path" not in info and "error" not in info:
            code = p.returncode
            how = f"killed by {_signame(-code)}" if code is not None and code < 0 else f"exit code {code}"
            info["error"] = (f"the log writer process died ({how}) before it finalised the log: the file is torn at "
                             f"its last flush and {handed - taken} record(s) never reached it; run `mwov-hil recover "
                             f"{self.path}`")
            info["lost_records"] = handed - taken
            info["torn"] = True
        self._closed = LogSummary(Path(info.get("path", self.path)), int(info.get("messages_written", 0)),
                                  int(info.get("dropped", 0)), int(info.get("bytes", 0)),
                                  dict(info.get("counts", {})), info.get("error"), bool(info.get("torn", False)),
                                  info.get("bus_load"))
        return self._closed


def _signame(sig: int) -> str:
    import signal

    try:
        return signal.Signals(sig).name
    except ValueError:
        return f"signal {sig}"


def _readline(p: subprocess.Popen, timeout_s: float) -> str:
    end = time.monotonic() + timeout_s
    out = p.stdout
    assert out is not None
    while time.monotonic() < end:
        r, _, _ = select.select([out], [], [], 0.1)
        if r or p.poll() is not None:
            return str(out.readline())
    raise LogError(f"log writer process did not answer within {timeout_s:g} s")


def open_process_run_log(log_dir: Path, scenario: str, controller: str, *, mode: str, config: dict,
                         attachments: Mapping[str, bytes], has_nn: bool | None = None,
                         rerun_url: str | None = None, slots: int = 1 << 15,
                         split: SplitPolicy | None = None, foxglove: Mapping[str, Any] | None = None,
                         ros2: bool = False) -> ProcessRunLogger:
    """Start the writer process, create the MCAP file there, and return the control-side logger.
    `split`: the writer process rolls the log into parts (log/parts.py); `path` is then the run's directory.
    `foxglove` ({"host", "port", "rate_hz"}): the writer process also serves every message it writes
    live over the Foxglove WebSocket protocol (foxglove_live.py); `foxglove_url` says where. `ros2`: the
    writer also writes the ROS 2 channels (ros2_live.py)."""
    ring = Ring.create(slot_size=SLOT_SIZE, slots=slots)  # SharedMemoryError (one line) if memory is short
    req = {"log_dir": str(log_dir), "scenario": scenario, "controller": controller, "mode": mode,
           "config": config, "has_nn": has_nn, "rerun_url": rerun_url,
           "split": split.to_dict() if split is not None and split.active else None,
           "foxglove": dict(foxglove) if foxglove else None, "ros2": bool(ros2),
           "attachments": {k: base64.b64encode(v).decode() for k, v in attachments.items()}}
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    try:
        proc = subprocess.Popen([sys.executable, "-m", "mwov_hil.log.process_writer", "--fd", str(ring.fd)],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
                                pass_fds=(ring.fd,),  # the ring has no name: the writer inherits it
                                start_new_session=True)  # Ctrl-C is the controller's to handle, not the writer's
    except OSError as e:
        ring.close()
        raise LogError(f"cannot start the log writer process: {e.strerror or e}") from None
    try:
        assert proc.stdin is not None
        proc.stdin.write(json.dumps(req, default=str) + "\n")
        proc.stdin.flush()
        line = _readline(proc, 60.0)
        info = json.loads(line) if line else {}
    except (OSError, ValueError, LogError) as e:
        proc.kill()
        proc.wait()
        ring.close()
        raise LogError(f"cannot start the log writer process: {e}") from None
    if not isinstance(info, dict) or "error" in info or "path" not in info:
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        ring.close()
        raise LogError(info.get("error", "log writer process exited without creating a file")
                       if isinstance(info, dict) else "log writer process answered nonsense")
    ring.close_fd()  # the writer has its own copy and our map its own reference: one fd less to inherit
    return ProcessRunLogger(proc, ring, Path(info["path"]), info.get("foxglove_url"))
