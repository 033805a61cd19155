"""`--math fast`: every metric within FAST_RTOL (1e-6) relative of `--math exact`, and its pieces.

The fast engine is a different arithmetic (rotation recurrences, factorised Gaussians, a polynomial
exp): these tests hold it to the stated tolerance against the exact engine (itself bit for bit with
`sim`, tests/test_batch_equivalence.py), and check that it really is the fast engine that ran.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mwov_hil.control.batch import BATCH_CONTROLLERS
from mwov_hil.control.batch.fastmath import ROT_MAX, fexp_into, ftanh_into, rot, rot_at, sincos_turn, wrap
from mwov_hil.control.batch.jit import HAVE_NUMBA
from mwov_hil.scenarios import load_scenario
from mwov_hil.sim.batch.runner import build_stack
from mwov_hil.sim.batch.compiled import run_compiled
from mwov_hil.sim.batch import FAST_RTOL, math_for, simulate_batch
from mwov_hil.sweep.worker import METRIC_KEYS

needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="the fast engine is compiled (numba)")


def study(n: int, duration: float, seed: int = 1) -> list:
    """n case-2 runs under the robustness study's uncertainty (plant errors, disturbance, noise, delay)."""
    base = dataclasses.replace(load_scenario("case2"), duration_s=duration)
    rng = np.random.default_rng(seed)
    out = []
    for j in range(n):
        p = dataclasses.replace(
            base.plant,
            mass_scale=float(rng.uniform(0.7, 1.3)),
            inertia_scale=float(rng.uniform(0.7, 1.3)),
            friction_scale=float(rng.uniform(0.5, 3)),
            disturbance=dataclasses.replace(
                base.plant.disturbance,
                amplitude_nm=float(rng.uniform(5, 30)),
                frequency_rad_s=float(rng.uniform(0.5, 5)),
                phase_rad=float(rng.uniform(0, 2 * math.pi)),
            ),
        )
        s = dataclasses.replace(
            base.sensing,
            angle_noise_rad=float(rng.uniform(0, 5e-4)),
            speed_noise_rad_s=float(rng.uniform(0, 0.05)),
            delay_samples=int(rng.integers(0, 4)),
            seed=j,
        )
        out.append(dataclasses.replace(base, plant=p, sensing=s))
    return out


def largest_difference(exact: list[dict], fast: list[dict]) -> tuple[float, str]:
    """The largest relative difference of any metric over the runs (discrete metrics must agree)."""
    worst, where = 0.0, ""
    for j, (e, f) in enumerate(zip(exact, fast)):
        for k in METRIC_KEYS:
            a, b = e[k], f[k]
            if isinstance(a, float) and isinstance(b, float):
                d = 0.0 if a == b else abs(b - a) / abs(a) if a != 0.0 else math.inf
                if d > worst:
                    worst, where = d, f"run {j} {k}: exact {a!r}, fast {b!r}"
            else:
                assert a == b, f"run {j} {k}: exact {a!r}, fast {b!r}"
    return worst, where


# The fast engines are checked in the slow tier: each is a compile of its own (robust NNASMC's, the largest
# kernel, 30-45 s of CPU cold) that no other test needs. The fast lane keeps the fast arithmetic's pieces
# (fexp, ftanh, the rotation recurrence and the angle wrap against libm, below) and the option's refusals.
@pytest.mark.slow
@needs_numba
@pytest.mark.parametrize("controller", ["nnasmc-robust", "pid"])
def test_fast_metrics_within_the_stated_tolerance(controller):
    scs = study(8, 3.0)
    exact = simulate_batch(scs, controller, backend="compiled", math="exact")
    fast = simulate_batch(scs, controller, backend="compiled", math="fast")
    worst, where = largest_difference(exact, fast)
    assert worst <= FAST_RTOL, where
    # and it is the other arithmetic that ran, not the exact engine again
    assert any(e[k] != f[k] for e, f in zip(exact, fast) for k in METRIC_KEYS), (
        "fast gave exact's bits: not the fast engine"
    )


def _bench_run_950():
    """Run 950 of bench/bench_sweep_math.py's 1,000 runs of 30 s (its sampled values, as the sweep drew them)."""
    base = dataclasses.replace(load_scenario("case2"), duration_s=30.0)
    p = dataclasses.replace(
        base.plant, mass_scale=0.756483319787554, inertia_scale=0.7171670348169047,
        friction_scale=1.0786830827252187,
        disturbance=dataclasses.replace(base.plant.disturbance, amplitude_nm=27.506520715943953,
                                        frequency_rad_s=0.5932314113740195, phase_rad=1.588167230224377),
    )
    s = dataclasses.replace(base.sensing, angle_noise_rad=0.0003363311465881092,
                            speed_noise_rad_s=0.029551738805816432, delay_samples=3, seed=211272552)
    return dataclasses.replace(base, plant=p, sensing=s)


