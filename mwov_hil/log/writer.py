"""`RunLogger`: the 1 kHz control thread hands records to a bounded queue; a writer thread writes MCAP.

Hot path (control thread): every logging method only appends a tuple to a `collections.deque` after a
length check (~0.3 us) and never blocks, serialises, allocates buffers or takes a lock. When the
queue is full the record is dropped and counted; the writer thread reports drops as a warning on
/events and in the "summary" metadata.

Writer thread: drains the queue, encodes, writes zstd chunks, and closes a chunk every
`flush_interval_s` (default 50 ms) through an unbuffered fd, so a SIGKILL loses at most about one
flush interval plus what is still queued. `close()` (idempotent, safe from a signal handler or a
`finally:`) stops the thread after it has drained the queue, writes the "summary" metadata and the
MCAP footer, and returns a `LogSummary`.

Arguments are queued by reference, not copied (copying would cost the control thread): pass tuples
or arrays the caller does not mutate afterwards.
"""

from __future__ import annotations

import atexit
import itertools
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

from mwov_hil import __version__
from mwov_hil.log import channels as ch
from mwov_hil.log import metadata as md
from mwov_hil.log.errors import LogError
from mwov_hil.log.parts import (
    INDEX_SUFFIX,
    SplitPolicy,
    create_part,
    create_run_dir,
    write_index,
)
from mwov_hil.log.run_file import STAMPS, RunFile, create_log_path, sanitise, utc_stamp

if TYPE_CHECKING:
    from mwov_hil.log.foxglove_live import FoxgloveLive
    from mwov_hil.log.rerun_live import RerunLive

MODES = ("sim", "hil", "hil-lockstep")
#: the run's clock per mode (run_file.RunFile): the simulation passes run-clock stamps itself
CLOCK_OF_MODE = {"sim": "run", "hil": "wall", "hil-lockstep": "lockstep"}
#: the closing event's level per way a run ended
END_LEVELS = {"end": "info", "signal": "warning", "fault": "error"}
#: ~8 s of the realistic 1 kHz mix (about 8,400 messages/s) before anything is dropped
DEFAULT_MAX_QUEUE = 1 << 16
DEFAULT_FLUSH_S = 0.05
_POLL_S = 0.005  # writer wake-up when idle (2 ms cost ~1 % more CPU and did not lower the loop lateness)
_YIELD_EVERY = 64  # records between GIL yields while draining a backlog


@dataclass
class LogSummary:
    path: Path
    messages_written: int
    dropped: int
    bytes: int
    counts: dict[str, int] = field(default_factory=dict)
    error: str | None = None
    #: the file has no footer (the writer died or a write failed): `mwov-hil recover` reads it
    torn: bool = False
    #: the bus load measured from the frames written (log/bus_load.py), as in the summary metadata
    bus_load: dict[str, Any] | None = None


def controller_has_nn(controller: str) -> bool:
    """Fallback when neither the caller nor the config says: our network controllers are nnasmc*."""
    return str(controller).startswith("nnasmc")


def run_metadata(mode: str, start_ns: int, scenario: str, controller: str, has_nn: bool) -> dict[str, Any]:
    return {
        "mode": mode,
        "start_utc": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(start_ns / 1e9))
        + f".{start_ns % 10**9 // 1000:06d}Z",
        "start_ns": start_ns,
        "scenario": scenario,
        "controller": controller,
        "has_nn": bool(has_nn),
        "mwov_hil": __version__,
        "stamps": STAMPS,
    }


