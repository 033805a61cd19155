"""Runs over several buses: a FrameIO per bus behind one drive, the emulator serving every bus,
frames on the bus of their wheel, counters per bus, lockstep across buses."""

from __future__ import annotations

import dataclasses
import sys
import threading
import uuid

import can
import numpy as np
import pytest

from mwov_hil.drives import DriveConfigError, build_config, get_drive_class
from mwov_hil.drives.multibus import RoutedBus, make_route
from mwov_hil.records import CYCLE_INDEX as CI
from mwov_hil.runtime.compose import make_node
from mwov_hil.runtime.node import NodeConfig
from mwov_hil.scenarios import load_scenario
from mwov_hil.sim import simulate
from plant_emulator import EmulatorConfig, PlantEmulator
from plant_emulator.buses import routed_bus


class TwoBusRig:
    """Host and emulator on two python-can buses (virtual or loopback), plus a listener per bus."""

    def __init__(self, kind: str, sc, lockstep: bool = True, interface: str = "virtual", **bus_kw) -> None:
        self.drives = build_config(kind)
        chans = [f"mb{i}-{uuid.uuid4().hex[:10]}" for i in range(2)]
        kw = (
            dict(bus_kw, fd=True)
            if get_drive_class(kind).fd_mode(self.drives)[0] and interface == "loopback"
            else bus_kw
        )
        self.host = [can.Bus(interface=interface, channel=c, **kw) for c in chans]
        self.listen = [can.Bus(interface=interface, channel=c, **kw) for c in chans]
        emu_buses = [can.Bus(interface=interface, channel=c, **kw) for c in chans]
        cfg = EmulatorConfig(lockstep=lockstep, drives=self.drives, cmd_timeout_s=0.1)
        self.emu_bus = routed_bus(emu_buses, self.drives, truth_id=cfg.truth_id, names=chans)
        self.emu = PlantEmulator(self.emu_bus, sc, cfg)
        self.sc = sc
        self.lockstep = lockstep
        self._switch = sys.getswitchinterval()
        sys.setswitchinterval(0.0005)
        self.thread = threading.Thread(target=self.emu.run, daemon=True)
        self.thread.start()

    def node(self):
        return make_node(self.host, self.sc, "nnasmc-robust", drives=self.drives,
                         node=NodeConfig(lockstep=self.lockstep), keep_cycles_s=float("inf"))

    def heard(self) -> list[set[int]]:
        out = []
        for b in self.listen:
            ids = set()
            m = b.recv(0.0)
            while m is not None:
                ids.add(m.arbitration_id)
                m = b.recv(0.0)
            out.append(ids)
        return out

    def close(self) -> None:
        self.emu.stop()
        self.thread.join(3)
        for b in self.host + self.listen:
            b.shutdown()
        self.emu_bus.shutdown()
        sys.setswitchinterval(self._switch)


def test_the_route_puts_each_frame_on_its_wheel_s_bus():
    cfg = build_config("odrive")  # nodes 0..3
    route = make_route(get_drive_class("odrive"), cfg, (0, 0, 1, 1))
    assert [route(n << 5 | 0x0E) for n in range(4)] == [0, 0, 1, 1]
    assert route(0x3F << 5 | 0x01) is None  # an ID no wheel's drive has: on every bus
    mcfg = build_config("moteus")
    mroute = make_route(get_drive_class("moteus"), mcfg, (0, 1, 0, 1))
    assert [mroute(0x8000 | n) for n in (1, 2, 3, 4)] == [0, 1, 0, 1]  # commands by destination
    assert [mroute(n << 8) for n in (1, 2, 3, 4)] == [0, 1, 0, 1]  # replies by source


def test_a_routed_bus_names_where_each_frame_came_from():
    ch = [f"rb{i}-{uuid.uuid4().hex[:8]}" for i in range(2)]
    a = [can.Bus(interface="virtual", channel=c) for c in ch]
    b = [can.Bus(interface="virtual", channel=c) for c in ch]
    rb = RoutedBus(a, lambda cid: None if cid == 0x80 else cid & 1, names=["left", "right"])
    try:
        rb.send(can.Message(arbitration_id=0x11, data=b"x", is_extended_id=False))
        rb.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        got0 = [b[0].recv(0.2), b[0].recv(0.05)]
        got1 = [b[1].recv(0.2), b[1].recv(0.2), b[1].recv(0.05)]
        assert got0[0] is not None and got0[0].arbitration_id == 0x80 and got0[1] is None  # 0x11 is bus 1's
        assert [m.arbitration_id for m in got1[:2] if m is not None] == [0x11, 0x80] and got1[2] is None
        b[1].send(can.Message(arbitration_id=0x22, data=b"y", is_extended_id=False))
        m = rb.recv(1.0)
        assert m is not None and m.arbitration_id == 0x22 and m.channel == "right"
        assert rb.stats()["sent"] == [1, 2]
    finally:
        for x in a + b:
            x.shutdown()


