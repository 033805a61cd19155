"""The device half of a drive protocol: four emulated motor drivers that answer on the bus exactly as
the real ones do, in front of the emulated plant.

`PlantEmulator` (plant_emulator/emulator.py) owns the plant, the clock, the fault injection and the
ground-truth sideband; a `DeviceSet` owns everything protocol-specific: decoding the host's frames,
the drivers' state machines and watchdogs, what torque they really produce, and the frames they send.
Each host drive in `mwov_hil.drives` has its twin here, written from the protocol's specification,
not from the host's code (it shares the configuration only), so a run over any drive is a real
protocol test.

The emulator calls, with `now` its wall clock (s) and `k` the plant period:
- `handle(msg, now)` for every received frame; True when it completed a command set (the lockstep
  trigger: the plant then advances one period);
- `tick(now, k)` once per plant period in real time: watchdogs, heartbeats and other timed frames;
- `torques(w)` for the wheel torques (N*m, wheel side) the drivers produce over the next period,
  given the wheel speeds (zero unless producing torque; limits and roll-offs applied);
- `send_feedback(q, w, k, glitch)` after the plant step, with wheel angles/speeds (wheel side);
- `send_status()` at the heartbeat rate, and at once after a state change if the protocol does so;
- `reset(i)` when fault injection power-cycles driver i (0..3).
`running` becomes True when the first driver starts producing torque: the plant clock (and the
paper's disturbance time origin) starts then.

A `sync_driven` set (CANopen: the drives sample and answer only on the host's SYNC) is served
differently: handle() returns True for every SYNC, the emulator then calls `send_feedback` at once
(real time: frames are handled as they arrive, not at the next plant period; no feedback on the
emulator's own clock), and in lockstep the plant advances one period before that feedback only when
`lockstep_step()` says the SYNC closed a command period. `fault(i, code)` injects a drive-internal
fault where the protocol can report one.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Sequence

import can

from mwov_hil.drives.config import DriveConfig
from plant_emulator.devices.setup import DeviceSetup, Setting

SendFn = Callable[[int, bytes], None]
EventFn = Callable[[str], None]


@dataclass(frozen=True)
class DeviceLimits:
    """Behaviour common to every emulated driver, from the emulator's command line.

    :param torque_limit_nm: wheel-side torque a driver can produce (the plant's saturation).
    :param cmd_timeout_s: command watchdog: no valid torque command for this long while producing
        torque -> the driver stops and reports it (where the real drive has such a watchdog).
    :param status_rate_hz: heartbeat rate.
    :param setup: factory defaults or the twin's, and settings made on the drives (devices/setup.py).
    """

    torque_limit_nm: float = 30.0
    cmd_timeout_s: float = 0.020
    status_rate_hz: float = 10.0
    setup: DeviceSetup = field(default_factory=DeviceSetup)


class DeviceSet(abc.ABC):
    """Four emulated drivers of one protocol. Subclasses set `name` (= the host drive's name)."""

    name: ClassVar[str]
    #: the protocol answers remote frames (RTR requests, e.g. ODrive CANSimple `Get_*`): the emulator
    #: passes them to `handle` instead of counting them as other frames
    accepts_remote: ClassVar[bool] = False
    #: the protocol has heartbeat/status frames separate from the feedback (heartbeat-loss faults apply)
    has_heartbeat: ClassVar[bool] = True
    #: feedback only in answer to a host frame (CANopen SYNC), never on the emulator's clock
    sync_driven: ClassVar[bool] = False
    #: the drivers send their feedback every period on their own clock, whatever the host does (a real driver's
    #: timer does not stall): in real time a pass of the emulator's loop that came late sends the feedback of
    #: every period it passed, each after its own plant step (`PlantEmulator._step_and_answer`); a twin that
    #: catches up itself leaves this False
    feedback_every_period: ClassVar[bool] = False
    #: the protocol's frames have 29-bit IDs (the emulator passes them to `handle`)
    accepts_extended: ClassVar[bool] = False
    #: set by the emulator before the run: lockstep (a command period is one plant step)
    lockstep_mode: bool = False
    #: the settings a user can make on this kind of drive (`--device-set KEY=VALUE`, devices/setup.py);
    #: the wiring settings are common to all
    SETTINGS: ClassVar[dict[str, Setting]] = {}

    @classmethod
    def emulator_options(cls, cfg: Any) -> dict[str, Any]:
        """This kind's own constructor arguments from the EmulatorConfig `cfg` (none by default)."""
        return {}

    @classmethod
    def ready_note(cls, cfg: Any) -> str:
        """What the emulator's ready line adds for this kind (e.g. the native protocol version)."""
        return ""

    def __init__(self, config: DriveConfig, dt: float, limits: DeviceLimits, send: SendFn,
                 on_event: EventFn | None = None) -> None:
        self.cfg = config
        self.wheel_map = config.wheels
        self.dt = float(dt)
        self.limits = limits
        self.send = send
        self.on_event: EventFn = on_event or (lambda text: None)
        self.watchdog_trips = 0
        self.rx_rejected = 0  # frames addressed to the drivers that they could not accept
        self.timeout_at_wall: float | None = None  # when a watchdog last tripped (tests)
        #: the drive as it ships (True) or as the twin's defaults have it; then the user's settings
        self.factory_defaults: bool = limits.setup.factory_defaults
        self.settings: dict[str, Any] = limits.setup.parsed(self.SETTINGS, self.name)

    @property
    def status_period_s(self) -> float | None:
        """The drive's own heartbeat period, where its configuration sets one (None: the emulator's
        status rate)."""
        return None

    @property
    @abc.abstractmethod
    def running(self) -> bool:
        """True once any driver has produced torque (the plant clock runs from then on)."""

    @abc.abstractmethod
    def handle(self, msg: can.Message, now: float) -> bool:
        """Take one received frame; True when it completed a command set. Never raises."""

    #: set by the emulator on the loopback bus: the Message a (stamp ns, CAN ID, data) frame stands for
    frame_message: Callable[[int, int, bytes], can.Message] | None = None
    #: every frame these drivers send is a classic 11-bit data frame (`frame_flags` is never overridden for FD)
    classic_only: ClassVar[bool] = False

    def handle_frame(self, can_id: int, data: bytes, now: float, stamp_ns: int) -> bool:
        """`handle` of a plain classic 11-bit data frame given as its ID and data (bus stamp `stamp_ns`). Default:
        the Message it stands for, through `handle`; a twin may take the bytes directly (the same checks)."""
        make = self.frame_message
        if make is None:
            return self.handle(can.Message(timestamp=stamp_ns / 1e9, arbitration_id=can_id, data=data,
                                           is_extended_id=False, is_rx=True), now)
        return self.handle(make(stamp_ns, can_id, data), now)

    def send_many(self, frames: list[tuple[int, bytes]]) -> None:
        """`send` of each (CAN ID, data) in order; the emulator replaces it with one that batches them."""
        for cid, d in frames:
            self.send(cid, d)

    @abc.abstractmethod
    def tick(self, now: float, k: int) -> None:
        """Once per plant period in real time: watchdogs, timed frames."""

    @abc.abstractmethod
    def torques(self, w_rad_s: Sequence[float]) -> list[float]:
        """Wheel-side torques the four drivers produce now (N*m)."""

    @abc.abstractmethod
    def send_feedback(self, q_rad: Sequence[float], w_rad_s: Sequence[float], k: int,
                      glitch: dict[int, float] | None = None) -> None:
        """The feedback frames for this plant state (wheel side; `glitch` adds rad to wheel i's angle)."""

    @abc.abstractmethod
    def send_status(self) -> None:
        """Heartbeats / status frames now."""

    @abc.abstractmethod
    def reset(self, i: int) -> None:
        """Driver i (0..3) power-cycles: it boots as after power-on and forgets its state."""

    def frame_flags(self, can_id: int) -> tuple[bool, bool]:
        """(CAN FD, bit-rate switch) of the frame the drivers send with this ID. Default: classic."""
        return False, False

    def lockstep_step(self) -> bool:
        """Lockstep, after handle() returned True: does the plant advance one period first? (Default:
        yes, every completed command set is one period.)"""
        return True

    def fault(self, i: int, code: int) -> bool:
        """Driver i (0..3) detects an internal fault (`code`: the protocol's error code, e.g. a
        CiA 301 EMCY code) and reports it as the real driver does. False: this twin cannot."""
        return False

    def ids(self) -> set[int]:
        """Every CAN ID the drivers send or listen to (to check the ground-truth sideband does not collide)."""
        return set()

    def stats(self) -> dict[str, int]:
        return {"watchdog_trips": self.watchdog_trips, "rx_rejected": self.rx_rejected}
