"""Lockstep HIL over real CAN frames reproduces the offline simulation (issues 4 and 9, equivalence).

Tolerance, and why: the simulation's controller sees what the native wire carries (model/sensing.py:
angles in steps of 1e-4 rad, speeds of 0.002 rad/s, torques of 1/128 N m, rounded as the codec
rounds), so a lockstep run on the native drive gives the same numbers bit for bit: the estimate and
every torque are equal. The ground-truth frames carry the pose in steps of 0.5 mm, so the recorded
truth is within half a step (0.25 mm) of the simulated pose.
"""

import dataclasses
import math
import threading
import uuid

import can
import numpy as np
import pytest

from mwov_hil.records import CYCLE_INDEX as CI
from mwov_hil.runtime.compose import make_node
from mwov_hil.runtime.node import NodeConfig
from mwov_hil.scenarios import load_scenario
from mwov_hil.sim import simulate
from plant_emulator import EmulatorConfig, PlantEmulator

TRUTH_TOL_M = 0.25e-3 + 1e-12  # half the GroundTruthPose LSB (0.5 mm)


def lockstep_virtual(sc, controller):
    ch = f"ls-{uuid.uuid4().hex}"
    eb, cb = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    emu = PlantEmulator(eb, sc, EmulatorConfig(lockstep=True))
    th = threading.Thread(target=emu.run, daemon=True)
    th.start()
    node = make_node(cb, sc, controller, node=NodeConfig(lockstep=True), keep_cycles_s=math.inf)
    try:
        node.startup()
        res = node.run()
    finally:
        node.shutdown()
        emu.stop()
        th.join(3)
        eb.shutdown()
        cb.shutdown()
    return res


def compare(res, sim):
    n = len(res.cycles)
    assert n == len(sim.data)
    est_h = res.cycles[:, CI["est_x"]:CI["est_x"] + 3]
    est_s = sim.block("est", 3)
    u_h = res.cycles[:, CI["u1"]:CI["u1"] + 4]
    u_s = sim.block("u", 4)
    # truth frames: t_s on the controller's clock, pose quantised to 0.5 mm
    tr = res.truth
    k = np.rint(tr[:, 0] / sim.scenario.dt).astype(int)
    true_s = sim.block("true", 3)[k]
    return (np.abs(est_h - est_s).max(), np.abs(u_h - u_s).max(), np.abs(tr[:, 1:3] - true_s[:, 0:2]).max(), len(tr))


# 3 s in the fast lane (a codec or rounding difference shows on the first cycles: the comparison is bit for bit
# from the start); the 10 s run, the trajectory's whole first leg, in the slow tier
@pytest.mark.parametrize("duration_s", [pytest.param(3.0, id="3s"),
                                        pytest.param(10.0, id="10s", marks=pytest.mark.slow)])
@pytest.mark.parametrize("controller", ["nnasmc-robust", "smc"])
def test_lockstep_virtual_matches_simulation(controller, duration_s):
    sc = dataclasses.replace(load_scenario("case2"), duration_s=duration_s)
    res = lockstep_virtual(sc, controller)
    sim = simulate(sc, controller)
    d_est, d_u, d_truth, n_truth = compare(res, sim)
    print(f"{controller}: max |est diff| {d_est:.2e} m, max |u diff| {d_u:.4f} N m, max |truth diff| {d_truth:.2e} m")
    assert d_est == 0.0 and d_u == 0.0  # bit for bit
    assert d_truth <= TRUTH_TOL_M
    assert n_truth == round(100 * duration_s) - 1  # ground truth at 100 Hz (the last one comes with the last step)
    assert res.counters["frames_rejected"] == 0 and res.counters["hold_cycles"] == 0


def test_lockstep_is_deterministic():
    sc = dataclasses.replace(load_scenario("case1"), duration_s=3.0)
    a = lockstep_virtual(sc, "nnasmc-robust")
    b = lockstep_virtual(sc, "nnasmc-robust")
    cols = [i for name, i in CI.items() if name not in ("lateness_us", "compute_us")]
    np.testing.assert_array_equal(a.cycles[:, cols], b.cycles[:, cols])
    np.testing.assert_array_equal(a.truth[:, 1:], b.truth[:, 1:])


def test_lockstep_in_separate_processes_matches_simulation():
    """The emulator as its own process on a loopback channel (the bus `run` uses), this test as the host."""
    from hil_helpers import new_channel, start_emulator

    from mwov_hil.bus.factory import BusSpec, open_bus

    sc = dataclasses.replace(load_scenario("case2"), duration_s=4.0)
    chan = new_channel("lockstep")
    bus = open_bus(BusSpec("loopback", chan))
    try:
        emu = start_emulator(chan, "--lockstep", scenario="case2")
        try:
            node = make_node(bus, sc, "nnasmc-robust", node=NodeConfig(lockstep=True), keep_cycles_s=math.inf)
            try:
                node.startup()
                res = node.run()
            finally:
                node.shutdown()
        finally:
            emu.stop()
    finally:
        bus.shutdown()
    d_est, d_u, d_truth, _ = compare(res, simulate(sc, "nnasmc-robust"))
    print(f"loopback: max |est diff| {d_est:.2e} m, max |u diff| {d_u:.4f} N m, max |truth diff| {d_truth:.2e} m")
    assert d_est == 0.0 and d_u == 0.0 and d_truth <= TRUTH_TOL_M
