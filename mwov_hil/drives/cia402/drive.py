"""CANopen CiA 402 drives in cyclic synchronous torque mode (CST), host side, through the `canopen`
library (canopen-python, MIT): its Network, SDO client, PDO maps, NMT master, EMCY consumer and the
CiA 402 state tables of `canopen.profiles.p402.BaseNode402`.

Startup (configure, per drive, in NMT PRE-OPERATIONAL; docs/cia402.md lists every object written):
- NMT "enter pre-operational"; SDO 0x1000 device type (profile 402, else refused; an SDO abort there is
  a drive that answered, reported as such) and 0x1018 identity (the vendor picks the unit presets);
- PDOs by plain SDO, each written and read back (cia402/pdo.py: RECORD and ARRAY mapping objects alike,
  the vendor's COB-ID flag bits kept): RPDO1 = controlword 0x6040 + target torque 0x6071, TPDO1 =
  position actual 0x6064 + velocity actual 0x606C, TPDO2 = statusword 0x6041 (+ torque actual 0x6077
  where the dictionary has it), all synchronous (RPDO: actuated at the next SYNC; TPDO1 every SYNC,
  TPDO2 every `status_every`-th); every other PDO the drive has (up to 512) disabled;
- units from the drive (cia402/units.py): torque per mille of 0x6076 in the vendor's unit (mN·m, maxon's
  µN·m) or of the rated current x torque constant (Nanotec), max torque 0x6072, position and velocity
  from 0x60A8/0x60A9, 0x608F and the factor group, or from the options where the drive cannot say;
  nothing usable: a one-line refusal naming the object and the option; the scaling is printed;
- modes of operation 0x6060 = 10 (CST), checked against 0x6502 where the drive has it, confirmed by 0x6061;
- the SYNC period 0x1006 and the interpolation period 0x60C2 = the control period, where present;
- heartbeat: the drive produces every `heartbeat_ms` (0x1017) and consumes the host's (0x1016).
Every refusal is one line: node, index:subindex, what was being done, the SDO abort's meaning.
activate: NMT OPERATIONAL, confirmed by each drive's heartbeat; then the controlword sequence of the
CiA 402 state machine (the library's transition table, FAULT -> fault reset at the start of a run
only), one step per SYNC, each confirmed by the statusword in TPDO2, until OPERATION ENABLED.

Cyclic, one SYNC per control period: SYNC k (sent by the control loop at the start of cycle k, or by
the bus's broadcast manager where it has one: socketcan's BCM, `sync = auto`); the drives sample at
SYNC k and answer with their TPDOs, which this cycle waits for; the torque computed from them goes out
in RPDO1 before SYNC k+1, and the drives apply it from SYNC k+1 on. So the torque acts one control
period after the sample it was computed from: a deterministic one-period actuation delay, which
`mwov-hil sim --drives cia402` models (`Sensing.actuation_delay_samples = 1`) and the log shows
(0x6077 in the TPDO2 of SYNC k+1 echoes the target sent before it; `mwov-hil export --canopen-trace`).
The cyclic path (one: `poll` and `write`) reads PDO bytes without the library's callbacks and sends
pre-encoded RPDOs; canopen's own way (a receive thread, PdoMap callbacks, `.raw`, `transmit()`) costs
several times more per frame (docs/performance.md, `bench/bench_cia402.py`); tests/test_drive_cia402.py
checks that the library's PDO maps decode the same frames to the same values.

Health: EMCY frames (decoded, logged with their error code) and the statusword's fault bit -> FAULT;
a statusword other than OPERATION ENABLED or an NMT state other than OPERATIONAL -> INACTIVE; a boot-up
frame -> FAULT (the drive restarted); no heartbeat for `heartbeat_timeout_ms` -> LOST. Shutdown:
zero torque and "disable voltage" (-> SWITCH ON DISABLED), then NMT PRE-OPERATIONAL; every drive is then
asked by SDO for its statusword, told again where it still reports OPERATION ENABLED, and named in
`left_enabled` if it still does (`run` then ends non-zero with that as its last line).

Units: the controller's are at the wheel. Motor angle = sign * gear_ratio * wheel angle, motor torque =
sign * wheel torque / gear_ratio; 0x6064/0x606C/0x6071 in the drive's units (cia402/units.py).
"""


from __future__ import annotations

import functools
import logging
import math
import struct
import time
from typing import Any, ClassVar, Sequence

import can
import canopen
from canopen import objectdictionary as od_mod
from canopen.emcy import EmcyError
from canopen.profiles.p402 import BaseNode402, State402
from canopen.sdo import SdoAbortedError, SdoClient, SdoCommunicationError

