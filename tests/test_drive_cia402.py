"""The CiA 402 drive (mwov_hil/drives/cia402.py, through the canopen library) and its device twin
(plant_emulator/devices/cia402.py, canopen LocalNodes): the power state machine against the
library's statusword table, the PDO maps as written by SDO, units from the object dictionary, EMCY,
heartbeat loss, fault reset, the vendor-EDS option and bad input, host <-> twin on a `virtual` bus."""

from __future__ import annotations

import dataclasses
import math
import re
import struct
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest
from canopen.profiles.p402 import State402
from canopen.sdo import SdoAbortedError

from drive_rig import Rig
from mwov_hil.drives import DriveConfigError, DriveError, WheelHealth, build_config
from mwov_hil.drives.cia402 import DEFAULT_EDS, Cia402Drive
from mwov_hil.records import CYCLE_INDEX as CI
from mwov_hil.protocol.busload import bus_load
from mwov_hil.scenarios import load_scenario
from mwov_hil.sim import simulate
from plant_emulator.devices import DeviceLimits
from plant_emulator.devices import cia402 as twin

EDS = Path(DEFAULT_EDS).read_text()


def _eds(tmp_path: Path, name: str, **changes: str) -> str:
    """A vendor EDS: the shipped one with some DefaultValue lines changed ({"6076": "2500"})."""
    text = EDS
    for sec, value in changes.items():
        text, n = re.subn(rf"(\[{sec}\]\n(?:[^\[]*?\n)?DefaultValue=)[^\n]*", rf"\g<1>{value}", text, count=1)
        assert n == 1, sec
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def _sc(seconds: float):
    return dataclasses.replace(load_scenario("case2"), duration_s=seconds)


# -- the twin alone: the power state machine --------------------------------------------------------
class _Twin:
    def __init__(self, **opts) -> None:
        self.sent: list[tuple[int, bytes]] = []
        self.dev = twin.Cia402Devices(build_config("cia402", options=opts), 0.002, DeviceLimits(),
                                      lambda i, d: self.sent.append((i, d)))
        self.d = self.dev.drives[0]

    def sdo(self, index: int, sub: int, fmt: str, value: int) -> None:
        self.d.node.set_data(index, sub, struct.pack("<" + fmt, value), check_writable=True)

    def lib_state(self) -> str:
        """The state the library's table (the host side) reads from the twin's statusword."""
        sw = self.dev.statusword(self.d)
        return next(s for s, (m, b) in State402.SW_MASK.items() if sw & m == b)


def test_statusword_follows_the_controlword_through_the_power_state_machine():
    t = _Twin()
    d, dev = t.d, t.dev
    steps = [  # (controlword, expected state): CiA 402 transitions, and commands a real drive ignores
        (0x000F, "SWITCH ON DISABLED"),  # enable operation straight from SWITCH ON DISABLED: ignored
        (0x0006, "READY TO SWITCH ON"),  # 2 shutdown
        (0x0007, "SWITCHED ON"),  # 3 switch on
        (0x000F, "OPERATION ENABLED"),  # 4 enable operation
        (0x0007, "SWITCHED ON"),  # 5 disable operation
        (0x000F, "OPERATION ENABLED"),
        (0x0002, "QUICK STOP ACTIVE"),  # 11 quick stop
        (0x000F, "OPERATION ENABLED"),  # 16
        (0x0006, "READY TO SWITCH ON"),  # 8 shutdown
        (0x000F, "OPERATION ENABLED"),  # 3+4
        (0x0000, "SWITCH ON DISABLED"),  # 9 disable voltage
    ]
    for cw, want in steps:
        dev._command(d, cw)
        assert t.lib_state() == want, (hex(cw), twin.STATE_NAMES[d.state])
    dev._command(d, 0x0006)
    dev._command(d, 0x000F)
    dev.fault(0, 0x2310)
    assert t.lib_state() == "FAULT REACTION ACTIVE" and dev.torques([0.0] * 4)[0] == 0.0
    dev.tick(0.0, 0)
    assert t.lib_state() == "FAULT"
    dev._command(d, 0x000F)
    assert t.lib_state() == "FAULT"  # only a fault reset leaves FAULT
    dev._command(d, 0x0080)  # rising edge of bit 7: fault reset (15)
    assert t.lib_state() == "SWITCH ON DISABLED" and d.error_code == 0
    dev.fault(0, 0x2310)
    dev.tick(0.0, 0)
    dev._command(d, 0x0080)  # bit 7 already set: no edge, no reset
    assert t.lib_state() == "FAULT"


