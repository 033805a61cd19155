"""The hardware seam: `DriveSystem` is the robot's four wheel drives as the controller node sees them.

One level above frames, like ros2_control's hardware interface. Lifecycle:

    UNCONFIGURED --configure()--> INACTIVE --activate()--> ACTIVE --deactivate()--> INACTIVE

- `configure(timeout_s)`: find the four drives on the bus, check what they are (protocol or firmware
  version), set them up (control modes, PDO maps, limits...). No torque is produced.
- `activate(timeout_s)`: bring them into their torque-producing state and confirm it on the bus
  (native ENABLE, ODrive `Set_Axis_State(CLOSED_LOOP_CONTROL)`, CiA 402 OPERATION ENABLED, ...).
- cyclic, once per control period: `poll(timeout_s, cycle)` takes in whatever frames arrived;
  `read(cycle)` returns the four `WheelState`s (angle, speed, sample age, typed health);
  `write(torques_nm)` commands the four wheel torques.
- `deactivate()`: zero torque, then the drives' safe state. Idempotent, safe from any state and
  when the bus is gone (it reports, never raises).

The controller sees numbers only (`WheelState.angle_rad`, `velocity_rad_s`, wheel side, eq (1)
order); the supervisor sees only `WheelHealth` and sample ages. Nothing outside a drive module knows
its frames. A drive is found by name (`mwov_hil.drives.get_drive_class`) or by a `mwov_hil.drives`
entry point, and declares its own parameters (`OPTIONS`, `DEFAULT_WHEELS`).

Errors: setup failures raise `DriveError` (one line; exit code 1, or 2 for a configuration the host
refuses, such as a protocol mismatch or an option the drive cannot take). The cyclic methods never
raise for anything the bus or the drives do: they count it and report it through health.
"""

from __future__ import annotations

import abc
import math
import time
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, Any, Callable, ClassVar, Sequence

from mwov_hil.drives.config import DriveConfig, DriveOption, WheelMap
from mwov_hil.drives.io import FrameIO
from mwov_hil.drives.plausibility import Plausibility
from mwov_hil.errors import EXIT_USAGE, MwovHilError
from mwov_hil.model.sensing import Sensing
from mwov_hil.protocol.busload import ScheduledMessage

if TYPE_CHECKING:
    from mwov_hil.drives.streams import Stream

EventSink = Callable[[str, str], None]


class DriveError(MwovHilError):
    """A drive system that cannot be configured, activated or used; one line saying why."""


class DriveConfigError(DriveError, ValueError):
    """A drive configuration the host refuses (bad option, wrong wheel map): exit code 2."""

    exit_code = EXIT_USAGE


class WheelHealth(IntEnum):
    """What a drive says about one wheel, whatever its protocol. Only OK lets the controller act."""

    OK = 0  # in its torque-producing state, no fault reported
    INACTIVE = 1  # present but not producing torque (before activate, or it left that state itself)
    FAULT = 2  # the drive reports a fault (detail says which)
    CMD_TIMEOUT = 3  # the drive reports that its command watchdog tripped
    LOST = 4  # liveness lost: no heartbeat / feedback for longer than the drive's liveness timeout


@dataclass(slots=True)
class WheelState:
    """One wheel as the newest accepted sample describes it (owned and updated by the drive).

    `last_cycle` is the control cycle in which that sample arrived (None: none yet); `fresh` is set by
    a new sample and cleared by `DriveSystem.consume()` after the control step used it; `counter` is
    the frame's rolling counter where the protocol has one (else -1); `code` the drive's raw status or
    error word for the log; `detail` a short human text for a health other than OK.
    """

    wheel: int
    angle_rad: float = 0.0
    velocity_rad_s: float = 0.0
    torque_nm: float = math.nan  # measured, where the drive reports it
    temperature_c: float = math.nan
    last_cycle: int | None = None
    stamp_s: float = math.nan  # host receive time of the newest sample (time.perf_counter)
    fresh: bool = False
    samples: int = 0
    counter: int = -1
    health: WheelHealth = WheelHealth.INACTIVE
    detail: str = ""
    code: int = 0

    def age(self, cycle: int) -> int:
        """Control periods since the newest accepted sample (a large number if none ever came)."""
        return 1 << 30 if self.last_cycle is None else cycle - self.last_cycle