def start_run_file(log_dir: Path, scenario: str, controller: str, *, mode: str, config: Mapping[str, Any] | None,
                   attachments: Mapping[str, bytes] | None, has_nn: bool | None, start_ns: int,
                   split: SplitPolicy | None = None, ros2: bool = False) -> RunFile:
    """Create the file and write everything known before the first message: metadata and attachments.

    With an active `split` policy the run is a directory of parts (log/parts.py) and this is part 1;
    the metadata and attachments are kept on the RunFile (`header_metadata`, `header_attachments`) to
    open every later part with. `ros2`: the ROS 2 channels too (ros2_live.py)."""
    if mode not in MODES:
        raise LogError(f"unknown log mode {mode!r}; choose from {', '.join(MODES)}")
    config = dict(config or {})
    if has_nn is None:
        has_nn = bool(config["has_nn"]) if "has_nn" in config else controller_has_nn(controller)
    if split is not None and split.active:
        run_dir = create_run_dir(Path(log_dir), f"{utc_stamp(start_ns)}_{sanitise(scenario)}_{sanitise(controller)}")
        path, fd = create_part(run_dir, 1)
    else:
        path, fd = create_log_path(Path(log_dir), scenario, controller, start_ns)
    rf = RunFile(path, fd, start_ns=start_ns, clock=CLOCK_OF_MODE[mode], ros2=ros2)
    rf.header_metadata = {"run": run_metadata(mode, start_ns, scenario, controller, has_nn), "config": config,
                          "versions": md.versions(), "git": md.git_state()}
    rf.header_attachments = dict(attachments or {})
    try:
        for name, values in rf.header_metadata.items():
            rf.write_metadata(name, values)
        if split is not None and split.active:
            rf.write_metadata("part", part_metadata(path.parent.name, 1, None, split))
        for name, data in rf.header_attachments.items():
            rf.write_attachment(name, data, start_ns)
    except OSError as e:
        rf.abandon()
        raise LogError(f"cannot write log file {path}: {e.strerror}") from None
    return rf


def part_metadata(run: str, index: int, previous: str | None, split: SplitPolicy) -> dict[str, Any]:
    """The "part" metadata record of a split run's part: which run, which part, what came before."""
    return {"run": run, "index": index, "previous": previous, "split_minutes": split.minutes, "split_mb": split.mb,
            "index_file": f"{run}{INDEX_SUFFIX}"}


def open_run_log(log_dir: Path, scenario: str, controller: str, *, mode: str, config: dict,
                 attachments: dict[str, bytes], has_nn: bool | None = None, max_queue: int = DEFAULT_MAX_QUEUE,
                 flush_interval_s: float = DEFAULT_FLUSH_S, live: "RerunLive | None" = None,
                 start_ns: int | None = None, split: SplitPolicy | None = None,
                 foxglove: "FoxgloveLive | None" = None, ros2: bool = False,
                 idle_s: float | None = None, inline: bool = False) -> "RunLogger":
    """Create `log_dir/<UTC>_<scenario>_<controller>.mcap` and start its writer thread.

    `has_nn` (does the controller have a network, i.e. is its nn_active column meaningful) defaults
    to `config["has_nn"]`, else to the controller's name. `live` streams the cycles to Rerun from the
    writer thread. `split` writes a directory of parts instead (log/parts.py). `foxglove` gets every
    message written (a live Foxglove server, foxglove_live.py). `ros2` also writes the ROS 2 channels
    (ros2_live.py). `idle_s`, `inline`: see RunLogger. Raises LogError for a bad mode or an
    unwritable directory.
    """
    _check_idle(idle_s)  # (before the file exists)
    start = time.time_ns() if start_ns is None else int(start_ns)
    rf = start_run_file(log_dir, scenario, controller, mode=mode, config=config, attachments=attachments,
                        has_nn=has_nn, start_ns=start, split=split, ros2=ros2)
    return RunLogger(rf, max_queue=max_queue, flush_interval_s=flush_interval_s, live=live, split=split,
                     foxglove=foxglove, idle_s=idle_s, inline=inline)


def _check_idle(idle_s: float | None) -> float | None:
    if idle_s is not None and not (isinstance(idle_s, (int, float)) and 0 < idle_s <= 10):
        raise LogError(f"idle_s must be in (0, 10] s, got {idle_s!r}")
    return None if idle_s is None else float(idle_s)


