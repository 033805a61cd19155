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


def _stack_state(st):
    """What the recorder and the node read of a stack after its step."""
    return (st.pose, st.ref, st.q_d, st.qd_dot, st.qd_ddot, st.u, st.outer.error, st.outer.integ, st.faults,
            st.guard.saturated, st.guard.nonfinite, st.guard.limit, st.odom.x, st.odom.y, st.odom.phi)


def _side_by_side(controller, sync=None, whole=True):
    """Two stacks of one scenario, one compiled (whole: the whole step, else its inner controller; with
    `sync` instead of the controller's own, if given), stepped on the same measurements of a real plant
    through the soft start at a low torque limit, an operator freeze and its resume, a reset, and a NaN
    speed. Returns (ref, fast, the first cycle where anything differs or None, cycles with the network active)."""
    sc = dataclasses.replace(load_scenario("case2"), duration_s=3.0)
    lim = Limits(soft_start_s=0.2, torque_limit_nm=6.0)  # (a low limit: the anti-windup paths run too)
    over = OVERRIDES.get(controller)
    ref, fast = build_stack(sc, controller, over, limits=lim), build_stack(sc, controller, over, limits=lim)
    if sync is None:
        assert compile_stack(fast, whole) and isinstance(fast.inner, CompiledInner)
        assert (fast.compiled is not None) == whole
        assert not compile_stack(fast, whole)  # (once)
    else:  # (what compile_stack does, with this sync)
        from mwov_hil.control.compiled_stack import CompiledStack

        kernel = compiled._kernel_for(controller)
        c = CompiledInner(fast.inner, kernel, sync, eager=not whole)
        c.torque_limit_nm = fast.inner.torque_limit_nm
        fast.inner = c
        if whole:
            fast.compiled = CompiledStack(fast, c, compiled._cycle_fn(kernel.step, stack=True)[0])
    plant = Plant(sc.plant, sc.start_pose)
    frozen_at, resumed_at, bad_at = 1000, 1300, 2900  # (a NaN speed poisons q_d: every later cycle faults)
    reset_at = 2000  # (the operator's reset: odometry from the start pose, a fresh reference and controller)
    active = 0
    for k in range(sc.steps):
        if k == reset_at:
            ref.reset()
            fast.reset()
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
        if u_fast != u_ref or (b.s, b.f_hat, b.w_norm, b.nn_active) != (a.s, a.f_hat, a.w_norm, a.nn_active):
            return ref, fast, k, active
        if fast.compiled is not None:
            fast.compiled.pull()  # (the odometry's and outer PID's state live in the buffer)
        if repr(_stack_state(fast)) != repr(_stack_state(ref)):  # (repr: NaN == NaN)
            return ref, fast, k, active
        active += a.nn_active
        plant.step(u_ref, sc.dt)
    return ref, fast, None, active


#: the one loop kernel the fast lane compiles: the shipped default's whole step (every HIL test's loop runs it).
#: Every other pair (each kernel 10-30 s of CPU to compile cold) runs in the slow tier.
LANE = {("nnasmc-robust", True)}


def _tiered(pairs) -> list:
    return [pytest.param(c, w, id=f"{c}-{'stack' if w else 'inner'}",
                         marks=() if (c, w) in LANE else pytest.mark.slow) for c, w in pairs]


@pytest.mark.parametrize("controller, whole", _tiered((c, w) for c in sorted(compiled.SYNC) for w in (True, False)))
def test_compiled_control_equals_the_python_reference(controller, whole):
    ref, fast, differs_at, active = _side_by_side(controller, whole=whole)
    assert differs_at is None
    assert ref.faults == fast.faults == 100  # the NaN went through the guard's restart on both, every cycle
    assert ref.guard.saturated == fast.guard.saturated > 0  # the torque limit was reached (and ramping)
    np.testing.assert_array_equal(fast.pose, ref.pose)
    np.testing.assert_array_equal(fast.q_d, ref.q_d)  # (NaN since the bad sample, on both)
    if ref.inner.has_nn:
        # the network was really exercised (the paper's nnasmc: 43 cycles of 3000, docs/paper-notes.md)
        assert active > 20


def _drop_wq_to(st, m):
    compiled._ripple_to(st, m)
    m.wq = [[0.0] * m.n_knots for _ in range(4)]


def _stale_u_prev_from(m, st):
    u_prev = st[16:20].copy()
    compiled._dob_from(m, st)
    st[16:20] = u_prev


def _drop_w_to(st, m):
    compiled._robust_to(st, m)
    m.w[:] = 0.0


_SLOW = pytest.mark.slow  # (their inner kernels are compiled in the slow tier only)


@pytest.mark.parametrize("controller, sync, whole", [
    ("nnasmc-robust", compiled.Sync(_drop_w_to, compiled._robust_from), True),  # the weights lost on a freeze
    pytest.param("nnasmc-ripple", compiled.Sync(_drop_wq_to, compiled._ripple_from, 5), False, marks=_SLOW),  # same
    pytest.param("nnasmc-ripple", compiled.Sync(compiled._ripple_to, compiled._ripple_from, None), False,
                 marks=_SLOW),  # the limit never updated
    pytest.param("dob", compiled.Sync(compiled._dob_to, _stale_u_prev_from, 3), False,  # the applied torque not
                 marks=_SLOW),  # taken back
    pytest.param("smc-eso", compiled.Sync(compiled._eso_to, compiled._eso_from, 4), False,  # the limit in the
                 marks=_SLOW),  # wrong slot
], ids=["robust-weights-stack", "ripple-weights", "ripple-limit", "dob-resume", "smc-eso-limit-slot"])
def test_a_wrong_state_sync_is_caught(controller, sync, whole):
    """The side-by-side run above finds a sync that loses or misplaces a state (so it can fail)."""
    _, _, differs_at, _ = _side_by_side(controller, sync, whole)
    assert differs_at is not None


@pytest.mark.parametrize("controller", ["nnasmc-robust", pytest.param("nnasmc-ripple", marks=_SLOW)])
@pytest.mark.parametrize("part", ["odometry", "outer-integrator"])
def test_a_wrong_stack_sync_is_caught(monkeypatch, part, controller):
    """The same for the compiled stack's own state, copied out for a frozen step and back in after it."""
    from mwov_hil.control.compiled_stack import CompiledStack

    pull = CompiledStack.pull

    def wrong_pull(self):
        odom, outer = self.stack.odom, self.stack.outer
        kept = (odom.x, odom.y, odom.phi, odom._q_prev), list(outer.integ)
        pull(self)
        if part == "odometry":
            odom.x, odom.y, odom.phi, odom._q_prev = kept[0]
        else:
            outer.integ = kept[1]

    monkeypatch.setattr(CompiledStack, "pull", wrong_pull)
    _, _, differs_at, _ = _side_by_side(controller)
    assert differs_at is not None