@pytest.mark.slow
@needs_numba
@pytest.mark.parametrize("which", ["study-438", "bench-950"])
def test_fast_feedback_stays_at_rounding_level_where_a_run_once_drifted(which):
    """What fast feeds back stays within rounding of exact over the whole run, so no quantiser (the
    wire's torque LSB, the encoders' LSBs) rounds the other way: the sensor readings are exact's bits
    and the commanded torques within 1e-12 Nm (their half-LSB points are 0.0039 Nm apart).

    Two runs once drifted. Run 438 of the study (seed 7, 3 s): when the stack's reference, odometry
    and Rot(-phi) took rotation recurrences, fast's torques were 1.4e-10 Nm off at step 2914 (the wheel
    reference and the NN's weights integrate the difference), where exact's torque lies 1.1e-10 Nm
    from a half-LSB: it rounded the other way and rmse_phi_rad came out 8.1e-5 relative off. Run 950 of
    the bench's 1,000 runs of 30 s: with the disturbance's phase by recurrence, the plant integrated
    its ulps into the wheel states, a speed reading rounded the other way at step 15193 and
    max_phi_rad came out 20 % off."""
    sc = study(1000, 3.0, seed=7)[438] if which == "study-438" else _bench_run_950()
    kernel = BATCH_CONTROLLERS["nnasmc-robust"].kernel
    traces = [run_compiled([sc], [build_stack(sc, "nnasmc-robust", None)], kernel, True, trace_steps=sc.steps,
                           fast=fast) for fast in (False, True)]
    (exact, te), (fast, tf) = traces
    assert np.array_equal(te[:, 10:18], tf[:, 10:18])  # q', w' as measured (after noise, LSB, delay)
    du = np.abs(te[:, 26:30] - tf[:, 26:30])  # the commanded torques u1..u4 of every step
    assert 0.0 < du.max() <= 1e-12, du.max()  # not the same bits, and no drift
    worst, where = largest_difference(exact, fast)
    assert worst <= FAST_RTOL, where


@pytest.mark.slow
@needs_numba
def test_fast_within_tolerance_over_a_thousand_runs():
    """The stated tolerance over 1,000 study runs of 3 s, robust NNASMC (docs/sweeps.md)."""
    scs = study(1000, 3.0, seed=7)
    exact = simulate_batch(scs, "nnasmc-robust", backend="compiled", math="exact")
    fast = simulate_batch(scs, "nnasmc-robust", backend="compiled", math="fast")
    worst, where = largest_difference(exact, fast)
    print(f"largest relative metric difference fast vs exact over 1000 runs: {worst:.3g} ({where})")
    assert worst <= FAST_RTOL, where


@pytest.mark.slow
@needs_numba
@pytest.mark.parametrize("controller", sorted(c for c, cls in BATCH_CONTROLLERS.items()
                                              if cls.kernel is not None))
def test_fast_within_tolerance_for_every_compiled_controller(controller):
    scs = study(6, 5.0, seed=3)
    exact = simulate_batch(scs, controller, backend="compiled", math="exact")
    fast = simulate_batch(scs, controller, backend="compiled", math="fast")
    worst, where = largest_difference(exact, fast)
    assert worst <= FAST_RTOL, where


def test_fast_needs_the_compiled_backend():
    assert math_for("nnasmc-robust", "numpy", "fast") == "exact"
    assert math_for("nnasmc-robust", "auto", "exact") == "exact"
    if HAVE_NUMBA:
        assert math_for("nnasmc-robust", "auto", "fast") == "fast"
        assert math_for("nnasmc-ripple", "compiled", "fast") == "fast"
    with pytest.raises(ValueError, match="unknown math"):
        simulate_batch(study(1, 0.01), "pid", math="rough")