class RunLogger:
    """See the module docstring. Create with `open_run_log`.

    :param idle_s: None (default): an idle writer thread looks at the queue every 5 ms, for producers that log
        record by record (a control thread must not pay a wake-up call per record). A number: the producer hands
        records in batches and calls `wake()` after each; the idle thread sleeps until woken, the next flush or
        `idle_s`, whichever comes first, instead of 200 wake-ups a second (the log writer process, which drains
        the control loop's ring every 20 ms).
    :param inline: no writer thread: the producer writes in its own thread, through `handlers` (or the logging
        methods, then `pump`), and `close` finishes the file in the caller's thread. For a process that does
        nothing but log (the log writer process): a second thread there only adds its hand-offs (the queue, a
        tuple per record, a wake-up per batch, GIL switches): measured, they were about a third of that
        process's CPU at 1 kHz (docs/performance.md)."""

    def __init__(self, run_file: RunFile, *, max_queue: int = DEFAULT_MAX_QUEUE,
                 flush_interval_s: float = DEFAULT_FLUSH_S, live: "RerunLive | None" = None,
                 split: SplitPolicy | None = None, foxglove: "FoxgloveLive | None" = None,
                 idle_s: float | None = None, inline: bool = False) -> None:
        if max_queue < 1:
            raise LogError(f"max_queue must be >= 1, got {max_queue}")
        self._idle_s = _check_idle(idle_s)
        self._wake = threading.Event()
        self.split = split if split is not None and split.active else None
        #: the run: its file, or the directory of a split run's parts
        self.path: Path = run_file.path.parent if self.split else run_file.path
        self._file = run_file
        self._q: deque = deque()
        self._max = int(max_queue)
        self._drops = itertools.count()  # next() is atomic under the GIL, `+= 1` is not
        self._drop_peeks = 0
        self._dropped_seen = 0
        self._flush_s = float(flush_interval_s)
        self._live = live
        self._foxglove = foxglove
        self._foxglove_said = False
        if foxglove is not None:
            run_file.tee = foxglove.put
        self._summary: dict[str, Any] = {}
        self._stopping = False  # a plain attribute, not an Event: close() may run inside a signal handler
        self._result: LogSummary | None = None
        self._error: str | None = None
        self._bad = 0
        self._discarded = 0  # records drained unwritten after a write error
        self._failed = False  # a write failed: nothing more is written
        self._reported = 0  # drops said on /events so far
        self._next_flush = 0.0
        self.queue_peak = 0
        f = run_file
        # bound methods the control thread puts at the head of each tuple (the writer calls item[0](*item[1:]))
        from mwov_hil.log.bus_load import RunLoadMeter

        self._load = RunLoadMeter(run_file.header_metadata.get("config"))
        self._h_can = self._on_can
        self._h_cycle = self._on_cycle if live is not None else f.cycle
        self._h_cmd = f.wheel_command
        self._h_fb = self._fb_then_roll if self.split else f.wheel_feedback
        self._final_t_s: float | None = None
        self._h_truth = self._on_truth if live is not None else f.truth
        self._h_event = self._on_event if live is not None else f.event
        if live is not None and hasattr(live, "set_name"):
            live.set_name(self.path.stem)  # the recording is named after the run
        if self.split:
            self._write_index(False)
        self._thread: threading.Thread | None = None
        if inline:
            self._next_flush = time.monotonic() + self._flush_s
        else:
            self._thread = threading.Thread(target=self._run, name=f"mcap-writer:{self.path.name}", daemon=True)
        # daemon so a forgotten close() cannot hang interpreter exit; atexit still finishes the file
        atexit.register(self._atexit)
        if self._thread is not None:
            self._thread.start()

    # ---- hot path: control thread ---------------------------------------------------------------
    def can(self, t_ns: int, can_id: int, data: bytes, tx: bool, bus_t_ns: int | None = None, flags: int = -1,
            dlc: int = -1, bus: str = "") -> None:
        if len(self._q) < self._max:
            self._q.append((self._h_can, t_ns, can_id, data, tx, bus_t_ns, flags, dlc, bus))
        else:
            next(self._drops)

    def cycle(self, t_ns: int, values: tuple) -> None:
        """values: one CYCLE_FIELDS tuple (records.py)."""
        if len(self._q) < self._max:
            self._q.append((self._h_cycle, t_ns, values))
        else:
            next(self._drops)

    def wheel_command(self, t_ns: int, torques_nm: Sequence[float], counter: int) -> None:
        if len(self._q) < self._max:
            self._q.append((self._h_cmd, t_ns, torques_nm, counter))
        else:
            next(self._drops)

    def wheel_feedback(self, t_ns: int, angles_rad: Sequence[float], velocities_rad_s: Sequence[float],
                       counters: Any, status: Any, age_cycles: Any) -> None:
        """Four wheels in one message; counters/status/age_cycles: 4 ints each (a single int is broadcast)."""
        if len(self._q) < self._max:
            self._q.append((self._h_fb, t_ns, angles_rad, velocities_rad_s, counters, status, age_cycles))
        else:
            next(self._drops)

    def truth(self, t_ns: int, t_s: float, x: float, y: float, phi: float) -> None:
        """Ground-truth pose (emulator) valid at controller time t_s."""
        if len(self._q) < self._max:
            self._q.append((self._h_truth, t_ns, t_s, x, y, phi))
        else:
            next(self._drops)

    def event(self, t_ns: int, level: str, message: str, **fields: Any) -> None:
        """level: debug/info/warning/error/fatal; fields are appended to the text as JSON."""
        if len(self._q) < self._max:
            self._q.append((self._h_event, t_ns, level, message, fields))
        else:
            next(self._drops)

    @staticmethod
    def now_ns() -> int:
        return time.time_ns()

    # ---- not hot ---------------------------------------------------------------------------------
    def room(self) -> int:
        """How many more records the queue takes before it drops: a producer that can wait (the writer
        process, whose ring is the buffer the control loop sees) takes no more than this."""
        if self._thread is None or not self._thread.is_alive():  # inline, or the writer thread has ended (an
            return self._max  # error): never make a producer wait
        return max(0, self._max - len(self._q))

    def set_summary(self, summary: dict) -> None:
        """End-of-run summary (metrics, timing, counters), written as metadata "summary" at close."""
        self._summary = dict(summary)

    @property
    def dropped(self) -> int:
        """Drops counted by the writer thread at its last flush (exact after close())."""
        return self._result.dropped if self._result is not None else self._dropped_seen

    def wake(self) -> None:
        """Records were handed over (with `idle_s`): the writer thread takes them now. Not from a signal handler
        (an Event's lock); close() needs no wake-up, the idle thread looks again within `idle_s` or the flush."""
        self._wake.set()

    def close(self, timeout_s: float = 30.0) -> LogSummary:
        """Drain, write the summary metadata and footer, stop the thread. Idempotent."""
        if self._result is not None:
            return self._result
        self._stopping = True
        self._max = 0  # records logged after close are counted as drops, never queued
        if threading.current_thread() is self._thread:
            return LogSummary(
                self.path, self._file.messages_written, 0, 0, error="close() called from the writer thread"
            )
        if self._thread is None:  # inline: the last pass and the footer, here
            failed = True
            try:
                self._write_queued(False)
                self._flush_if_due(True)
                failed = self._failed
            except Exception as e:  # (as _run)
                self._error = f"writer failed: {type(e).__name__}: {e}"
            finally:
                self._finish(failed)
            return self._closed()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            return LogSummary(self.path, self._file.messages_written, self.dropped, 0,
                              error=f"writer did not finish within {timeout_s} s")
        return self._closed()

    def _closed(self) -> LogSummary:
        try:
            atexit.unregister(self._atexit)
        except Exception:
            pass
        assert self._result is not None
        return self._result

    def __enter__(self) -> "RunLogger":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _atexit(self) -> None:
        if self._result is None:
            self.close()

    # ---- writer thread ---------------------------------------------------------------------------
    def _peek_drops(self) -> int:
        """Writer thread only. count() has no getter: next() returns drops + earlier peeks, then counts this one."""
        n = next(self._drops) - self._drop_peeks
        self._drop_peeks += 1
        self._dropped_seen = n
        return n

    # ---- split runs (writer thread) ----------------------------------------------------------------
    def _fb_then_roll(self, t_ns: int, angles_rad: Sequence[float], velocities_rad_s: Sequence[float],
                      counters: Any, status: Any, age_cycles: Any) -> None:
        """A cycle's last record: the cycle boundary where a split run rolls to its next part."""
        f = self._file
        f.wheel_feedback(t_ns, angles_rad, velocities_rad_s, counters, status, age_cycles)
        sp = self.split
        assert sp is not None
        due = sp.mb is not None and f.part_bytes >= sp.mb * 1e6
        if not due and sp.minutes is not None and f.part_first_t_s is not None and f.last_t_s is not None:
            # the part holds cycles first..last, each one period long: roll when they fill N minutes
            due = f.last_t_s + f.period_s - f.part_first_t_s >= sp.minutes * 60.0 - 1e-9
        if due and not self._is_final(f.last_t_s):
            self._roll()

    def _is_final(self, t_s: float | None) -> bool:
        """Is this the run's last cycle (from the scenario in the config metadata)? Rolling after it
        would leave a part with only the shutdown's frames."""
        if self._final_t_s is None:
            sc = self._file.header_metadata.get("config", {}).get("scenario")
            try:
                rate = float(sc["rate_hz"])  # type: ignore[index]
                steps = round(float(sc["duration_s"]) * rate)  # type: ignore[index]
                self._final_t_s = (steps - 1) / rate
            except (TypeError, KeyError, ValueError, ZeroDivisionError):
                self._final_t_s = math.inf
        return t_s is not None and t_s >= self._final_t_s - 1e-9

    def _roll(self) -> None:
        f = self._file
        sp = self.split
        assert sp is not None
        index = len(f.closed_parts) + 2
        path, fd = create_part(self.path, index)
        prev = f.path.name
        meta = {**f.header_metadata, "part": part_metadata(self.path.name, index, prev, sp)}
        done = f.roll(path, fd, meta, f.header_attachments)
        self._write_index(False)
        f.event(time.time_ns(), "info", f"log part {index}: the run continues from {prev}",
                {"kind": "log_part", "part": index, "previous": prev, "previous_messages": done["messages"]})

    def _write_index(self, complete: bool, stopped_by: str | None = None) -> None:
        f = self._file
        parts = [{"index": i + 1, "state": "closed", **p} for i, p in enumerate(f.closed_parts)]
        if not complete or f.path.name not in {p["file"] for p in parts}:
            parts.append({"index": len(parts) + 1, "file": f.path.name, "state": "closed" if complete else "writing",
                          "messages": f.part_messages, "bytes": f.part_bytes, "first_t_s": f.part_first_t_s,
                          "last_t_s": f.last_t_s})
        run = f.header_metadata.get("run", {})
        assert self.split is not None
        try:
            write_index(self.path, {"run": self.path.name, "scenario": run.get("scenario"),
                                    "controller": run.get("controller"), "mode": run.get("mode"),
                                    "start_utc": run.get("start_utc"), "split": self.split.to_dict(),
                                    "complete": complete, "stopped_by": stopped_by, "parts": parts})
        except OSError as e:  # the parts are the log; the index only helps finding them (naming rule)
            self._note(f, "warning", "cannot write the split-run index", error=e.strerror or str(e))

    def _on_can(self, t_ns: int, can_id: int, data: bytes, tx: bool, bus_t_ns: int | None = None, flags: int = -1,
                dlc: int = -1, bus: str = "") -> None:
        self._file.can(t_ns, can_id, data, tx, bus_t_ns, flags, dlc, bus)
        # never raises (a frame it cannot time counts)
        self._load.can(t_ns, can_id, data, tx, bus_t_ns, flags, dlc, bus)

    def _on_cycle(self, t_ns: int, values: tuple) -> None:
        self._file.cycle(t_ns, values)
        self._live_call("cycle", t_ns, values)

    def _on_truth(self, t_ns: int, t_s: float, x: float, y: float, phi: float) -> None:
        self._file.truth(t_ns, t_s, x, y, phi)
        self._live_call("truth", t_s, x, y, phi)

    def _on_event(self, t_ns: int, level: str, message: str, fields: Mapping[str, Any]) -> None:
        self._file.event(t_ns, level, message, fields)
        self._live_call("event", t_ns, level, message, dict(fields))

    def _live_call(self, name: str, *args: Any) -> None:
        live = self._live
        if live is None:
            return
        try:
            getattr(live, name)(*args)
        except Exception as e:  # a viewer problem must never stop the log
            self._live = None
            self._file.event(
                time.time_ns(), "warning", "rerun live view stopped", {"error": f"{type(e).__name__}: {e}"}
            )

    def _run(self) -> None:
        failed = True
        try:
            failed = self._loop()
        except BaseException as e:  # a bug or an unexpected library error: still end with a result
            self._error = f"writer thread failed: {type(e).__name__}: {e}"
        finally:
            self._finish(failed)

    def _loop(self) -> bool:
        """Drain, write and flush until close(); returns True if writing failed."""
        q = self._q
        mono = time.monotonic
        self._next_flush = mono() + self._flush_s
        while True:
            stopping = self._stopping  # read before draining: everything queued before close() gets written
            self._write_queued(True)
            self._flush_if_due(stopping)
            if stopping and not q:
                break
            if not q:
                if self._idle_s is None:
                    time.sleep(_POLL_S)
                else:  # (a wake() between the wait and the clear is not lost: its records are queued before it)
                    self._wake.wait(min(self._idle_s, max(self._next_flush - mono(), 0.0)))
                    self._wake.clear()
        return self._failed

    def _write_queued(self, yield_gil: bool) -> None:
        """Write every queued record (the writer thread, or `pump`). `yield_gil`: a thread beside a control thread
        lets it take the GIL every _YIELD_EVERY records, and stops at the flush deadline."""
        f, q = self._file, self._q
        pop = q.popleft
        mono = time.monotonic
        if len(q) > self.queue_peak:
            self.queue_peak = len(q)
        failed = self._failed
        n = 0
        while q:
            item = pop()
            if failed:
                self._discarded += 1
                continue
            try:
                item[0](*item[1:])
            except Exception as e:
                self.record_failed(e, getattr(item[0], "__name__", "?"), f)
                failed = self._failed
            n += 1
            if yield_gil and n % _YIELD_EVERY == 0:
                time.sleep(0)  # let the control thread take the GIL during a long drain
                if mono() >= self._next_flush:
                    break

    def record_failed(self, e: Exception, kind: Any, f: RunFile | None = None) -> None:
        """A record's write raised `e`. An OSError (disk full, I/O error) stops the writing: this record and every
        later one are counted as discarded (`failed`); anything else is a malformed record, skipped and said once
        on /events. The writer thread's policy, and an inline producer's (`handlers`)."""
        f = f or self._file
        if isinstance(e, OSError):
            self._failed = True
            self._discarded += 1
            self._error = f"write failed: {e.strerror or e}"
            return
        self._bad += 1
        if self._bad == 1:
            self._note(f, "error", "malformed log record skipped", error=f"{type(e).__name__}: {e}", kind=str(kind))

    def _flush_if_due(self, stopping: bool) -> None:
        """At the flush interval (and when stopping): say new drops, tick the live view, close the chunk."""
        now = time.monotonic()
        if self._failed or not (now >= self._next_flush or stopping):
            return
        f = self._file
        try:
            d = self._peek_drops()
            if d != self._reported:
                f.event(time.time_ns(), "warning", "log queue full: messages dropped",
                        {"dropped": d - self._reported, "dropped_total": d})
                self._reported = d
            if self._live is not None:
                self._live_call("tick")
            if self._foxglove is not None and self._foxglove.error and not self._foxglove_said:
                self._foxglove_said = True  # a viewer problem never stops the log: say it once
                f.event(time.time_ns(), "warning", "foxglove live view stopped", {"error": self._foxglove.error})
            f.flush()
        except OSError as e:
            self._failed = True
            self._error = f"write failed: {e.strerror or e}"
        self._next_flush = now + self._flush_s

    # ---- inline (no writer thread): the log writer process ----------------------------------------
    @property
    def failed(self) -> bool:
        """A write failed: nothing more is written (records handed over count as discarded: `discard`)."""
        return self._failed

    def discard(self, n: int) -> None:
        """Count `n` records an inline producer took and did not write (after a failed write)."""
        self._discarded += n

    def handlers(self, load_by_batch: bool = False) -> tuple[Callable[..., None], ...]:
        """Inline logger: the writers behind can, cycle, wheel_command, wheel_feedback, truth and event, with the
        same arguments, except event's fields, one mapping: a producer in the writing thread calls them directly
        (no queue, no tuple per record) and hands what they raise to `record_failed`. Each writes at once; `pump`
        closes the chunk when the flush is due. `load_by_batch`: the can writer leaves the bus-load meter out; the
        producer hands it the frames written, in order, as arrays (`load_meter.add_classic`)."""
        if self._thread is not None:
            raise LogError("handlers() is for an inline RunLogger (the writer thread owns the file)")
        h_can = self._file.can if load_by_batch else self._h_can
        return h_can, self._h_cycle, self._h_cmd, self._h_fb, self._h_truth, self._h_event

    @property
    def run_file(self) -> RunFile:
        """The file an inline producer writes (RunFile.can_records, put_record): not for a threaded logger."""
        if self._thread is not None:
            raise LogError("run_file is for an inline RunLogger (the writer thread owns the file)")
        return self._file

    @property
    def load_meter(self) -> Any:
        """The run's bus-load meter (log/bus_load.RunLoadMeter): an inline producer's `handlers(load_by_batch=True)`
        feeds it."""
        return self._load

    def pump(self) -> None:
        """Inline logger: write what the logging methods queued, close the chunk when the flush interval has passed.
        Call it after each batch (the log writer process: after each drain of the ring)."""
        if self._thread is not None or self._result is not None:
            return
        try:
            self._write_queued(False)
            self._flush_if_due(False)
        except Exception as e:  # as the writer thread: a bug or an unexpected library error stops the writing
            self._error = f"writer failed: {type(e).__name__}: {e}"
            self._failed = True

    def _note(self, f: RunFile, level: str, message: str, **fields: Any) -> None:
        try:
            f.event(time.time_ns(), level, message, fields)
        except Exception:
            pass

    def _closing_event(self, f: RunFile) -> None:
        """Every run's log ends with an event that says how it ended (the summary says why in detail)."""
        s = self._summary
        how = str(s.get("stopped_by") or "unknown")
        fields: dict[str, Any] = {"stopped_by": how, "cycles": f.counts.get(ch.CONTROL, 0)}
        if s.get("fault"):
            fields["fault"] = s["fault"]
        if f.truth_after_end:
            fields["truth_after_end"] = f.truth_after_end
        now = time.time_ns()
        f.event(now, END_LEVELS.get(how, "warning"), f"run end: {how}", fields)
        self._live_call("event", now, END_LEVELS.get(how, "warning"), f"run end: {how}", fields)

    def _finish(self, failed: bool) -> None:
        f = self._file
        dropped = self._peek_drops() + self._discarded  # queued but never written count as dropped too
        nbytes = 0
        if not failed:
            try:
                f.drop_held_truth()
                self._closing_event(f)
            except Exception as e:
                self._error = f"write failed: {getattr(e, 'strerror', None) or e}"
                failed = True
        if self._live is not None:  # after the closing event, which the live view shows too
            try:
                self._live.close()
            except Exception:
                pass
        fox = self._foxglove
        if fox is not None:
            f.tee = None
            fox.close()
        torn = False
        if not failed:
            try:
                log_info = {"messages_written": f.messages_written, "dropped": dropped, "malformed": self._bad,
                            "queue_peak": self.queue_peak, "channel_counts": dict(f.counts),
                            "flush_interval_s": self._flush_s, **f.clock_info()}
                if self.split:
                    log_info["parts"] = len(f.closed_parts) + 1
                if fox is not None:
                    log_info["foxglove"] = fox.stats()
                bus_load = self._load.summary()
                f.write_metadata("summary", {**self._summary, "bus_load": bus_load, "log": log_info})
                nbytes = f.finish()
                if self.split:
                    self._write_index(True, str(self._summary.get("stopped_by") or "unknown"))
                    nbytes += sum(int(p["bytes"]) for p in f.closed_parts)
            except Exception as e:
                self._error = f"write failed: {getattr(e, 'strerror', None) or e}"
                f.abandon()
                torn = True
        else:
            f.abandon()
            torn = True
        try:
            nbytes = nbytes or (f.path.stat().st_size + sum(int(p["bytes"]) for p in f.closed_parts))
        except OSError:
            pass
        measured: dict[str, Any] | None
        try:
            measured = self._load.summary()
        except Exception:  # noqa: BLE001 (the measurement is not worth a lost result)
            measured = None
        self._result = LogSummary(self.path, f.messages_written, dropped, nbytes, dict(f.counts), self._error, torn,
                                  measured)