from mwov_hil.drives.base import DriveConfigError, DriveError, DriveSystem, WheelHealth, WheelState
from mwov_hil.drives.cia402.eds import eds_vendor, load_eds, mappable, unit_options, units_of, variable
from mwov_hil.drives.cia402.options import OPTIONS as CIA402_OPTIONS
from mwov_hil.drives.cia402.pdo import NodeSdo, PdoPlan, configure_pdos, interpolation_period, layout
from mwov_hil.drives.cia402.profiles import profile_path
from mwov_hil.drives.cia402.protocol import CST, NMT_NAMES, RPDO_MAP, SW_FAULT, SYNC_ID, TPDO1_MAP, state_name
from mwov_hil.drives.cia402.trace import canopen_trace
from mwov_hil.drives.cia402.units import Scaling, resolve
from mwov_hil.drives.config import DriveConfig, WheelMap
from mwov_hil.drives.sdo_abort import sdo_error
from mwov_hil.model.sensing import Sensing
from mwov_hil.protocol.busload import ScheduledMessage

# BaseNode402 warns that 0x6060/0x6061 are not in a PDO: by design here (the mode is set once, by SDO)
logging.getLogger("canopen.profiles.p402").setLevel(logging.ERROR)


def _pdo_maps(pdo: Any) -> Any:
    """A node's RPDO or TPDO maps (the library types them Optional; a node always has them)."""
    maps = pdo.map
    if maps is None:
        raise DriveError("CiA 402 node without PDO maps")
    return maps


class _Bus(canopen.Network):
    """canopen's Network over our FrameIO, without its Notifier: every frame the library sends is
    logged and counted; received frames are fed to `notify` by the drive (its poll, or the pump below)."""

    def __init__(self, io: Any) -> None:
        super().__init__(None)
        self.io = io

    def send_message(self, can_id: int, data: Any, remote: bool = False) -> None:
        if remote:
            return  # not used; FrameIO sends data frames only
        if not self.io.send(can_id, bytes(data)):
            raise can.CanOperationError(f"send of 0x{can_id:03X} failed")

    def send_periodic(self, can_id: int, data: Any, period: float, remote: bool = False) -> Any:
        from canopen.network import PeriodicMessageTask

        return PeriodicMessageTask(can_id, bytes(data or b""), period, self.io.bus, remote)


class _PumpedSdo(SdoClient):
    """The library's SDO client, fed by the calling thread: while it waits for a response it takes
    frames off the bus itself (no receive thread: the log has one producer)."""

    pump: Any = None

    def read_response(self) -> bytes:
        end = time.monotonic() + self.RESPONSE_TIMEOUT
        while self.responses.empty():
            left = end - time.monotonic()
            if left <= 0:
                raise SdoCommunicationError("No SDO response received")
            self.pump(min(left, 0.01))
        return super().read_response()