def test_fexp_within_two_ulp_of_libm_and_its_ends():
    x = np.concatenate(
        [
            np.linspace(-745.0, 709.7, 200_001),
            [-1e300, -750.0, 0.0, -0.0, 1e-300, 710.0, 1e300, np.inf, -np.inf, np.nan],
        ]
    )
    out = np.empty_like(x)
    fexp_into(x, x.size, out)
    ref = np.array([math.exp(v) if v < 709.78 else math.inf for v in x])
    finite = np.isfinite(ref) & (ref > 0) & ~np.isnan(x)
    ulp = np.abs(out[finite] - ref[finite]) / np.spacing(ref[finite])
    assert ulp.max() <= 2.0, ulp.max()
    assert np.array_equal(out[~finite & ~np.isnan(x)], ref[~finite & ~np.isnan(x)])
    assert np.isnan(out[-1])


def test_ftanh_absolute_error():
    x = np.concatenate([np.linspace(-30, 30, 60_001), [1e-12, -1e-12, 0.0, 400.0, -400.0]])
    out, e = np.empty_like(x), np.empty_like(x)
    ftanh_into(x, x.size, out, e)
    assert np.max(np.abs(out - np.tanh(x))) <= 4.5e-16


def test_rotation_recurrence_and_angle_wrap():
    rng = np.random.default_rng(2)
    for a, d in zip(rng.uniform(-10, 10, 2000), rng.uniform(-ROT_MAX, ROT_MAX, 2000)):
        c, s = rot(math.cos(a), math.sin(a), d)
        assert abs(c - math.cos(a + d)) <= 2.5e-15 and abs(s - math.sin(a + d)) <= 2.5e-15  # a + d itself rounds
        c, s = rot_at(a, math.cos(a), math.sin(a), 10 * d)  # beyond ROT_MAX: libm
        assert abs(c - math.cos(a + 10 * d)) <= 2.5e-15
        assert abs(wrap(a) - math.atan2(math.sin(a), math.cos(a))) <= 4.5e-15
    assert wrap(0.25) == 0.25  # inside (-pi, pi) the angle is its own wrap
    for u in np.concatenate([rng.uniform(0, 1, 4000), [0.0, 0.125, 0.25, 0.375, 0.5, 0.75, 0.875, 1 - 2**-53]]):
        c, s = sincos_turn(float(u))
        assert abs(c - math.cos(u * 2 * math.pi)) <= 1e-15 and abs(s - math.sin(u * 2 * math.pi)) <= 1e-15, u


def _small_sweep(tmp_path) -> list[str]:
    spec = tmp_path / "s.toml"
    spec.write_text(
        '[sweep]\nname = "f"\nbase = "case2"\nsamples = 4\nsampler = "random"\nseed = 2\nchunk = 2\nworst = 0\n'
        '[scenario]\nduration_s = 0.5\n[params]\n"disturbance.amplitude_nm" = { uniform = [5.0, 30.0] }\n'
        '"sensing.speed_noise_rad_s" = { uniform = [0.0, 0.05] }\n[controllers.nnasmc-robust]\n'
    )
    return ["sweep", str(spec), "--no-plots", "-j", "1"]


@pytest.mark.slow
@needs_numba
def test_sweep_command_math_fast(tmp_path, capsys):
    """The command's --math, through its entry point in this process (the fast kernels it needs are compiled
    once per process: an interpreter of its own compiled them again, ~40 s of CPU on a cold machine; the sweep
    command end to end in its own process: tests/test_sweep.py's interrupted sweep)."""
    from mwov_hil.cli.main import main

    cmd = _small_sweep(tmp_path)
    assert main([*cmd, "-o", str(tmp_path / "fast"), "--math", "fast"]) == 0
    assert "math fast 4" in capsys.readouterr().out
    with pytest.raises(SystemExit) as bad:  # argparse's refusal: usage and the error, exit 2
        main([*cmd, "-o", str(tmp_path / "bad"), "--math", "rough"])
    assert bad.value.code == 2 and "--math" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_sweep_command_refuses_an_unknown_math(tmp_path, capsys):
    """The fast lane's check of the option (nothing runs, nothing is compiled): argparse's usage and the
    error, exit 2, and no output directory."""
    from mwov_hil.cli.main import main

    with pytest.raises(SystemExit) as bad:
        main([*_small_sweep(tmp_path), "-o", str(tmp_path / "bad"), "--math", "rough"])
    assert bad.value.code == 2 and "--math" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_run_sweep_refuses_an_unknown_math(tmp_path):
    from mwov_hil.sweep import SweepError, run_sweep, spec_from_mapping

    spec = spec_from_mapping({"sweep": {"name": "m", "base": "case2", "samples": 1}, "controllers": {"pid": {}}},
                             source="m.toml", base_dir=tmp_path, text="")
    with pytest.raises(SweepError, match="unknown math"):
        run_sweep(spec, tmp_path / "out", math="rough")