class DriveSystem(abc.ABC):
    """Base class of the drive kinds. See the module docstring for the lifecycle.

    :param io: the bus, through `FrameIO` (None only for drives without a bus, such as `fake`).
    :param config: validated `DriveConfig` of this kind (`mwov_hil.drives.build_config`).
    :param dt: control period, s.
    :param lockstep: the emulator advances one period per complete command: send no torque frames
        except the cyclic ones (keep-alives would advance the plant).
    :param on_event: (level, text) for what a user should see: drives found, faults, retries.
    :raises DriveConfigError: for a configuration this kind cannot take (`validate`).
    """

    #: registry name, as on the command line (`--drives NAME`)
    name: ClassVar[str]
    #: one line for `--help` and `mwov-hil protocol`
    summary: ClassVar[str] = ""
    #: how frames are protected end to end, and what the host's checks become without a counter/CRC
    e2e: ClassVar[str] = ""
    #: wheel map when the user gives none
    DEFAULT_WHEELS: ClassVar[WheelMap] = WheelMap(ids=(1, 2, 3, 4))
    #: this kind's own parameters (TOML `[drives.<name>]`, CLI `--<name>-<option>`)
    OPTIONS: ClassVar[tuple[DriveOption, ...]] = ()
    #: the drive uses 29-bit IDs (FrameIO passes them through)
    accepts_extended: ClassVar[bool] = False
    #: the drive talks over a CAN bus (False: in-process, no bus)
    uses_bus: ClassVar[bool] = True
    #: the DBC its frames follow, when mwov-hil ships one (`import --drives`, `monitor --drives`)
    dbc_path: ClassVar[str | None] = None
    #: its frames carry a rolling counter and a CRC the host checks (`monitor` checks them too)
    e2e_checked: ClassVar[bool] = False
    #: `export --canopen-trace` can decode its frames (a `protocol_trace(frames, eds, ids, periods)`)
    has_protocol_trace: ClassVar[bool] = False
    #: the drives have a command watchdog that drops them out of their enabled state when the host
    #: goes silent (`drives.bringup.probe_watchdog` times it); `watchdog_note` says why not, if not
    has_watchdog: ClassVar[bool] = True
    watchdog_note: ClassVar[str] = ""
    #: the drive runs over several buses (a `MultiFrameIO`): it only sends, requests and receives
    #: through `io`, and `frame_address` names each frame's drive
    multi_bus: ClassVar[bool] = False

    def __init__(self, io: FrameIO | None, config: DriveConfig, dt: float, *, lockstep: bool = False,
                 on_event: EventSink | None = None) -> None:
        if not dt > 0:
            raise DriveConfigError(f"control period must be > 0, got {dt}")
        self.validate(config)
        self.io = io
        self.cfg = config
        self.wheel_map = config.wheels
        self.dt = float(dt)
        self.lockstep = lockstep
        self.on_event: EventSink = on_event or (lambda level, text: None)
        self.wheels = [WheelState(i) for i in (1, 2, 3, 4)]
        self.plausible = [Plausibility(dt=self.dt) for _ in range(4)]
        self.lifecycle = "unconfigured"  # -> "inactive" -> "active" -> "inactive"
        self.clock = time.perf_counter
        self.last_cmd_counter = -1  # rolling counter of the newest torque frame, where the protocol has one
        #: set by the node: True once the run was asked to stop (configure/activate waits end early)
        self.should_stop: Callable[[], bool] = lambda: False
        #: control periods between two expected feedback samples (a drive whose feedback comes slower
        #: than the control rate sets it; the supervisor allows that much age before it rides through)
        self.sample_interval_cycles = 1
        #: after deactivate(): one line per drive that did NOT confirm its safe state by what it reports
        #: (still enabled, or silent since the request); the run ends non-zero and says so last
        self.not_safe: list[str] = []
        self._hb_seen: list[tuple[float | None, int]] = [(None, 0)] * 4  # (receive time, read() cycle) per wheel
        self._poll_mark: tuple[float, int] | None = None  # (clock, cycle) of the newest poll (credit_freeze)
        self.freeze_credits = 0  # polls after which the filters were given the time a frozen host hid

    # -- declared parameters -------------------------------------------------------------------
    @staticmethod
    def protocol_trace(frames: Sequence[tuple[int, int, bytes, bool]], eds: str | None, ids: Sequence[int],
                       periods: int) -> list[str]:
        """The logged frames as a trace of this protocol (`export --canopen-trace`): kinds with
        `has_protocol_trace` only."""
        raise NotImplementedError("this drive kind has no protocol trace")

    @classmethod
    def validate(cls, config: DriveConfig) -> None:
        """Refuse a configuration this kind cannot take (DriveConfigError, one line). Subclasses add
        their checks (ID ranges, a torque constant where the drive takes current) and call super."""
        if config.kind != cls.name:
            raise DriveConfigError(f"configuration for drive {config.kind!r} given to drive {cls.name!r}")

    @classmethod
    def sensing(cls, config: DriveConfig) -> Sensing:
        """The quantisation this drive's wire imposes, seen at the wheel (for `sim` and the tolerance
        of a lockstep run against it). Default: ideal."""
        return Sensing.ideal()

    @classmethod
    def control_rate_hz(cls, config: DriveConfig, scenario_rate_hz: float) -> float:
        """The control rate a run over this configuration uses (`mwov-hil run`, `sim --drives`,
        `plant-emulator` apply it to the scenario). Default: the scenario's. A drive whose period the
        bus budget binds (CiA 402: one SYNC per control period) chooses its own through an option."""
        return scenario_rate_hz

    @classmethod
    @abc.abstractmethod
    def schedule(cls, config: DriveConfig, rate_hz: float) -> tuple[ScheduledMessage, ...]:
        """The steady frames on the bus at control rate `rate_hz`, both directions (for bus load)."""

    @classmethod
    def fd_mode(cls, config: DriveConfig) -> tuple[bool, bool]:
        """(CAN FD frames, bit-rate switching) for what this drive sends; an FD drive needs its bus
        opened with `fd=True`. Default: classic CAN."""
        return False, False

    @classmethod
    def frame_address(cls, config: DriveConfig, can_id: int) -> int | None:
        """The bus address (a `WheelMap.ids` entry) of the drive a frame with this ID is from or
        for; None for a frame every drive on the bus reads (a broadcast, one frame for all four).
        Decides which bus a frame travels on when the drives are spread over several. Default: None."""
        return None

    @classmethod
    def bus_advice(cls, config: DriveConfig, rate_hz: float, bitrate: int) -> list[str]:
        """What a user can do when the schedule does not fit the bus (one line each), beyond a lower
        control rate, which `mwov-hil protocol` computes itself. Default: nothing more."""
        return []

    # -- what the drives send, and what to set on them ---------------------------------------------
    def rx_streams(self) -> list[Stream]:
        """The cyclic streams the drives send, per wheel (measured by `drives.streams`). Default: from
        the schedule, every message no host sends whose `frame_address` is a wheel's ID; a name with
        "heartbeat" or "status" in it is a heartbeat, the rest feedback. Kinds override it where the
        schedule cannot tell."""
        from mwov_hil.drives.streams import Stream

        wheel_of = {n: i for i, n in enumerate(self.wheel_map.ids)}
        out = []
        for m in self.schedule(self.cfg, 1.0 / self.dt):
            addr = self.frame_address(self.cfg, m.frame_id)
            if m.sender.upper() in ("HOST", "MASTER") or addr not in wheel_of or not (m.rate_hz > 0 or m.per_cycle):
                continue
            low = m.name.lower()
            out.append(Stream(m.frame_id, wheel_of[addr], m.name,
                              "heartbeat" if "heartbeat" in low or "status" in low else "feedback"))
        return out

    @property
    def feedback_on_sync(self) -> bool:
        """The drives send their feedback only in answer to the host's SYNC (CANopen): before the
        host runs, no feedback stream flows, and its period is the host's. From the schedule: a SYNC
        the host sends."""
        return any(m.name == "SYNC" and m.sender.upper() == "HOST" for m in self.schedule(self.cfg, 1.0 / self.dt))

    def identity(self, wheel: int) -> dict[str, Any]:
        """What wheel `wheel`'s (0..3) drive says it is, after configure: "firmware" (version or
        protocol, as the drive reports it; None if it does not) and "errors" (latched errors as text,
        or None). Default: nothing known."""
        return {"firmware": None, "errors": None}

    def fix_hint(self, code: str, wheel: int, **facts: Any) -> str:
        """One line saying what to set on wheel `wheel`'s (0..3) drive, in the drive's own terms, for a
        bring-up finding `code` ("feedback_period", "watchdog_off", "missing", ...). Default: generic."""
        node = self.wheel_map.ids[wheel]
        generic = {
            "feedback_period": f"set drive {node}'s feedback period to the control period "
                               f"({facts.get('need_ms', 1.0):g} ms)",
            "watchdog_off": f"enable drive {node}'s command watchdog (a few control periods)",
            "missing": f"check drive {node}: power, CAN wiring, bit rate, and its bus ID",
        }
        return generic.get(code, f"check drive {node}")

    # -- lifecycle -----------------------------------------------------------------------------
    @abc.abstractmethod
    def configure(self, timeout_s: float) -> None:
        """Find and set up the drives; no torque. Raises DriveError."""

    @abc.abstractmethod
    def activate(self, timeout_s: float) -> None:
        """Enter the torque-producing state and confirm it on the bus. Raises DriveError."""

    @abc.abstractmethod
    def poll(self, timeout_s: float, cycle: int) -> int:
        """Take in frames that arrived (waiting up to `timeout_s` for the first); stamp new samples
        with `cycle`. Returns the number of frames the drive consumed. Never raises."""

    def read(self, cycle: int) -> Sequence[WheelState]:
        """The four wheels now (the drive's own objects: do not keep them across cycles). Subclasses
        that judge liveness by time update health here before returning."""
        return self.wheels

    @abc.abstractmethod
    def write(self, torques_nm: Sequence[float]) -> None:
        """Command wheel torques (N*m, wheel i = torques_nm[i-1]); clamps and NaN are counted, never
        sent. Never raises."""

    @abc.abstractmethod
    def deactivate(self) -> None:
        """Zero torque, then the drives' safe state, confirmed by what each drive reports (re-asked
        once where it is not); what is still not confirmed goes into `not_safe`, one line per drive
        naming it. Idempotent; never raises."""

    def close(self) -> None:  # noqa: B027 - optional hook, deliberately not abstract
        """Release what the drive holds besides the bus (threads, library objects). Default: nothing."""

    def heartbeat_missing(self, i: int, hb_at: float, now: float, cycle: int, limit_s: float,
                          received_cycle: int | None = None) -> bool:
        """Is wheel `i`'s newest heartbeat (received at `hb_at`, on `self.clock`) older than `limit_s`?

        Call it from read(cycle). In lockstep the emulator heartbeats on its wall clock but advances the
        plant only per command, so a host stall ages a heartbeat in wall time while no plant time
        passes: there a heartbeat is missing only when it is missing in plant time (control cycles)
        too. A silent emulator in lockstep is the pacer's timeout. `received_cycle`: the cycle in which
        the drive received it, where the drive records that; else the first read() that saw it."""
        if self._hb_seen[i][0] != hb_at:
            self._hb_seen[i] = (hb_at, cycle if received_cycle is None else received_cycle)
        if now - hb_at <= limit_s:
            return False
        return not (self.lockstep and (cycle - self._hb_seen[i][1]) * self.dt <= limit_s)

    def check_interrupt(self, what: str) -> None:
        """For the waits in configure/activate: raise DriveError if the run was asked to stop."""
        if self.should_stop():
            raise DriveError(f"interrupted while {what}")

    # -- cyclic helpers shared by every kind ---------------------------------------------------
    def credit_freeze(self, cycle: int) -> int:
        """Real time, at the start of a poll: time the cycle count did not see since the last poll is given to
        the plausibility filters. Returns the periods credited (0: none).

        A drive that judges its samples by control cycles alone (its frames carry no time it can use) counts
        the time since the last accepted sample in cycles. A host that froze after the pacer's wake-up and
        before the poll (a VM's whole-host stall, 5-20 ms on a shared VM, sometimes more) lets the wheels move
        on while the cycle count stands still; the first sample after it was judged over one period, rejected
        three times and taken as a moved position reference (a false re-synchronisation, its jump lost to the
        odometry). The time between two polls beyond their cycles', in whole periods, moves each filter's last
        cycle back by as much: a sample is judged over the time that can have passed.

        The filter's last cycle stays moved back until its wheel's next sample is accepted: a sample that comes
        a poll or two after the freeze is judged over it too. Where a freeze's samples all arrive, queued (a
        drive that sends on its own clock, every frame judged), the first of them is judged over the whole
        freeze and each next one over one period, the time between them.

        Lockstep: nothing (a host stall moves no plant time there). A poll in the same cycle as the one
        before (a start-up wait, a second poll in one cycle) credits nothing either: the host did not start a
        new cycle late, it waited."""
        if self.lockstep:
            return 0
        now = self.clock()
        last = self._poll_mark
        self._poll_mark = (now, cycle)
        if last is None or cycle == last[1]:
            return 0
        extra = int((now - last[0]) / self.dt + 1e-9) - (cycle - last[1])
        if extra < 2:  # (a period's jitter is the filter's margin's)
            return 0
        for p in self.plausible:
            if p._cycle is not None:
                p._cycle -= extra
        self._freeze_credited(extra)
        self.freeze_credits += 1
        return extra

    def _freeze_credited(self, extra: int) -> None:  # noqa: B027 - optional hook, deliberately not abstract
        """`credit_freeze` moved the filters' last cycles back by `extra`: a drive that keeps a copy of their
        state elsewhere (the native drive's compiled receive step) moves it too. Default: nothing."""

    def all_fresh(self) -> bool:
        w = self.wheels
        return w[0].fresh and w[1].fresh and w[2].fresh and w[3].fresh

    def consume(self) -> None:
        """The control step used the newest samples: the next step needs new ones to be fresh."""
        for w in self.wheels:
            w.fresh = False

    def accept_sample(self, i: int, angle_rad: float, velocity_rad_s: float, cycle: int, *,
                      counter: int = -1, torque_nm: float = math.nan, temperature_c: float = math.nan,
                      stamp_s: float | None = None, window_s: tuple[float, float] | None = None) -> bool:
        """Wheel index i (0..3) has a new sample (wheel side), received in control cycle `cycle`. Runs
        the plausibility filter (`window_s`: when the sample can have been measured, see
        Plausibility.check); returns False (and keeps the last good sample) for a glitch."""
        p = self.plausible[i]
        resyncs = p.resyncs
        if not p.check(angle_rad, velocity_rad_s, cycle, window_s):
            n = p.rejected
            if n in (1, 10, 100):
                self.on_event("warning", f"wheel {i + 1}: implausible encoder sample rejected ({n} so far); "
                                         "riding through on the last good one")
            return False
        if p.resyncs != resyncs:
            jump, over = p.last_resync
            self.on_event("warning", f"wheel {i + 1}: the position jumped {jump:+.3f} rad in {over * 1e3:.1f} ms, "
                                     f"more than a wheel can; taken after {p.max_run} such samples in a row "
                                     "(the drive's position reference moved: the odometry is off by that much)")
        w = self.wheels[i]
        w.angle_rad, w.velocity_rad_s = angle_rad, velocity_rad_s
        w.torque_nm, w.temperature_c = torque_nm, temperature_c
        w.counter = counter
        w.last_cycle = cycle
        w.stamp_s = self.clock() if stamp_s is None else stamp_s
        w.fresh = True
        w.samples += 1
        return True

    def health_text(self, wheels: Sequence[WheelState] | None = None) -> str:
        """'driver 2 fault (over temperature); driver 3 lost' for the wheels that are not OK."""
        parts = []
        for w in wheels if wheels is not None else self.wheels:
            if w.health != WheelHealth.OK:
                parts.append(f"driver {w.wheel} {w.health.name.lower().replace('_', ' ')}"
                             + (f" ({w.detail})" if w.detail else ""))
        return "; ".join(parts)

    def counters(self) -> dict[str, Any]:
        """Counters for the run summary: the bus's, the filter's, and the drive's own (`extra_counters`)."""
        c: dict[str, Any] = dict(self.io.counters()) if self.io is not None else {}
        c["wheel_samples"] = [w.samples for w in self.wheels]
        c["glitches_rejected"] = [p.rejected for p in self.plausible]
        c["position_resyncs"] = [p.resyncs for p in self.plausible]
        c.update(self.extra_counters())
        return c

    def extra_counters(self) -> dict[str, Any]:
        """The drive's own counters. Conventional keys the summary prints: `frames_rejected` (int),
        `rejected_by` ({reason: count}), `frames_lost` (int, or None where the protocol cannot tell
        a lost frame, i.e. it has no counter), `clamped` (torque commands clamped at encode)."""
        return {}