def test_target_torque_is_applied_at_the_sync_after_it_arrived_and_echoed_in_0x6077():
    t = _Twin()
    dev, d = t.dev, t.d
    for dd in dev.drives:  # map as the host does, for drive 1 only
        dev._set_nmt(dd, twin.NMT_PREOP)
    for idx, sub, fmt, v in [(0x1600, 0, "B", 0), (0x1600, 1, "I", 0x60400010), (0x1600, 2, "I", 0x60710010),
                             (0x1600, 0, "B", 2), (0x1400, 2, "B", 1), (0x1A01, 1, "I", 0x60410010),
                             (0x1A01, 2, "I", 0x60770010), (0x1A01, 0, "B", 2), (0x1801, 2, "B", 1),
                             (0x1801, 1, "I", 0x281), (0x6060, 0, "b", 10)]:
        if idx == 0x1A01 and sub == 1:
            t.sdo(0x1A01, 0, "B", 0)
        t.sdo(idx, sub, fmt, v)
    dev._set_nmt(d, twin.NMT_OPERATIONAL)
    for cw in (6, 7, 15):
        dev._command(d, cw)
    rpdo = lambda pm: can.Message(arbitration_id=0x201, data=struct.pack("<Hh", 0x0F, pm))  # noqa: E731
    sync = can.Message(arbitration_id=0x80, data=b"")
    assert dev.handle(rpdo(250), 0.0) is False
    assert dev.torques([0.0] * 4)[0] == 0.0  # received, not yet actuated
    assert dev.handle(sync, 0.0) is True
    dev.send_feedback([0.0] * 4, [0.0] * 4, 0)
    assert dev.torques([0.0] * 4)[0] == pytest.approx(250 * 10000 / 1e6)  # per mille of 0x6076 = 10 N m
    tpdo2 = [data for cid, data in t.sent if cid == 0x281][-1]
    sw, actual = struct.unpack("<Hh", tpdo2)
    assert actual == 250 and sw & 0x6F == 0x27


# -- host <-> twin ------------------------------------------------------------------------------------
def test_pdo_maps_heartbeat_and_mode_as_written_by_sdo():
    with Rig("cia402", _sc(0.2)) as rig:
        node = rig.node()
        node.drive.configure(5.0)
        for d in rig.emu.devices.drives:
            nid = d.nid
            u32 = lambda i, s, n=d.node: int.from_bytes(n.get_data(i, s), "little")  # noqa: E731
            assert u32(0x1600, 0) == 2 and u32(0x1600, 1) == 0x60400010 and u32(0x1600, 2) == 0x60710010
            assert u32(0x1400, 2) == 1 and u32(0x1400, 1) == 0x200 + nid  # synchronous, enabled
            assert [u32(0x1A00, s) for s in (1, 2)] == [0x60640020, 0x606C0020] and u32(0x1800, 2) == 1
            assert [u32(0x1A01, s) for s in (1, 2)] == [0x60410010, 0x60770010] and u32(0x1801, 1) == 0x280 + nid
            for idx in (0x1401, 0x1402, 0x1403, 0x1802, 0x1803):
                assert u32(idx, 1) & 0x80000000, hex(idx)  # every other PDO disabled
            assert u32(0x6060, 0) == 10
            assert u32(0x1017, 0) & 0xFFFF == 100 and u32(0x1016, 1) == (127 << 16) | 350
        # and read back through the library's own PDO upload, as another master would see it
        lib = node.drive.nodes[2]
        lib.tpdo.read()
        assert [v.index for v in lib.tpdo[1].map] == [0x6064, 0x606C] and lib.tpdo[2].trans_type == 1
        node.shutdown()


