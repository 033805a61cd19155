"""`simulate(backend="compiled")` (and `mwov-hil sim`'s default auto) returns the scalar loop's
SimResult bit for bit: every logged column of every step, the metrics, faults and divergence."""

import dataclasses

import numpy as np
import pytest

from mwov_hil.control import CONTROLLERS
from mwov_hil.control.batch import BATCH_CONTROLLERS
from mwov_hil.control.batch.jit import HAVE_NUMBA, KernelUnavailable
from mwov_hil.scenarios import load_scenario
from mwov_hil.sim import simulate

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed (pip install -e '.[sweep]')")


#: the engine the fast lane compiles: the shipped default's (`run`, `sim` and the sweeps default to it; the
#: lane's sweep and study tests run it); every other controller's (each 20-45 s of CPU to compile cold: the
#: plant, sensors and metrics are inlined in every engine) is checked in the slow tier
LANE_CONTROLLERS = ("nnasmc-robust",)


def _tiered(controllers) -> list:
    return [c if c in LANE_CONTROLLERS else pytest.param(c, marks=pytest.mark.slow) for c in controllers]


@pytest.mark.parametrize("controller", _tiered(CONTROLLERS))
def test_compiled_single_run_is_the_scalar_run(controller):
    if BATCH_CONTROLLERS.get(controller) is None or BATCH_CONTROLLERS[controller].kernel is None:
        pytest.skip(f"{controller!r} has no compiled kernel: `sim` runs it on the scalar loop")
    sc = load_scenario("case2")
    sc = dataclasses.replace(sc, duration_s=3.0, plant=dataclasses.replace(sc.plant, uncertainty=dataclasses.replace(
        sc.plant.uncertainty, start_s=1.0, end_s=2.5)), sensing=dataclasses.replace(
        sc.sensing, speed_noise_rad_s=0.02, angle_noise_rad=2e-4, delay_samples=1, seed=77))
    a = simulate(sc, controller)
    b = simulate(sc, controller, backend="compiled")
    np.testing.assert_array_equal(a.data, b.data)
    assert a.metrics == b.metrics and a.faults == b.faults and a.diverged == b.diverged


@pytest.mark.parametrize("controller", _tiered(["nnasmc-robust", "smc"]))
def test_compiled_single_run_of_a_diverging_run(controller):
    sc = dataclasses.replace(load_scenario("case1"), duration_s=3.0, trajectory_params={"speed_m_s": 30.0})
    a, b = simulate(sc, controller), simulate(sc, controller, backend="compiled")
    assert a.diverged and b.diverged and len(a.data) < sc.steps
    np.testing.assert_array_equal(a.data, b.data)
    assert a.metrics == b.metrics


def test_joint_layout_has_no_kernel_auto_falls_back():
    sc = dataclasses.replace(load_scenario("case2"), duration_s=0.2)
    with pytest.raises(KernelUnavailable):
        simulate(sc, "nnasmc", overrides={"layout": "joint"}, backend="compiled")
    a = simulate(sc, "nnasmc", overrides={"layout": "joint"}, backend="auto")
    assert a.metrics == simulate(sc, "nnasmc", overrides={"layout": "joint"}).metrics