class Cia402Drive(DriveSystem):
    name = "cia402"
    has_protocol_trace = True

    @staticmethod
    def protocol_trace(frames: Sequence[tuple[int, int, bytes, bool]], eds: str | None, ids: Sequence[int],
                       periods: int) -> list[str]:
        """`export --canopen-trace`: the logged frames as a CANopen trace (canopen_trace below)."""
        return canopen_trace(frames, eds, ids, periods)
    summary = "CANopen CiA 402 cyclic synchronous torque (canopen library): SYNC + RPDO + 2 TPDO per drive"
    e2e = ("no counter or CRC in the PDOs (CAN's CRC-15 only): staleness from arrival time after each SYNC, "
           "lost and duplicated PDOs cannot be detected; EMCY, statusword and heartbeat carry the drive's health")
    DEFAULT_WHEELS: ClassVar[WheelMap] = WheelMap(ids=(1, 2, 3, 4))
    OPTIONS = CIA402_OPTIONS

    def __init__(self, *a: Any, **k: Any) -> None:
        super().__init__(*a, **k)
        cfg = self.cfg
        self.od_path = profile_path(cfg.opt("eds"))
        try:  # the EDS's units until configure reads the drive's (a vendor EDS may not know them)
            u = units_of(cfg)
            self.rad_per_inc, self.rad_s_per_unit, self.nm_per_pm, self.max_pm = u[0], u[1], u[2], [u[3]] * 4
        except DriveConfigError:
            self.rad_per_inc, self.rad_s_per_unit, self.nm_per_pm, self.max_pm = (
                [0.0] * 4,
                [0.0] * 4,
                [0.0] * 4,
                [0] * 4,
            )
        self.scalings: list[Scaling | None] = [None] * 4
        self.ids = list(self.wheel_map.ids)
        self.net: _Bus | None = None
        self.nodes: list[BaseNode402] = []
        self.statusword = [0] * 4
        self.sw_seen = [False] * 4
        self.hb_state: list[int | None] = [None] * 4
        self.hb_at = [0.0] * 4
        self.heartbeats = [0] * 4
        self.rebooted = [False] * 4
        self.emcy: list[EmcyError | None] = [None] * 4
        self.emcy_count = 0
        self.torque_actual_pm = [0] * 4
        self.clamped = 0
        self.nonfinite = 0
        self.syncs_sent = 0
        self.cycle_waits_timed_out = 0
        self.frames_unknown = 0
        self._cycle = -1
        self._sync_cycle = -1
        self._got: set[int] = set()
        self._want: set[int] = set()
        self._host_hb_next = 0.0
        self._periodic_sync: Any = None
        self._sync_mode = "loop"
        self._sync_aligned = False
        self._deactivated = False
        self._started = False
        self.left_enabled: list[int] = []  # node IDs still enabled after deactivate (the run exits non-zero)
        self._cw = 0x0000
        self._pdo: dict[int, tuple[str, int, struct.Struct]] = {}  # COB-ID -> (kind, wheel, layout)
        self._rpdo_cob = [0x200 + n for n in self.ids]
        self._index = {n: i for i, n in enumerate(self.ids)}
        self._want_t2: set[int] = set()
        self._rpdo = struct.Struct("<Hh")
        self._tpdo2_torque = False
        self._status_every = int(cfg.opt("status_every"))

    # -- declared parameters -----------------------------------------------------------------------
    @classmethod
    def validate(cls, config: DriveConfig) -> None:
        super().validate(config)
        w = config.wheels
        if any(not 1 <= n <= 127 for n in w.ids):
            raise DriveConfigError(f"CANopen node IDs must be 1..127, got {list(w.ids)}")
        if config.opt("host_id") in w.ids:
            raise DriveConfigError(f"cia402.host_id {config.opt('host_id')} is also a drive's node ID")
        load_eds(config.opt("eds"))
        if config.opt("heartbeat_timeout_ms") <= max(config.opt("heartbeat_ms"), config.opt("host_heartbeat_ms")):
            raise DriveConfigError("cia402.heartbeat_timeout_ms must be longer than both heartbeat periods")

    def fix_hint(self, code: str, wheel: int, **facts: Any) -> str:
        """In CANopen's terms (the objects the host writes at configure are in docs/cia402.md)."""
        node = self.wheel_map.ids[wheel]
        if code == "feedback_period":
            return (f"node {node}: TPDO1 must be synchronous, one per SYNC (0x1800:02 = 1, written at configure): "
                    f"check that it reads back 1 and that 0x1005 (COB-ID SYNC) is 0x80")
        if code == "watchdog_off":
            return (f"node {node}: the host heartbeat consumer 0x1016:01 (host ID << 16 | ms, written at configure) "
                    "and 0x6007 abort connection option = 1 (fault) make the drive stop on a silent host; a drive "
                    "without 0x1016 needs its own command timeout set in the vendor's tool")
        if code == "missing":
            return (f"check node {node}: power, CAN wiring and termination, the drive's bit rate and node ID "
                    "(set in the vendor's tool, or by LSS where the drive supports it)")
        return super().fix_hint(code, wheel, **facts)

    @classmethod
    def control_rate_hz(cls, config: DriveConfig, scenario_rate_hz: float) -> float:
        return float(config.opt("rate_hz"))

    @classmethod
    def sensing(cls, config: DriveConfig) -> Sensing:
        rad, rad_s, nm, mx = units_of(config)
        # one value for all wheels: with different gear ratios the sim uses wheel 1's quantisation
        return Sensing(angle_lsb_rad=rad[0], speed_lsb_rad_s=rad_s[0], torque_lsb_nm=nm[0],
                       speed_range_rad_s=(-2147483648 * rad_s[0], 2147483647 * rad_s[0]),
                       torque_range_nm=(-mx * nm[0], mx * nm[0]), actuation_delay_samples=1)

    @classmethod
    def schedule(cls, config: DriveConfig, rate_hz: float) -> tuple[ScheduledMessage, ...]:
        ids = config.wheels.ids
        od = load_eds(config.opt("eds"))
        n = int(config.opt("status_every"))
        tpdo2_dlc = 4 if mappable(od, 0x6077) else 2
        hb = 1000.0 / config.opt("heartbeat_ms")
        out = [ScheduledMessage("SYNC", SYNC_ID, 0, "HOST", per_cycle=True)]
        out += [ScheduledMessage(f"RPDO1 node {i} (CW+torque)", 0x200 + i, 4, "HOST", per_cycle=True) for i in ids]
        out += [ScheduledMessage(f"TPDO1 node {i} (pos+vel)", 0x180 + i, 8, "EMULATOR", per_cycle=True) for i in ids]
        out += [ScheduledMessage(f"TPDO2 node {i} (SW+torque)", 0x280 + i, tpdo2_dlc, "EMULATOR",
                                 rate_hz=rate_hz / n, per_cycle=n == 1) for i in ids]
        out += [ScheduledMessage(f"heartbeat node {i}", 0x700 + i, 1, "EMULATOR", rate_hz=hb) for i in ids]
        out.append(ScheduledMessage("heartbeat host", 0x700 + config.opt("host_id"), 1, "HOST",
                                    rate_hz=1000.0 / config.opt("host_heartbeat_ms")))
        return tuple(out)

    @classmethod
    def frame_address(cls, config: DriveConfig, can_id: int) -> int | None:
        """CANopen's predefined connection set: COB-ID = function code + node ID, except NMT (0x000)
        and SYNC (0x080), which every node reads."""
        return None if can_id in (0, SYNC_ID) or can_id > 0x7FF else can_id & 0x7F

    @classmethod
    def bus_advice(cls, config: DriveConfig, rate_hz: float, bitrate: int) -> list[str]:
        from mwov_hil.protocol.busload import bus_load

        def worst(cfg: DriveConfig, rate: float, wheels: int = 4) -> float:
            sched = [
                m
                for m in cls.schedule(cfg, rate)
                if not any(m.name.endswith(f"node {i}") or f"node {i} " in m.name for i in cfg.wheels.ids[wheels:])
            ]
            return bus_load(rate, bitrate, sched).load_worst_pct

        def opt(**kw: Any) -> DriveConfig:
            return DriveConfig(config.kind, config.wheels, {**config.options, **kw})

        d = float(config.opt("rate_hz"))
        out = [f"the cia402 default control rate is {d:g} Hz (--cia402-rate-hz): {worst(config, d):.1f} % worst case",
               f"two buses, two drives each: {worst(config, rate_hz, 2):.1f} % worst case per bus"]
        if config.opt("status_every") == 1:
            out.append(f"statusword TPDO every 10th SYNC (--cia402-status-every 10): "
                       f"{worst(opt(status_every=10), rate_hz):.1f} %; with two buses: "
                       f"{worst(opt(status_every=10), rate_hz, 2):.1f} % per bus")
        return out

    # -- frames in ----------------------------------------------------------------------------------
    def _take(self, msg: can.Message, cycle: int) -> bool:
        """One received frame; True if it was a PDO of ours."""
        cid = msg.arbitration_id
        p = self._pdo.get(cid)
        if p is not None:
            kind, i, st = p
            data = msg.data
            if len(data) < st.size:
                self.frames_unknown += 1
                return False
            if kind == "t1":
                if self.lifecycle == "active":
                    inc, vel = st.unpack_from(data)
                    s = self.wheel_map.sign[i]
                    self.accept_sample(i, s * inc * self.rad_per_inc[i], s * vel * self.rad_s_per_unit[i], cycle)
            else:
                v = st.unpack_from(data)
                self.statusword[i] = v[0]
                self.sw_seen[i] = True
                if len(v) > 1:
                    self.torque_actual_pm[i] = v[1]
                    self.wheels[i].torque_nm = self.wheel_map.sign[i] * v[1] * self.nm_per_pm[i]
                self.nodes[i].tpdo_values[0x6041] = v[0]  # the library's state decoding reads it there
                self._judge(i)
            self._got.add(cid)
            return True
        n = cid - 0x700
        if 0 <= n < 0x80 and n in self._index:
            i = self._index[n]
            if len(msg.data) >= 1:
                nmt = msg.data[0] & 0x7F  # the NMT state (0: boot-up)
                self.hb_state[i] = nmt
                self.hb_at[i] = self.clock()
                self.heartbeats[i] += 1
                if nmt == 0 and self.lifecycle == "active":
                    self.rebooted[i] = True
                    self.on_event("error", f"drive {self.ids[i]}: boot-up frame: the drive restarted")
                self._judge(i)
        assert self.net is not None
        self.net.notify(cid, msg.data, msg.timestamp)  # SDO responses, heartbeats, EMCY: the library
        return False

    def _on_emcy(self, i: int, e: EmcyError) -> None:
        self.emcy_count += 1
        desc = e.get_desc()
        if e.code & 0xFF00 == 0:
            self.emcy[i] = None
            self.on_event("info", f"drive {self.ids[i]}: EMCY 0x{e.code:04X} error reset")
        else:
            self.emcy[i] = e
            self.on_event("error", f"drive {self.ids[i]}: EMCY 0x{e.code:04X} ({desc or 'unknown'}), "
                                   f"error register 0x{e.register:02X}, data {bytes(e.data).hex()}")
        self._judge(i)

    def _pump(self, timeout_s: float) -> int:
        """Startup: take frames in (waiting up to timeout_s), keep the host heartbeat going."""
        self._heartbeat()
        assert self.io is not None
        n = 0
        for m in self.io.recv(timeout_s):
            n += self._take(m, self._cycle)
        return n

    def _heartbeat(self) -> None:
        now = time.monotonic()
        if now >= self._host_hb_next and self.io is not None:
            self._host_hb_next = now + self.cfg.opt("host_heartbeat_ms") / 1000.0
            self.io.send(0x700 + self.cfg.opt("host_id"), b"\x05")

    # -- health ---------------------------------------------------------------------------------------
    def _judge(self, i: int) -> None:
        w, sw = self.wheels[i], self.statusword[i]
        e = self.emcy[i]
        w.code = sw | ((e.code if e is not None else 0) << 16)
        if e is not None:
            w.health, w.detail = WheelHealth.FAULT, f"EMCY 0x{e.code:04X} {e.get_desc() or ''}".rstrip()
        elif self.sw_seen[i] and sw & SW_FAULT:
            w.health, w.detail = WheelHealth.FAULT, f"statusword 0x{sw:04X}: {self._state_name(sw)}"
        elif self.rebooted[i]:
            w.health, w.detail = WheelHealth.FAULT, "restarted (boot-up frame)"
        elif self.lifecycle != "active":
            w.health, w.detail = WheelHealth.INACTIVE, "not active"
        elif self.hb_state[i] not in (None, 5):
            w.health, w.detail = WheelHealth.INACTIVE, f"NMT {NMT_NAMES.get(self.hb_state[i] or 0, self.hb_state[i])}"
        elif self._state_name(sw) != "OPERATION ENABLED":
            w.health, w.detail = WheelHealth.INACTIVE, f"statusword 0x{sw:04X}: {self._state_name(sw)}"
        else:
            w.health, w.detail = WheelHealth.OK, ""

    _state_name = staticmethod(state_name)

    def read(self, cycle: int) -> Sequence[WheelState]:
        now = self.clock()
        live = self.cfg.opt("heartbeat_timeout_ms") / 1000.0
        for i, w in enumerate(self.wheels):
            if (self.hb_state[i] is not None and w.health != WheelHealth.LOST
                    and self.heartbeat_missing(i, self.hb_at[i], now, cycle, live)):
                w.health, w.detail = WheelHealth.LOST, f"no heartbeat for {now - self.hb_at[i]:.2f} s"
        return self.wheels

    # -- startup ----------------------------------------------------------------------------------
    def configure(self, timeout_s: float) -> None:
        assert self.io is not None
        net = self.net = _Bus(self.io)
        self.nodes = []
        for i, nid in enumerate(self.ids):
            node = BaseNode402(nid, canopen.import_od(self.od_path, nid))
            node.sdo.__class__ = _PumpedSdo
            node.sdo.pump = self._pump
            net.add_node(node)
            node.emcy.add_callback(functools.partial(self._on_emcy, i))
            self.nodes.append(node)
        end = time.monotonic() + timeout_s
        for node in self.nodes:
            node.nmt.state = "PRE-OPERATIONAL"  # NMT 0x80: PDO and heartbeat setup is done there
        present = [False] * 4
        while time.monotonic() < end and not all(present):
            self.check_interrupt("waiting for the CiA 402 drives")
            for i, node in enumerate(self.nodes):
                if not present[i]:
                    try:
                        dt = int.from_bytes(bytes(node.sdo.upload(0x1000, 0))[:4], "little")
                    except SdoCommunicationError:
                        continue
                    except SdoAbortedError as e:  # it answered: present, and it refuses to say what it is
                        raise sdo_error(node.id or 0, 0x1000, 0, "read device type", e) from None
                    present[i] = True
                    if dt & 0xFFFF != 402:
                        raise DriveError(f"node {node.id} reports device type 0x{dt:08X} (profile {dt & 0xFFFF}), "
                                         "not a CiA 402 drive; refusing to run", exit_code=2)
            if not all(present):
                self._pump(0.05)
        silent = [self.ids[i] for i in range(4) if not present[i]]
        if silent:
            raise DriveError(f"no SDO answer from CiA 402 node(s) {', '.join(map(str, silent))} within {timeout_s:g} s "
                             "on the bus; is the emulator or the robot powered and connected (node IDs, bit rate)?")
        for i, node in enumerate(self.nodes):
            self.check_interrupt("configuring the CiA 402 drives")
            self._configure_node(i, node)
        self.on_event("info", "CiA 402 drives configured: RPDO1 0x6040+0x6071, TPDO1 0x6064+0x606C, TPDO2 0x6041"
                      + ("+0x6077" if self._tpdo2_torque else "") + f" (every {self._status_every} SYNC), every other "
                      f"PDO disabled, CST (0x6060 = 10), heartbeat {self.cfg.opt('heartbeat_ms')} ms")
        self.lifecycle = "inactive"

    def _plans(self, od: od_mod.ObjectDictionary) -> list[PdoPlan]:
        def bits(idx: int) -> tuple[int, int, int]:
            return (idx, 0, len(variable(od, idx)))

        t2 = (bits(0x6041),) + ((bits(0x6077),) if self._tpdo2_torque else ())
        return [PdoPlan("r", 1, tuple(bits(i) for i in RPDO_MAP), 1),  # synchronous: actuated at the next SYNC
                PdoPlan("t", 1, tuple(bits(i) for i in TPDO1_MAP), 1),  # sampled and sent at every SYNC
                PdoPlan("t", 2, t2, self._status_every)]

    def _configure_node(self, i: int, node: BaseNode402) -> None:
        """One drive in PRE-OPERATIONAL: identity, PDOs (written, read back), units, mode, SYNC period,
        interpolation period, heartbeats; everything by SDO, every refusal one line."""
        nid, od = node.id or 0, node.object_dictionary
        io = NodeSdo(nid, node.sdo, od)
        vendor = io.read(0x1018, 1, "identity: vendor ID", absent_ok=True) if 0x1018 in od else None
        product = io.read(0x1018, 2, "identity: product code", absent_ok=True) if 0x1018 in od else None
        if vendor is None:
            vendor = eds_vendor(od)
        self.on_event("info", f"node {nid}: CiA 402 drive, vendor 0x{vendor:08X}"
                      + (f" product 0x{product:08X}" if product is not None else ""))
        self._tpdo2_torque = mappable(od, 0x6077)
        plans = self._plans(od)
        cobs = configure_pdos(io, plans, {"r": 0x200, "t": 0x180})
        r1, t1, t2 = plans
        self._rpdo_cob[i] = cobs["RPDO1"]
        self._pdo[cobs["TPDO1"]] = ("t1", i, layout(od, t1))
        self._pdo[cobs["TPDO2"]] = ("t2", i, layout(od, t2))
        if layout(od, r1).format != self._rpdo.format:
            raise DriveError(f"node {nid}: RPDO1 layout {layout(od, r1).format} is not <Hh", exit_code=2)
        self._library_maps(node, plans, cobs)
        # units, from the drive itself (its 0x6076, 0x6072, 0x608F, 0x60A8/0x60A9, factor group)
        sc = resolve(lambda idx, sub: io.read(idx, sub, "units", absent_ok=True), vendor=vendor, node=f"node {nid}",
                     **unit_options(self.cfg, i))
        self.scalings[i] = sc
        g = self.wheel_map.gear_ratio[i]
        self.rad_per_inc[i], self.rad_s_per_unit[i], self.nm_per_pm[i] = sc.wheel(g)
        self.max_pm[i] = sc.max_units
        self.on_event("info", f"node {nid}: scaling: {sc.describe(g)}")
        if sc.max_units <= 0:
            raise DriveError(f"node {nid}: max torque 0x6072 is {sc.max_units}: the drive would produce no torque; "
                             "write the motor's limit into the drive", exit_code=2)
        if sc.max_units < 1000:
            self.on_event("warning", f"node {nid}: max torque 0x6072 = {sc.max_units} per mille limits the torque to "
                                     f"{sc.max_units * self.nm_per_pm[i]:.3g} N·m at the wheel")
        # modes of operation: CST, where 0x6502 says it is supported (a drive without 0x6502 is asked by 0x6061)
        supported = io.read(0x6502, 0, "supported drive modes", absent_ok=True) if 0x6502 in od else None
        if supported is not None and not supported & (1 << (CST - 1)):
            raise DriveError(f"node {nid} does not support cyclic synchronous torque (0x6502 = 0x{supported:08X})",
                             exit_code=2)
        io.write(0x6060, 0, CST, "modes of operation (10: CST)", size=1)
        shown = io.read(0x6061, 0, "modes of operation display")
        if shown != CST:
            raise DriveError(f"node {nid}: modes of operation display 0x6061 = {shown}, not 10 (CST)", exit_code=2)
        node.setup_402_state_machine(read_pdos=False)
        # the SYNC period and the interpolation period the drive's cyclic modes use (CiA 301 0x1006, CiA 402 0x60C2)
        if 0x1006 in od:
            io.write(0x1006, 0, round(self.dt * 1e6), "communication cycle period (µs)", size=4)
        if 0x60C2 in od:
            v, e = interpolation_period(self.dt)
            io.write(0x60C2, 1, v, "interpolation time period value", size=1)
            io.write(0x60C2, 2, e, "interpolation time index", size=1)
        io.write(0x1017, 0, self.cfg.opt("heartbeat_ms"), "producer heartbeat time (ms)", size=2)
        io.write(0x1016, 1, (self.cfg.opt("host_id") << 16) | self.cfg.opt("heartbeat_timeout_ms"),
                 "consumer heartbeat time (host node, ms)", size=4)

    @staticmethod
    def _library_maps(node: BaseNode402, plans: Sequence[PdoPlan], cobs: dict[str, int]) -> None:
        """canopen's own PdoMap objects, filled locally with what was written (what the library decodes with):
        never saved by the library (see pdo.py for why)."""
        for p in plans:
            m = _pdo_maps(node.rpdo if p.kind == "r" else node.tpdo)[p.number]
            m.clear()
            for idx, sub, _bits in p.entries:
                m.add_variable(idx, sub)
            m.cob_id, m.enabled, m.trans_type = cobs[p.name], True, p.trans_type

    def _send_sync(self) -> None:
        assert self.io is not None
        if self.io.send(SYNC_ID, b""):
            self.syncs_sent += 1

    def _step_all(self, cws: Sequence[int], timeout_s: float) -> None:
        """One handshake step: controlwords out (RPDO1, zero torque), one SYNC, then the TPDO2 of every
        drive (the statusword after the drive actuated the controlword)."""
        assert self.io is not None
        for i in range(4):
            self.io.send(self._rpdo_cob[i], self._rpdo.pack(cws[i], 0))
        self._got = set()
        want = {c for c, p in self._pdo.items() if p[0] == "t2"}
        if self._sync_mode == "loop":
            self._send_sync()
        end = time.monotonic() + timeout_s
        while not want <= self._got and time.monotonic() < end:
            self._pump(min(0.005, max(end - time.monotonic(), 0.0)))

    def activate(self, timeout_s: float) -> None:
        assert self.io is not None and self.net is not None
        self._deactivated = False
        self._started = True
        self.rebooted = [False] * 4
        self.hb_state = [None] * 4
        for node in self.nodes:
            node.nmt.state = "OPERATIONAL"  # NMT 0x01 start remote node
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and any(s != 5 for s in self.hb_state):
            self.check_interrupt("waiting for NMT OPERATIONAL")
            self._pump(0.01)
        if any(s != 5 for s in self.hb_state):
            states = ", ".join(f"{self.ids[i]}: {'silent' if s is None else NMT_NAMES.get(s, s)}"
                               for i, s in enumerate(self.hb_state))
            raise DriveError(f"CiA 402 drives did not report NMT OPERATIONAL within {timeout_s:g} s ({states})")
        self._sync_mode = self._choose_sync()
        if self._sync_mode == "periodic":
            self._periodic_sync = self.net.sync
            self.net.sync.start(self.dt)
        target = "OPERATION ENABLED"
        table = State402.TRANSITIONTABLE
        last = [self.statusword[i] if self.sw_seen[i] else None for i in range(4)]
        self._step_all([0x0000] * 4, 0.05)  # a first statusword from every drive
        while time.monotonic() < end:
            self.check_interrupt("enabling the CiA 402 drives")
            cws = []
            for i, _node in enumerate(self.nodes):
                sw = self.statusword[i]
                if last[i] != sw:
                    self.on_event("info", f"drive {self.ids[i]}: statusword 0x{sw:04X} {self._state_name(sw)}")
                    last[i] = sw
                st = self._state_name(sw)
                if st == "FAULT":
                    self.on_event("warning", f"drive {self.ids[i]} is in FAULT at the start of the run: fault reset")
                if st == target:
                    cws.append(State402.CW_OPERATION_ENABLED)
                    continue
                nxt = target if (st, target) in table else State402.next_state_indirect(st)
                cws.append(table.get((st, nxt), State402.CW_DISABLE_VOLTAGE))
            if all(self._state_name(s) == target for s in self.statusword):
                break
            self._cw = 0
            self._step_all(cws, 0.05)
        if not all(self._state_name(s) == target for s in self.statusword):
            states = ", ".join(f"{self.ids[i]}: {self._state_name(s)}" for i, s in enumerate(self.statusword))
            raise DriveError(f"CiA 402 drives did not reach OPERATION ENABLED within {timeout_s:g} s ({states})")
        self._cw = State402.CW_OPERATION_ENABLED
        self.emcy = [None] * 4  # a fault reset cleared them (the drives sent the error reset EMCY)
        self.lifecycle = "active"
        for i in range(4):
            self._judge(i)
        self._want = {c for c, p in self._pdo.items() if p[0] == "t1"}
        self._want_t2 = {c for c, p in self._pdo.items() if p[0] == "t2"}
        bus = self.io.bus
        native = type(bus)._send_periodic_internal is not can.BusABC._send_periodic_internal
        where = ("the control loop at the start of each cycle" if self._sync_mode == "loop"
                 else f"the bus's broadcast manager ({type(bus).__name__}.send_periodic)" if native
                 else f"python-can's send_periodic thread ({type(bus).__name__} has no broadcast manager)")
        self.on_event(
            "info",
            f"drives enabled (OPERATION ENABLED, CST); SYNC every {self.dt * 1e3:.3f} ms sent by {where}; "
            "each cycle uses the TPDOs sampled at its SYNC and the torque it writes is applied from the "
            "next SYNC: one control period of actuation delay",
        )

    def _choose_sync(self) -> str:
        mode = self.cfg.opt("sync")
        if self.lockstep:
            return "loop"  # a SYNC is what advances the plant: only the loop may send it
        if mode == "auto":
            bus = self.io.bus if self.io is not None else None
            native = bus is not None and type(bus)._send_periodic_internal is not can.BusABC._send_periodic_internal
            return "periodic" if native else "loop"
        return mode

    # -- cyclic -----------------------------------------------------------------------------------------
    def poll(self, timeout_s: float, cycle: int) -> int:
        if self.io is None or self.net is None:
            return 0
        self._cycle = cycle
        # real time: a whole-host freeze before this poll stood the cycle count still while the wheels moved;
        # the TPDOs of the SYNC sent below are sampled after it (base.credit_freeze; nothing in lockstep)
        self.credit_freeze(cycle)
        if self.lifecycle == "active" and cycle > self._sync_cycle:
            self._sync_cycle = cycle
            self._got = set()
            if self._sync_mode == "loop":
                self._send_sync()
            elif not self._sync_aligned and self._periodic_sync is not None:
                # restart the broadcast manager's SYNC at this first deadline: its SYNCs then come just
                # after the loop's deadlines (same clock, same period), and each cycle waits for its TPDOs
                self._periodic_sync.stop()
                self._periodic_sync.start(self.dt)
                self._sync_aligned = True
            timeout_s = max(timeout_s, 0.4 * self.dt)  # real time: wait for this SYNC's TPDOs, well within the period
        self._heartbeat()
        n = 0
        end = time.perf_counter() + timeout_s
        want = self._want | (self._want_t2 if (cycle % self._status_every) == 0 else set())
        while True:
            for m in self.io.recv(max(end - time.perf_counter(), 0.0)):
                n += self._take(m, cycle)
            if self.lifecycle != "active" or want <= self._got or time.perf_counter() >= end:
                break
        if self.lifecycle == "active" and not self._want <= self._got and timeout_s > 0:
            self.cycle_waits_timed_out += 1
        return n

    def write(self, torques_nm: Sequence[float]) -> None:
        if self.io is None:
            return
        pack, send, cw = self._rpdo.pack, self.io.send, self._cw
        sign = self.wheel_map.sign
        for i in range(4):
            pm = self._per_mille(i, sign[i] * torques_nm[i])
            send(self._rpdo_cob[i], pack(cw, pm))

    def _per_mille(self, i: int, t_motor_side_sign: float) -> int:
        """Wheel torque (already signed for the motor) -> 0x6071 per mille, clamped to 0x6072."""
        if not math.isfinite(t_motor_side_sign):
            self.nonfinite += 1
            return 0
        if self.nm_per_pm[i] <= 0:  # units not known yet (before configure read them): nothing but zero
            return 0
        pm = round(t_motor_side_sign / self.nm_per_pm[i])
        mx = self.max_pm[i]
        if pm > mx or pm < -mx:
            self.clamped += 1
            return mx if pm > 0 else -mx
        return pm

    # -- shutdown ---------------------------------------------------------------------------------------
    def deactivate(self) -> None:
        if self._deactivated or self.io is None or self.net is None:
            self.lifecycle = "inactive" if self.lifecycle != "unconfigured" else self.lifecycle
            return
        self._deactivated = True
        self.lifecycle = "inactive"
        try:
            self._cw = State402.CW_DISABLE_VOLTAGE
            if self._started:
                # zero torque + disable voltage (transition 9 -> SWITCH ON DISABLED), actuated at a SYNC
                for _ in range(3):
                    self._step_all([State402.CW_DISABLE_VOLTAGE] * 4, 0.03)
                    if all(self._state_name(s) in ("SWITCH ON DISABLED", "FAULT") for s in self.statusword):
                        break
                if self._periodic_sync is not None:
                    self._periodic_sync.stop()
                    self._periodic_sync = None
                for node in self.nodes:
                    node.nmt.state = "PRE-OPERATIONAL"
                end = time.monotonic() + 0.05
                while time.monotonic() < end:
                    self._pump(0.01)
                self._audit_disabled()
        except Exception as e:  # the bus may be gone; say so, never raise
            self.on_event("error", f"shutdown: could not disable the CiA 402 drives: {e}")
        for i in range(4):
            self._judge(i)

    def _audit_disabled(self) -> None:
        """The safe-state promise: every drive confirmed out of OPERATION ENABLED by its own statusword,
        asked again by SDO (a TPDO2 from before the disable proves nothing), told again where it is not,
        and named in `left_enabled` (the run then ends non-zero) if it still is."""
        enabled_states = ("OPERATION ENABLED", "QUICK STOP ACTIVE", "UNKNOWN")
        self.left_enabled = []
        for i, node in enumerate(self.nodes):
            nid = self.ids[i]
            io = NodeSdo(nid, node.sdo, node.object_dictionary)
            try:
                sw = io.read(0x6041, 0, "statusword (shutdown check)") or 0
                if self._state_name(sw) in enabled_states:
                    io.write(0x6040, 0, State402.CW_DISABLE_VOLTAGE, "controlword (disable voltage, again)", size=2)
                    sw = io.read(0x6041, 0, "statusword (shutdown check, again)") or 0
            except DriveError as e:
                self.on_event("error", f"shutdown: {e}")
                self.left_enabled.append(nid)
                continue
            self.statusword[i] = sw
            if self._state_name(sw) in enabled_states:
                self.left_enabled.append(nid)
        if self.left_enabled:
            self.on_event(
                "error",
                f"shutdown: CiA 402 node(s) {', '.join(map(str, self.left_enabled))} still "
                "report OPERATION ENABLED (or could not be asked) after disable voltage, asked twice: "
                "switch their power off",
            )
        else:
            states = ", ".join(f"{self.ids[i]}: {self._state_name(s)}" for i, s in enumerate(self.statusword))
            self.on_event("info", f"drives out of OPERATION ENABLED, confirmed by SDO ({states}); NMT PRE-OPERATIONAL")

    def close(self) -> None:
        if self._periodic_sync is not None:
            try:
                self._periodic_sync.stop()
            except Exception:
                pass

    def extra_counters(self) -> dict[str, Any]:
        return {
            "frames_rejected": self.frames_unknown,
            "rejected_by": {"short PDO": self.frames_unknown},
            "frames_lost": None,  # PDOs carry no counter
            "clamped": self.clamped,
            "nonfinite_torques": self.nonfinite,
            "syncs_sent": self.syncs_sent,
            "sync_by": self._sync_mode,
            "tpdo_waits_timed_out": self.cycle_waits_timed_out,
            "emcy": self.emcy_count,
            "heartbeats": list(self.heartbeats),
        }