def test_the_twin_refuses_pdo_changes_a_real_drive_refuses():
    with Rig("cia402", _sc(0.2)) as rig:
        node = rig.node()
        node.startup()  # NMT OPERATIONAL now
        sdo = node.drive.nodes[0].sdo
        with pytest.raises(SdoAbortedError) as e:
            sdo[0x1A00][0].raw = 0
        assert e.value.code == 0x08000022  # PDO parameters only outside OPERATIONAL
        node.shutdown()  # back to PRE-OPERATIONAL
        with pytest.raises(SdoAbortedError) as e:
            sdo[0x1A00][1].raw = 0x60410010  # count is 2, not 0
        assert e.value.code == 0x06040043
        sdo[0x1A00][0].raw = 0
        with pytest.raises(SdoAbortedError) as e:
            sdo[0x1A00][1].raw = 0x60760020  # rated torque is not mappable
        assert e.value.code == 0x06040041
        with pytest.raises(SdoAbortedError):
            sdo[0x6060].raw = 8  # CSP: 0x6502 does not list it


def test_units_come_from_the_object_dictionary_and_the_options(tmp_path):
    eds = _eds(tmp_path, "vendor.eds", **{"6076": "2500", "608Fsub1": "16384"})
    opts = {"eds": eds, "encoder_increments": 16384}
    cfg = build_config("cia402", {"gear_ratio": 10.0, "sign": [1, -1, 1, 1]}, options=opts)
    s = Cia402Drive.sensing(cfg)
    assert s.torque_lsb_nm == pytest.approx(10 * 2500 / 1e6)  # per mille of 2.5 N m at the motor, x gear 10
    assert s.angle_lsb_rad == pytest.approx(2 * math.pi / (16384 * 10)) and s.actuation_delay_samples == 1
    with Rig("cia402", _sc(0.1), drives=cfg) as rig:
        node = rig.node()
        node.startup()
        d = node.drive
        assert d.nm_per_pm == [pytest.approx(0.025)] * 4
        d.write([1.0, 1.0, 0.0, 0.0])  # 1 N m at the wheel = 0.1 N m at the motor = 40 per mille
        d.poll(0.05, 0)  # the SYNC that actuates it
        import time

        time.sleep(0.05)
        t = rig.produced_torques()
        assert t[0] == pytest.approx(1.0) and t[1] == pytest.approx(1.0)  # sign -1 both ways
        tw = rig.emu.devices.drives[1]
        assert tw.applied_pm == -40
        node.shutdown()


def test_a_vendor_eds_that_disagrees_with_the_options_is_refused(tmp_path):
    eds = _eds(tmp_path, "vendor.eds", **{"608Fsub1": "8192"})
    with Rig("cia402", _sc(0.1), drive_options={"eds": eds, "encoder_increments": 4096}) as rig:
        node = rig.node()
        with pytest.raises(DriveError) as e:
            node.startup()
        assert e.value.exit_code == 2 and "0x608F" in str(e.value)
        node.shutdown()


@pytest.mark.parametrize("section,value,words", [("1000", "0x00020191", "not a CiA 402 drive"),
                                                  ("6502", "0x00000080", "does not support cyclic synchronous torque")])
def test_the_wrong_kind_of_drive_is_refused(tmp_path, section, value, words):
    eds = _eds(tmp_path, "other.eds", **{section: value})
    with Rig("cia402", _sc(0.1), drive_options={"eds": eds}) as rig:
        node = rig.node()
        with pytest.raises(DriveError) as e:
            node.startup()
        assert e.value.exit_code == 2 and words in str(e.value) and "\n" not in str(e.value)
        node.shutdown()