def test_a_drive_that_runs_on_one_bus_is_refused():
    sc = dataclasses.replace(load_scenario("case2"), duration_s=0.1)
    buses = [can.Bus(interface="virtual", channel=f"x{i}-{uuid.uuid4().hex[:6]}") for i in range(2)]
    try:
        with pytest.raises(DriveConfigError, match="runs on one bus"):
            make_node(buses, sc, "nnasmc-robust", drives=build_config("cia402"))
        with pytest.raises(DriveConfigError, match="bus 1 has no wheel"):
            make_node(buses, sc, "nnasmc-robust", drives=build_config("odrive"), bus_of_wheel=(0, 0, 0, 0))
    finally:
        for b in buses:
            b.shutdown()


@pytest.mark.parametrize("kind", ["odrive", "moteus"])
def test_lockstep_across_two_buses_reproduces_the_simulation(kind):
    sc = dataclasses.replace(load_scenario("case2"), duration_s=1.0)
    rig = TwoBusRig(kind, sc)
    try:
        node = rig.node()
        node.startup()
        res = node.run()
        heard = rig.heard()
    finally:
        rig.close()
    assert res.stopped_by == "end" and res.counters["hold_cycles"] == 0
    cls = get_drive_class(kind)
    sim = simulate(dataclasses.replace(sc, sensing=cls.sensing(rig.drives)), "nnasmc-robust")
    d = float(np.abs(res.cycles[:, CI["est_x"]:CI["est_x"] + 2] - sim.block("est", 3)[:, :2]).max())
    print(f"{kind} on two buses, lockstep vs sim: max |est diff| {d:.2e} m")
    assert d < 1e-4
    ids = rig.drives.wheels.ids
    addr = lambda cid: cls.frame_address(rig.drives, cid)  # noqa: E731
    truth = 0x300
    for b, wheels in ((0, ids[:2]), (1, ids[2:])):
        seen = {addr(c) for c in heard[b] if c != truth}
        assert seen == set(wheels), (b, seen)
    per = res.counters["buses"]
    assert len(per) == 2 and all(p["frames_tx"] > 4 * sc.steps // 2 - 1 for p in per)
    assert per[0]["frames_rx"] > per[1]["frames_rx"]  # the ground truth travels on the first bus only


def test_the_emulator_command_serves_repeated_channels(can_dir):
    import os
    import subprocess

    env = dict(os.environ, MWOV_CAN_DIR=can_dir)
    base = [sys.executable, "-m", "plant_emulator", "-i", "loopback", "-c", "left", "-c", "right", "--drives", "odrive"]
    p = subprocess.run(base + ["--duration", "0.3"], capture_output=True, text=True, timeout=60, env=env)
    assert p.returncode == 0, p.stderr
    assert "channel=left; interface=loopback, channel=right" in p.stdout
    # the refusals through the same entry point in this process (tests/inproc.py: they end before any bus opens)
    from inproc import run_inprocess

    args = ["plant_emulator", *base[3:]]
    p = run_inprocess([*args, "--bus-of-wheel", "0,0,0,0", "--duration", "0.3"], can_dir, env={"MWOV_CAN_DIR": can_dir})
    assert p.returncode == 2 and p.stderr.strip().splitlines() == ["plant-emulator: error: bus 1 has no wheel on it"]
    p = run_inprocess([*args, "-b", "1000000", "-b", "500000", "-b", "250000", "--duration", "0.3"], can_dir,
                      env={"MWOV_CAN_DIR": can_dir})
    assert p.returncode == 2 and "--bitrate given 3 times for 2 buses" in p.stderr


def test_buses_in_the_robot_file():
    from mwov_hil.scenarios.robot import RobotError, bus_of_wheel, robot_from_mapping

    veh = {"mass_kg": 10.0, "wheel_radius_m": 0.05, "half_width_m": 0.2, "half_length_m": 0.2,
           "body_inertia_kgm2": 0.5, "wheel_inertia_kgm2": 0.001, "wheel_friction_nms": 0.01}
    doc = {"vehicle": veh, "buses": [
        {"name": "front", "interface": "socketcan", "channel": "can0", "bitrate": 1_000_000, "wheels": [1, 2]},
        {"interface": "socketcan", "channel": "can1", "bitrate": 1_000_000, "data_bitrate": 5_000_000, "fd": True,
         "wheels": [4, 3]}]}
    r = robot_from_mapping(doc, "r.toml")
    assert [b.channel for b in r.buses] == ["can0", "can1"] and bus_of_wheel(r.buses) == (0, 0, 1, 1)
    assert r.buses[1].options() == {"data_bitrate": 5_000_000, "fd": True}
    for buses, msg in (
        ([{"channel": "can0", "wheels": [1, 2, 3]}], "wheel(s) 4 on no bus"),
        (
            [{"channel": "can0", "wheels": [1, 2]}, {"channel": "can1", "wheels": [2, 3, 4]}],
            "wheel 2 is already on bus #1",
        ),
        ([{"channel": "can0", "wheels": [1, 2, 3, 4], "baud": 5}], "unknown key(s) baud"),
        ([{"channel": "can 0", "wheels": [1, 2, 3, 4]}], "channel must be one word"),
        ([{"channel": "can0", "wheels": [1, 2, 3, 4], "bitrate": 0}], "bitrate must be a bit rate"),
        ({"channel": "can0"}, "array of tables"),
    ):
        with pytest.raises(RobotError, match=msg.replace("(", r"\(").replace(")", r"\)")):
            robot_from_mapping({"vehicle": veh, "buses": buses}, "r.toml")


def _run_cli(args, tmp_path, timeout=300, here=False):
    """`python -m mwov_hil run ARGS` as a real process, or (here=True: bad flags, refused before any bus or
    child starts) through the same entry point in this process (tests/inproc.py)."""
    import os
    import subprocess
    import tempfile

    from inproc import run_inprocess

    with tempfile.TemporaryDirectory(prefix="can-") as can_dir:  # a short path: AF_UNIX (conftest's can_dir)
        if here:
            return run_inprocess(["mwov_hil", "run", *args], tmp_path, env={"MWOV_CAN_DIR": can_dir})
        env = dict(os.environ, MWOV_CAN_DIR=can_dir)
        return subprocess.run([sys.executable, "-m", "mwov_hil", "run", *args], capture_output=True, text=True,
                              timeout=timeout, env=env, cwd=tmp_path)


def test_run_on_two_embedded_buses_in_lockstep(tmp_path):
    """`run --buses 2` on the embedded default: two loopback channels, the emulator child on both,
    the same result as one bus (lockstep), frames and load per bus in the summary."""
    import json

    out = {}
    for n in (1, 2):
        p = _run_cli(["--drives", "odrive", "--buses", str(n), "--lockstep", "--duration", "3", "--json", "-q",
                      "--no-log"], tmp_path)
        assert p.returncode == 0, p.stderr[-2000:]
        out[n] = json.loads(p.stdout)
    assert out[2]["rmse_pos_m"] == out[1]["rmse_pos_m"]
    buses = out[2]["counters"]["buses"]
    assert len(buses) == 2 and all(b["frames_tx"] >= 2 * 3000 for b in buses)  # two axes' torque frames each
    assert sum(b["frames_tx"] for b in buses) == out[2]["counters"]["frames_tx"]
    assert "buses" not in out[1]["counters"]


@pytest.mark.parametrize("args, msg", [
    (["--buses", "5"], "--buses must be 1..4"),
    (["--buses", "2", "-i", "loopback", "-c", "one"], "repeat -c once per bus"),
    (["--buses", "3", "-i", "loopback", "-c", "a", "-c", "b"], "--buses 3, but 2 buses are given"),
    (["--buses", "2", "--drives", "cia402"], "runs on one bus"),
    (["--buses", "2", "--drives", "odrive", "--bus-of-wheel", "0,0,0,0"], "bus 1 has no wheel on it"),
    (["--bus-of-wheel", "0,0,1,1", "--drives", "odrive"], "needs several buses"),
    (["-i", "virtual", "-c", "a", "-c", "b", "--drives", "odrive"], "in-process emulator"),
])
def test_bad_bus_flags_are_one_line_and_exit_2(args, msg, tmp_path):
    p = _run_cli([*args, "--duration", "1", "--no-log"], tmp_path, here=True)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and msg in lines[0], lines


@pytest.mark.realtime
def test_run_on_two_embedded_buses_in_real_time(tmp_path):
    """The real-time path (the preflight's stream meter hooks every bus's frames) on two buses."""
    import json

    p = _run_cli(["--drives", "odrive", "--buses", "2", "--duration", "2", "--json", "-q", "--no-log"], tmp_path)
    assert p.returncode in (0, 3), p.stderr[-2000:]  # 3: a fault stop a loaded machine may cause, not a crash
    s = json.loads(p.stdout)
    assert len(s["counters"]["buses"]) == 2 and all(b["frames_tx"] > 0 for b in s["counters"]["buses"])


def test_each_bus_has_its_own_predicted_load():
    from mwov_hil.drives import build_config
    from mwov_hil.log.bus_load import format_load, predicted_for
    from mwov_hil.runtime.run import predicted_load

    cfg = build_config("odrive")
    one = predicted_load(cfg, 1000.0, 1_000_000)
    two = predicted_load(cfg, 1000.0, 1_000_000, None, ["can0", "can1"], (0, 0, 1, 1))
    assert one is not None and two is not None and "buses" not in one
    assert one["worst_pct"] == pytest.approx(108.5, abs=0.1)
    a, b = two["buses"]["can0"], two["buses"]["can1"]
    assert a["wheels"] == [1, 2] and b["wheels"] == [3, 4]
    assert a["worst_pct"] == pytest.approx(54.3, abs=0.1) and b["worst_pct"] == pytest.approx(54.3, abs=0.1)
    assert a["worst_pct"] + b["worst_pct"] == pytest.approx(one["worst_pct"], rel=1e-3)
    assert predicted_for(two, "can1") is b and predicted_for(two, "other") is None
    assert predicted_for(one, "whatever") is one and predicted_for(None, "can0") is None
    stats = {"frames": 9, "windows": 3, "mean_pct": 44.0, "p50_pct": 44.0, "p99_pct": 46.0, "max_pct": 47.0}
    lines = format_load({"bitrate": 1_000_000, "buses": {"can0": stats, "can1": stats}, "predicted": two})
    assert len(lines) == 2 and "(bus 0)" in lines[0] and "(bus 1)" in lines[1] and "54.3 % worst" in lines[1]


@pytest.mark.slow  # a run and an analyze, two processes (~30 s here)
def test_a_two_bus_run_s_log_names_each_bus_with_its_prediction(tmp_path):
    """The log's config names the buses as its frames do (the embedded channels are named before the
    log opens): `analyze` shows each bus's measured load beside that bus's own prediction."""
    import subprocess

    p = _run_cli(["--drives", "odrive", "--buses", "2", "--lockstep", "--duration", "1", "-q",
                  "--log-dir", str(tmp_path / "logs")], tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    log, = (tmp_path / "logs").glob("*.mcap")
    a = subprocess.run([sys.executable, "-m", "mwov_hil", "analyze", str(log)], capture_output=True, text=True,
                       timeout=300, cwd=tmp_path)
    assert a.returncode == 0, a.stderr[-2000:]
    rows = [ln for ln in a.stdout.splitlines() if "(wheels " in ln]
    assert len(rows) == 2 and "(wheels 1,2)" in rows[0] and "(wheels 3,4)" in rows[1], a.stdout
    assert all("54.3" in r for r in rows)  # each bus's own worst case, not the one-bus 108.5 %


def test_the_report_shows_each_bus_beside_its_own_prediction():
    from mwov_hil.analysis.html_report import _bus_load_section
    from mwov_hil.drives import build_config
    from mwov_hil.runtime.run import predicted_load

    pred = predicted_load(build_config("odrive"), 1000.0, 1_000_000, None, ["a0", "a1"], (0, 0, 1, 1))
    st = {"frames": 9, "windows": 3, "mean_pct": 47.0, "p50_pct": 47.0, "p99_pct": 48.0, "max_pct": 48.5,
          "load_pct": [46.0, 47.0, 48.5]}
    rep = {"bus_load": {"bitrate": 1_000_000, "buses": {"a0": st, "a1": st}, "predicted": pred},
           "frames": {"dropped_log_messages": 12}}
    html = "".join(_bus_load_section(["run"], [rep]))
    assert "a0 (wheels 1, 2)" in html and "a1 (wheels 3, 4)" in html
    assert html.count("<td>54.3</td>") + html.count(">54.3<") >= 2 and "108.5" not in html
    assert "dropped 12 records" in html and "<img" in html
