"""The loop's compiled inner controller (control/compiled.py) gives the Python reference's numbers bit
for bit: two stacks of one scenario, one compiled, stepped side by side on the same measurements of
a real plant, through the soft start, an operator freeze and its resume, and a non-finite measurement
that makes the guard restart the inner controller."""

import dataclasses

import numpy as np
import pytest

from mwov_hil.control import compiled
from mwov_hil.control.compiled import CompiledInner, compile_stack
from mwov_hil.model.plant import Plant
from mwov_hil.scenarios import load_scenario
from mwov_hil.scenarios.build import build_stack
from mwov_hil.scenarios.robot import Limits

pytestmark = pytest.mark.skipif(not compiled.available("nnasmc-robust"), reason="numba is not installed")


#: overrides that make a controller's every state move in the run (nnasmc-eso learns nothing by default)
OVERRIDES = {"nnasmc-eso": {"gamma": 20.0}}


def test_every_controller_sim_compiles_runs_compiled_in_the_loop():
    from mwov_hil.control.batch import BATCH_CONTROLLERS

    with_kernel = {n for n, cls in BATCH_CONTROLLERS.items() if cls.kernel is not None}
    assert with_kernel <= set(compiled.SYNC), sorted(with_kernel - set(compiled.SYNC))


@pytest.mark.parametrize("controller", sorted(compiled.SYNC))
def test_compiled_inner_equals_the_python_reference(controller):
    sc = dataclasses.replace(load_scenario("case2"), duration_s=3.0)
    lim = Limits(soft_start_s=0.2, torque_limit_nm=6.0)  # (a low limit: the anti-windup paths run too)
    over = OVERRIDES.get(controller)
    ref, fast = build_stack(sc, controller, over, limits=lim), build_stack(sc, controller, over, limits=lim)
    assert compile_stack(fast) and isinstance(fast.inner, CompiledInner)
    assert not compile_stack(fast)  # (once)
    plant = Plant(sc.plant, sc.start_pose)
    frozen_at, resumed_at, bad_at = 1000, 1300, 2900  # (a NaN speed poisons q_d: every later cycle faults)
    active = 0
    for k in range(sc.steps):
        if k == frozen_at:
            ref.frozen = fast.frozen = True
        if k == resumed_at:
            ref.frozen = fast.frozen = False
            ref.restart_soft_start()
            fast.restart_soft_start()
        q, w = plant.q, plant.qdot
        if k == bad_at:
            w = [float("nan"), *w[1:]]
        t = k * sc.dt
        u_ref, u_fast = ref.step(t, q, w), fast.step(t, q, w)
        a, b = ref.inner, fast.inner
        assert u_fast == u_ref, k
        assert (b.s, b.f_hat, b.w_norm, b.nn_active) == (a.s, a.f_hat, a.w_norm, a.nn_active), k
        active += a.nn_active
        plant.step(u_ref, sc.dt)
    assert ref.faults == fast.faults == 100  # the NaN went through the guard's restart on both, every cycle
    assert ref.guard.saturated == fast.guard.saturated > 0  # the torque limit was reached (and ramping)
    np.testing.assert_array_equal(fast.pose, ref.pose)
    np.testing.assert_array_equal(fast.q_d, ref.q_d)  # (NaN since the bad sample, on both)
    if ref.inner.has_nn:
        # the network was really exercised (the paper's nnasmc: 43 cycles of 3000, docs/paper-notes.md)
        assert active > 20