def test_bad_eds_and_options_are_one_line_config_errors(tmp_path):
    broken = tmp_path / "broken.eds"
    broken.write_text("[1000\nthis is not an EDS")
    lacking = tmp_path / "lacking.eds"
    lacking.write_text(re.sub(r"\[6071\][^\[]*", "", EDS))
    for opts, words in [({"eds": "/no/such.eds"}, "no such file"), ({"eds": str(broken)}, "not a readable EDS"),
                        ({"eds": str(lacking)}, "0x6071 (target torque)"), ({"status_every": 0}, "status_every"),
                        ({"sync": "sometimes"}, "sync must be one of"), ({"host_id": 2}, "also a drive's node ID")]:
        with pytest.raises(DriveConfigError) as e:
            build_config("cia402", options=opts)
        assert words in str(e.value) and "\n" not in str(e.value), str(e.value)
    from inproc import cli  # run's entry point in this process: refused before any bus or child starts

    r = cli("run", "--drives", "cia402", "--cia402-eds", "/no/such.eds", "--no-log", "-q")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no such file" in r.stderr


def test_the_run_summary_states_the_truth_rate_the_run_received(tmp_path):
    # The emulator sends its ground truth every 10 plant periods: at cia402's 500 Hz that is 50 Hz. The
    # summary used to say "100 Hz" whatever the rate.
    r = subprocess.run([sys.executable, "-m", "mwov_hil", "run", "--drives", "cia402", "--lockstep", "--scenario",
                        "case2", "--duration", "1", "--no-log", "-q"], capture_output=True, text=True, timeout=120,
                       cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "(errors against the emulator ground truth (50 Hz, interpolated)" in r.stdout, r.stdout


def test_lockstep_reproduces_the_simulation_bit_for_bit_with_the_one_period_delay():
    with Rig("cia402", _sc(0.6)) as rig:
        sc = rig.sc
        node = rig.node()
        node.startup()
        res = node.run()
    assert sc.rate_hz == 500.0 and len(res.cycles) == sc.steps
    sensing = Cia402Drive.sensing(node.drive.cfg)
    sim = simulate(dataclasses.replace(sc, sensing=sensing), "nnasmc-robust")
    est = res.cycles[:, CI["est_x"]:CI["est_x"] + 3]
    assert np.array_equal(est, sim.block("est", 3))
    assert np.array_equal(res.cycles[:, CI["u1"]:CI["u1"] + 4], sim.block("u", 4))
    undelayed = simulate(dataclasses.replace(sc, sensing=dataclasses.replace(sensing, actuation_delay_samples=0)),
                         "nnasmc-robust")
    assert not np.array_equal(est, undelayed.block("est", 3))  # the delay is real, and modelled


def test_the_direct_pdo_path_decodes_as_canopens_own_pdo_maps():
    """The one cyclic path packs and unpacks PDO bytes itself; canopen's PdoMap objects, filled with the
    mapping written at configure, must read the same values from the same frames (and build the
    same RPDO bytes), extremes included."""
    with Rig("cia402", _sc(0.2)) as rig:
        node = rig.node()
        node.startup()
        d = node.drive
        cases = [(0, 0), (1, -1), (2 ** 31 - 1, -(2 ** 31)), (-123456, 654321)]
        for i, lib in enumerate(d.nodes):
            t1, t2, r1 = lib.tpdo.map[1], lib.tpdo.map[2], lib.rpdo.map[1]
            t1.subscribe()
            t2.subscribe()
            kinds = {p[0]: (cob, p[2]) for cob, p in d._pdo.items() if p[1] == i}
            for pos, vel in cases:
                cob, st = kinds["t1"]
                assert cob == t1.cob_id
                data = struct.pack("<ii", pos, vel)
                d.net.notify(cob, data, 0.0)
                assert st.unpack_from(data) == (t1[0].raw, t1[1].raw) == (pos, vel)
            for sw, tq in ((0x0237, 0), (0x0008, -1000), (0xFFFF, 32767)):
                cob, st = kinds["t2"]
                assert cob == t2.cob_id
                data = struct.pack("<Hh", sw, tq)[:st.size]
                d.net.notify(cob, data, 0.0)
                assert st.unpack_from(data) == tuple(v.raw for v in t2)[:len(st.unpack_from(data))]
            for cw, tq in ((0x000F, 0), (0x0000, -32768), (0x0080, 1234)):
                r1[0].raw, r1[1].raw = cw, tq
                assert d._rpdo_cob[i] == r1.cob_id and bytes(r1.data) == d._rpdo.pack(cw, tq)


def _realtime(faults: dict, seconds: float = 2.0):
    with Rig("cia402", _sc(seconds), lockstep=False, faults=faults, cmd_timeout_ms=100.0) as rig:
        node = rig.node()
        node.startup()
        res = node.run()
        emu = rig.emu
        name = emu.fault_log[0][0] if emu.fault_log else None
        ms = None if name is None or emu.fault_to_zero_s(name) is None else emu.fault_to_zero_s(name) * 1e3
        states = [(twin.STATE_NAMES[d.state], d.nmt) for d in emu.devices.drives]
        return res, ms, states, rig.produced_torques(), emu


@pytest.mark.realtime
def test_an_emcy_drive_fault_is_decoded_logged_and_stops_the_run():
    res, ms, states, torques, emu = _realtime({"drive_fault_at_s": 0.3, "drive_fault_node": 2,
                                               "drive_fault_code": 0x2310})
    print(f"EMCY 0x2310 on drive 2 -> zero torque after {ms} ms; {res.fault}; drives {states}")
    assert res.stopped_by == "fault" and "driver 2 fault (EMCY 0x2310 Current)" in res.fault
    assert any("EMCY 0x2310 (Current), error register 0x03" in t for _, _, t in res.events)
    assert ms is not None and torques == [0.0] * 4
    assert states[1][0] == "FAULT" and all(s == ("SWITCH ON DISABLED", 127) for i, s in enumerate(states) if i != 1)


@pytest.mark.realtime
def test_heartbeat_loss_is_a_fault_stop_and_leaves_the_drives_safe():
    res, ms, states, torques, _ = _realtime({"heartbeat_loss_at_s": 0.3}, 2.5)
    print(f"heartbeat loss -> zero torque after {ms} ms; {res.fault}; drives {states}")
    assert res.stopped_by == "fault" and "lost (no heartbeat" in res.fault
    assert torques == [0.0] * 4 and all(s == ("SWITCH ON DISABLED", 127) for s in states)


def test_a_fault_is_reset_only_at_the_start_of_the_next_run():
    with Rig("cia402", _sc(0.4)) as rig:
        node = rig.node()
        node.startup()
        rig.emu.devices.fault(2, 0x4310)  # over temperature on drive 3, in lockstep
        res = node.run()
        assert res.stopped_by == "fault" and "driver 3 fault (EMCY 0x4310" in res.fault
        assert rig.emu.devices.drives[2].state == twin.FAULT  # shutdown did not clear it
        node2 = rig.node()
        node2.startup()
        assert any("drive 3 is in FAULT at the start of the run: fault reset" in t for _, _, t in node2.events)
        assert [w.health for w in node2.drive.read(0)] == [WheelHealth.OK] * 4
        node2.shutdown()


def test_bus_load_at_1khz_does_not_fit_and_the_default_rate_does():
    cfg = build_config("cia402")
    fast = bus_load(1000.0, 1_000_000, Cia402Drive.schedule(cfg, 1000.0))
    slow = bus_load(500.0, 1_000_000, Cia402Drive.schedule(cfg, 500.0))
    print(f"cia402 1 kHz {fast.load_nominal_pct:.1f} / {fast.load_worst_pct:.1f} %, "
          f"500 Hz {slow.load_nominal_pct:.1f} / {slow.load_worst_pct:.1f} %")
    assert fast.load_worst_pct > 100.0 and slow.load_worst_pct < 70.0
    assert Cia402Drive.control_rate_hz(cfg, 1000.0) == 500.0
    advice = Cia402Drive.bus_advice(cfg, 1000.0, 1_000_000)
    assert any("500 Hz" in a for a in advice) and any("two buses" in a for a in advice)
