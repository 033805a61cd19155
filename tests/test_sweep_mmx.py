"""`--math exact`'s member-major engine (sim/batch/member_major_exact.py): the one-member exact engine's bits.

Its arithmetic per member is the exact engine's operation for operation (libm's calls member by member, the
vector lanes' IEEE operations without contraction or reassociation), so every metric must be equal, not close:
any difference is a bug in the member-major form (a missed select, a draw out of order, a libm call replaced).

Every test that runs the engine is slow: it is a compile of its own (~45 s of CPU cold) that the fast lane must
not pay (simulate_batch takes it only for a chunk of MIN_RUNS runs or more, which no lane test has). The lane
keeps the cheap check of what the engine takes.
"""

from __future__ import annotations

import dataclasses

import pytest
from test_batch_equivalence import EXACT, _scenarios
from test_sweep_fast import study
from test_sweep_mm import ROBUST, _mixed, _same

from mwov_hil.control.batch import BATCH_CONTROLLERS
from mwov_hil.control.batch.jit import HAVE_NUMBA
from mwov_hil.model.uncertainty import WheelFriction
from mwov_hil.sim import simulate
from mwov_hil.sim.batch import member_major_exact as mmx
from mwov_hil.sim.batch import simulate_batch
from mwov_hil.sim.batch.compiled import pack, run_compiled
from mwov_hil.sim.batch.runner import build_stack

needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="the member-major engine is compiled (numba)")


def _stacks(scs: list, controller: str = "nnasmc-robust") -> list:
    return [build_stack(sc, controller, None) for sc in scs]


def _takes(scs: list, controller: str = "nnasmc-robust") -> bool:
    kernel = BATCH_CONTROLLERS[controller].kernel
    if kernel is None:
        return False
    p, _ = kernel.pack([st.inner for st in _stacks(scs, controller)])
    return mmx.supports(kernel, p, pack(scs, _stacks(scs, controller))["e"])


def test_what_the_member_major_exact_engine_takes():
    """Robust NNASMC's study runs, yes; wheel friction or another controller, no (the one-member exact engine
    runs them). Nothing is compiled here."""
    scs = study(4, 0.05)
    assert _takes(scs)
    fr = dataclasses.replace(scs[1], plant=dataclasses.replace(scs[1].plant, friction=WheelFriction(coulomb_nm=1.0)))
    assert not _takes([scs[0], fr])
    assert not _takes(scs, "nnasmc-ripple")
    assert mmx.MIN_RUNS > 8  # the lane's sweeps (chunks of a few runs) keep the one-member engine's compile only


@pytest.mark.slow
@needs_numba
def test_member_major_exact_gives_the_one_member_exact_engines_bits():
    """Mixed runs: another reference, other lengths, actuation delays, noise on one sensor, a diverging run."""
    scs = _mixed()
    one, _ = run_compiled(scs, _stacks(scs), ROBUST.kernel, True)
    got = mmx.run_member_major_exact(scs, _stacks(scs), ROBUST.kernel, True)
    assert got is not None
    assert any(m["diverged"] for m in one) and len({m["samples"] for m in one}) > 3
    _same(one, got)


@pytest.mark.slow
@needs_numba
def test_member_major_exact_is_sims_scalar_run():
    """simulate_batch's exact path for a sweep-sized chunk is this engine (the one-member engine's bits) and
    `sim`'s scalar loop's trajectory (the batch contract: every maximum and count equal, sums to rounding)."""
    scs = study(mmx.MIN_RUNS, 0.4, seed=11)
    scs[3] = dataclasses.replace(scs[3], sensing=dataclasses.replace(scs[3].sensing, delay_samples=2))
    got = simulate_batch(scs, "nnasmc-robust", backend="compiled", math="exact")
    one, _ = run_compiled(scs, _stacks(scs), ROBUST.kernel, True)
    _same(one, got)
    for j in (0, 3, 17):  # test_batch_equivalence's contract: maxima, counts and flags equal, sums to rounding
        want = simulate(scs[j], "nnasmc-robust").metrics
        assert set(want) == set(got[j])
        for k, w in want.items():
            if k in EXACT or not isinstance(w, float):
                assert got[j][k] == w, f"run {j} {k}: sim {w!r}, member-major {got[j][k]!r}"
            else:
                assert got[j][k] == pytest.approx(w, rel=1e-9, abs=1e-12), f"run {j} {k}"


def _substeps_3():
    return [dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, substeps=3)) for sc in study(9, 1.0, seed=2)]


def _three_blocks():
    return study(mmx.MAX_LANES * 2 + 44, 0.3, seed=4)  # three blocks of 100


@pytest.mark.slow
@needs_numba
@pytest.mark.parametrize("scenarios", [_substeps_3, _three_blocks], ids=["plant-substeps", "blocks-of-max-lanes"])
def test_member_major_exact_gives_the_one_run_engines_bits(scenarios):
    scs = scenarios()
    one, _ = run_compiled(scs, _stacks(scs), ROBUST.kernel, True)
    got = mmx.run_member_major_exact(scs, _stacks(scs), ROBUST.kernel, True)
    assert got is not None
    _same(one, got)


@pytest.mark.slow
@needs_numba
def test_member_major_exact_on_the_batch_contracts_members():
    """test_batch_equivalence's drawn members that this engine takes (plant errors, disturbance, uncertainty
    window, noise, delays, gains, trajectories, durations, a diverging run) against `simulate()` (the batch
    contract) and the one-member engine's bits."""
    scs = [sc for sc in _scenarios("nnasmc-robust") if _takes([sc])]
    assert len(scs) >= 12
    got = mmx.run_member_major_exact(scs, _stacks(scs), ROBUST.kernel, True)
    assert got is not None
    _same(run_compiled(scs, _stacks(scs), ROBUST.kernel, True)[0], got)
    assert any(m["diverged"] for m in got)
    for j, sc in enumerate(scs):
        want = simulate(sc, "nnasmc-robust").metrics
        for k, w in want.items():
            if k in EXACT or not isinstance(w, float):
                assert got[j][k] == w, f"member {j} {k}: sim {w!r}, member-major {got[j][k]!r}"
            else:
                assert got[j][k] == pytest.approx(w, rel=1e-9, abs=1e-12), f"member {j} {k}"
