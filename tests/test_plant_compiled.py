"""The emulator's compiled plant step (model/plant_compiled.py) gives Plant.step's state bit for bit,
on the built-in scenarios' plants (uncertainty windows, disturbance, Coriolis term) under a torque
that saturates, with a non-finite command among them."""

import math

import pytest

from mwov_hil.model import plant_compiled
from mwov_hil.model.plant import Plant
from mwov_hil.model.plant_compiled import CompiledPlant, make_plant
from mwov_hil.scenarios import load_scenario

pytestmark = pytest.mark.skipif(not plant_compiled.HAVE_COMPILED, reason="numba is not installed")


@pytest.mark.parametrize("case", ["case1", "case2"])
def test_compiled_plant_equals_plant(case):
    sc = load_scenario(case)
    ref, fast = Plant(sc.plant, sc.start_pose), make_plant(sc.plant, sc.start_pose)
    assert isinstance(fast, CompiledPlant) and fast._fric is None
    steps = 20000  # 20 s: through case 2's Gaussian window at 16 s
    for k in range(steps):
        t = k * sc.dt
        u = [40.0 * math.sin(3.0 * t + i) for i in range(4)]  # beyond the drivers' limit at the peaks
        if k == 777:
            u[2] = float("nan")
        ref.step(u, sc.dt)
        fast.step(u, sc.dt)
        assert fast.state == ref.state and fast.t == ref.t and fast.applied == ref.applied, k
    assert max(abs(v) for v in ref.qdot) > 1.0  # it really moved


def test_compiled_environment_equals_the_python_one_for_any_disturbance(monkeypatch):
    """The environment computed in compiled code outside the uncertainty window (and all the time without one):
    a disturbance with a phase, an offset step and integer parameters, friction, no uncertainty and case 1's."""
    import dataclasses

    from mwov_hil.model.uncertainty import Disturbance, Uncertainty

    sc = load_scenario("case1")
    calls = []
    real = plant_compiled.env_stages
    monkeypatch.setattr(plant_compiled, "env_stages", lambda *a: (calls.append(1), real(*a))[1])
    for dist, unc in ((Disturbance(3.5, 2.3, 0.7, -1.25, 0.5), Uncertainty("none")),
                      (Disturbance(20, 1, 0, 2, 0), Uncertainty("case1", start_s=0.3, end_s=0.6, additive_nm=1.5)),
                      (Disturbance(0.0, 1.0, 0.0, 0.75, 0.25), Uncertainty("case2", start_s=0.2, end_s=0.4))):
        cfg = dataclasses.replace(sc.plant, disturbance=dist, uncertainty=unc, substeps=3)
        ref, fast = Plant(cfg, sc.start_pose), make_plant(cfg, sc.start_pose)
        for k in range(1000):
            u = [12.0 * math.sin(5.0 * k * sc.dt + i) for i in range(4)]
            ref.step(u, sc.dt)
            fast.step(u, sc.dt)
            assert fast.state == ref.state and fast.t == ref.t, (dist, unc, k)
    assert 2000 < len(calls) < 3000  # (compiled outside the two windows, Python inside them)
