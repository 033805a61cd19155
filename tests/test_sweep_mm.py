"""`--math fast`'s member-major engine (sim/batch/member_major.py): the one-member fast engine's bits.

Its arithmetic per member is the one-member fast engine's operation for operation, so the metric sums
must be equal, not close: any difference is a bug in the member-major form (a missed select, a draw out
of order). The tolerance against `--math exact` then follows from test_sweep_fast.py (whose slow
1,000-run test runs through this engine: simulate_batch picks it for robust NNASMC).

Every test that runs the engine is slow: it is a compile of its own (~35 s of CPU cold) that the fast
lane must not pay. The lane keeps the cheap checks of what the engine takes.
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import pytest
from test_sweep_fast import study

from mwov_hil.control.batch import BATCH_CONTROLLERS
from mwov_hil.control.batch.jit import HAVE_NUMBA
from mwov_hil.model.uncertainty import WheelFriction
from mwov_hil.scenarios import load_scenario
from mwov_hil.sim.batch import member_major as mm
from mwov_hil.sim.batch import simulate_batch
from mwov_hil.sim.batch.compiled import pack, run_compiled
from mwov_hil.sim.batch.runner import build_stack

needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="the member-major engine is compiled (numba)")
ROBUST = BATCH_CONTROLLERS["nnasmc-robust"]


def _takes(scs: list, controller: str = "nnasmc-robust") -> bool:
    stacks = [build_stack(sc, controller, None) for sc in scs]
    kernel = BATCH_CONTROLLERS[controller].kernel
    if kernel is None or kernel.pack_fast is None:
        return False
    p, _ = kernel.pack_fast([st.inner for st in stacks])
    return mm.supports(kernel, p, pack(scs, stacks)["e"])


def test_what_the_member_major_engine_takes():
    """Robust NNASMC's chunks of the robustness study, yes; wheel friction (its tanh/sin stay in the one-member
    engine) or another controller, no (they run the one-member fast engine). Nothing is compiled here."""
    scs = study(4, 0.05)
    assert _takes(scs)
    fr = dataclasses.replace(scs[1], plant=dataclasses.replace(scs[1].plant, friction=WheelFriction(coulomb_nm=1.0)))
    assert not _takes([scs[0], fr])
    assert not _takes(scs, "nnasmc-ripple")
    assert mm.shared_reference(pack(scs, [build_stack(sc, "nnasmc-robust", None) for sc in scs])["e"])


def _mixed() -> list:
    """Study runs plus what exercises the member-major form's selects and fix-ups: another reference (not
    shared), runs of other lengths (members end at different periods), actuation delays, noise on one sensor
    only, a run that diverges early, a cached Gaussian at the start of the stream."""
    scs = study(40, 3.0, seed=7)
    c1 = load_scenario("case1")
    out = scs[:30]
    out.append(dataclasses.replace(c1, duration_s=2.0, sensing=dataclasses.replace(c1.sensing, speed_noise_rad_s=0.02,
                                                                                   seed=5)))
    for j, sc in enumerate(scs[30:36]):
        out.append(dataclasses.replace(sc, duration_s=1.0 + 0.37 * j, sensing=dataclasses.replace(
            sc.sensing, actuation_delay_samples=j % 4, angle_noise_rad=0.0 if j % 2 else sc.sensing.angle_noise_rad)))
    blow = dataclasses.replace(scs[36].plant, disturbance=dataclasses.replace(scs[36].plant.disturbance,
                                                                              amplitude_nm=5000.0))
    out.append(dataclasses.replace(scs[36], plant=blow))
    out.extend(scs[37:])
    return out


def _same(a: list[dict], b: list[dict]) -> None:
    for j, (x, y) in enumerate(zip(a, b)):
        for k in x:
            same = x[k] == y[k] or (isinstance(x[k], float) and math.isnan(x[k]) and math.isnan(y[k]))
            assert same, f"run {j} {k}: one-member {x[k]!r}, member-major {y[k]!r}"


@pytest.mark.slow
@needs_numba
def test_member_major_gives_the_one_member_fast_engines_bits():
    scs = _mixed()
    stacks = [build_stack(sc, "nnasmc-robust", None) for sc in scs]
    one, _ = run_compiled(scs, stacks, ROBUST.kernel, True, fast=True)
    got = mm.run_member_major(scs, [build_stack(sc, "nnasmc-robust", None) for sc in scs], ROBUST.kernel, True)
    assert got is not None
    assert any(m["diverged"] for m in one) and len({m["samples"] for m in one}) > 3
    _same(one, got)
    # and the batched simulator's fast path is this engine
    _same(got, simulate_batch(scs, "nnasmc-robust", backend="compiled", math="fast"))


@pytest.mark.slow
@needs_numba
def test_member_major_with_plant_substeps():
    scs = [dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, substeps=3)) for sc in study(9, 1.0, seed=2)]
    one, _ = run_compiled(scs, [build_stack(sc, "nnasmc-robust", None) for sc in scs], ROBUST.kernel, True, fast=True)
    got = mm.run_member_major(scs, [build_stack(sc, "nnasmc-robust", None) for sc in scs], ROBUST.kernel, True)
    assert got is not None
    _same(one, got)


def _avx2() -> bool:
    try:
        return " avx2" in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


@pytest.mark.slow
@needs_numba
@pytest.mark.skipif(not _avx2(), reason="the vector loops are AVX2 (ymm) code on a CPU that has it")
def test_member_loops_compile_to_vector_code():
    """The member loops are vector code: numba's assembly of a fresh compile (the cached engine keeps none) has
    packed multiplies, divisions (ftanh, the plant's 1 / (1 + delta)) and roundings (fexp's 2^k) on 256-bit
    (ymm: AVX2) or 512-bit (zmm: where LLVM takes AVX-512 for a loop) registers. Rounding has no 512-bit
    vroundpd: AVX-512's is vrndscalepd."""
    import numba

    scs = study(2, 0.01)
    stacks = [build_stack(sc, "nnasmc-robust", None) for sc in scs]
    p, s0 = ROBUST.kernel.pack_fast([st.inner for st in stacks])
    pk = pack(scs, stacks)
    fn = numba.njit(error_model="numpy")(mm.run_mm)
    with mm.vector_checks():  # as engine() compiles it
        fn(p, s0.copy(), pk["e"], pk["times"], pk["shapes"], pk["mt"], pk["gn"], pk["tables"], pk["dt"], pk["sub"],
           1.0, 1.0, np.zeros((2, 20)), True)
    asm = "\n".join(fn.inspect_asm().values())
    for ops in (("vmulpd",), ("vdivpd",), ("vroundpd", "vrndscalepd")):
        assert any(re.search(rf"\b{op}\s+[^\n]*[yz]mm", asm) for op in ops), ops


@pytest.mark.slow
@needs_numba
def test_member_major_in_blocks_of_at_most_max_lanes():
    scs = study(mm.MAX_LANES * 2 + 44, 0.3, seed=4)  # three blocks of 100
    one, _ = run_compiled(scs, [build_stack(sc, "nnasmc-robust", None) for sc in scs], ROBUST.kernel, True, fast=True)
    got = mm.run_member_major(scs, [build_stack(sc, "nnasmc-robust", None) for sc in scs], ROBUST.kernel, True)
    assert got is not None
    _same(one, got)
