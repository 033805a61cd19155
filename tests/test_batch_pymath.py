"""The batched simulator's exactness rests on these: the elementary functions of the exact paths (libm.py's,
numpy's sqrt) and the kernels' give Python's `math` results bit for bit (or we replicate Python's algorithm)."""

import math

import numpy as np
import pytest

from mwov_hil import libm
from mwov_hil.control.batch import jit
from mwov_hil.control.batch.pymath import py_clamp, py_hypot, py_sgn, py_tanh

RNG = np.random.default_rng(2026)
X = np.concatenate([RNG.uniform(-40, 40, 40_000), RNG.normal(0, 1e-3, 20_000), RNG.uniform(-1.5, 1.5, 20_000),
                    np.array([0.0, -0.0, 1.0, -1.0, 22.0, -22.0, 21.999999999999996, 2.0**-55, -(2.0**-56), 1e-300])])


@pytest.mark.parametrize("fn,py_fn", [(libm.sin, math.sin), (libm.cos, math.cos), (libm.exp, math.exp),
                                      (libm.expm1, math.expm1), (np.sqrt, lambda v: math.sqrt(v))])
def test_elementwise_functions_equal_math(fn, py_fn):
    x = np.abs(X) if fn is np.sqrt else X
    got = fn(x)
    want = np.array([py_fn(v) for v in x])
    bad = np.flatnonzero(got != want)
    assert bad.size == 0, (f"{fn.__name__} differs from math's on this platform for {bad.size} values "
                           f"(e.g. x = {x[bad[0]]!r}); the batched simulator is then not bit-exact")


def test_arctan2_and_log_equal_math():
    y = RNG.uniform(-2, 2, X.size)
    assert np.array_equal(libm.arctan2(y, X), np.array([math.atan2(a, b) for a, b in zip(y, X)]))
    p = np.abs(X) + 1e-9
    assert np.array_equal(libm.log(p), np.array([math.log(v) for v in p]))
    assert libm.log(np.array([0.0]))[0] == -np.inf and np.isnan(libm.log(np.array([-1.0]))[0])


@pytest.mark.parametrize("compiled", [True, False], ids=["libm-loop-compiled", "libm-loop-python"])
def test_libm_loops_equal_math_where_numpy_is_not_used(monkeypatch, compiled):
    """The loops libm.py takes where numpy's own function is not libm's (AVX-512): run here whatever numpy is,
    compiled (numba) and element by element (no numba); in place (`out` the argument) and into a new array."""
    if compiled and not libm.loops():
        pytest.skip("numba is not installed: no compiled loop")
    monkeypatch.setattr(libm, "_NUMPY_IS_LIBM", dict.fromkeys(libm._NUMPY, False))
    if not compiled:
        monkeypatch.setattr(libm, "_LOOPS", {})
    x = X.reshape(-1, 2)[:, ::-1]  # (not contiguous)
    for fn, py_fn in ((libm.exp, math.exp), (libm.expm1, math.expm1), (libm.sin, math.sin), (libm.cos, math.cos)):
        want = np.array([[py_fn(v) for v in row] for row in x])
        assert np.array_equal(fn(x), want), fn.__name__
        buf = np.array(x)
        assert fn(buf, out=buf) is buf and np.array_equal(buf, want), fn.__name__
    y = RNG.uniform(-2, 2, x.shape)
    want = np.array([[math.atan2(a, b) for a, b in zip(r, s)] for r, s in zip(y, x)])
    assert np.array_equal(libm.arctan2(y, x), want)
    p = np.abs(x) + 1e-9
    assert np.array_equal(libm.log(p), np.array([[math.log(v) for v in row] for row in p]))


def test_py_hypot_is_pythons_hypot():
    a = RNG.normal(0, 3, 100_000) * RNG.choice([1.0, 1e-3, 1e-9, 1e6], 100_000)
    b = RNG.normal(0, 3, 100_000)
    a[:4] = [0.0, 0.0, 3.0, -0.0]
    b[:4] = [0.0, 4.0, 0.0, -5.0]
    assert np.array_equal(py_hypot(a, b), np.array([math.hypot(u, v) for u, v in zip(a, b)]))
    # numpy's own hypot is not Python's (why py_hypot exists)
    assert np.count_nonzero(np.hypot(a, b) != py_hypot(a, b)) > 0


def test_py_tanh_is_pythons_tanh():
    assert np.array_equal(py_tanh(X), np.array([math.tanh(v) for v in X]))
    assert math.copysign(1.0, float(py_tanh(np.array([-0.0]))[0])) == -1.0
    assert np.isnan(py_tanh(np.array([np.nan]))[0])


def test_sgn_and_clamp_follow_the_scalar_comparisons():
    s = np.array([-2.0, -0.0, 0.0, 1e-300, 3.0])
    assert py_sgn(s).tolist() == [-1.0, 0.0, 0.0, 1.0, 1.0]
    assert py_clamp(np.array([-5.0, 0.5, 5.0]), -1.0, 1.0).tolist() == [-1.0, 0.5, 1.0]


@pytest.mark.skipif(
    not jit.HAVE_NUMBA, reason="numba is not installed (pip install -e '.[sweep]'): no compiled kernels"
)
def test_kernel_helpers_equal_python():
    a, b = RNG.normal(0, 3, 2000), RNG.normal(0, 1e-2, 2000)
    assert all(jit.py_hypot(float(u), float(v)) == math.hypot(u, v) for u, v in zip(a, b))
    c = RNG.normal(size=2000)
    exact = [jit._fma_exact(float(x), float(y), float(z)) for x, y, z in zip(a, b, c)]
    assert [jit.fma(float(x), float(y), float(z)) for x, y, z in zip(a, b, c)] == exact


def test_product_mode_tells_plain_from_fused_sums():
    x = RNG.normal(size=(4, 6))
    k = RNG.normal(size=(6, 7))
    plain = np.zeros((4, 7))
    for r in range(6):
        plain = plain + x[:, r:r + 1] * k[r]
    assert jit.product_mode(x, k, plain) == 0.0
    fused = np.array([[0.0] * 7 for _ in range(4)])
    for i in range(4):
        for j in range(7):
            acc = 0.0
            for r in range(6):
                acc = jit._fma_exact(x[i, r], k[r, j], acc)
            fused[i, j] = acc
    assert jit.product_mode(x, k, fused) == 1.0
    with pytest.raises(jit.KernelUnavailable):
        jit.product_mode(x, k, fused + 1e-9)


def test_the_rbf_layer_readies_libm_exp_when_it_is_built(monkeypatch):
    """The RBF layer decides libm's exp (and loads or compiles its loop) when it is built, not in its first
    evaluate: that would be the first 1 ms cycle of a HIL run on the Python reference."""
    from mwov_hil.control.rbf import RBFLayer

    monkeypatch.setattr(libm, "_NUMPY_IS_LIBM", {})
    RBFLayer(np.zeros((9, 2)), 0.5, rows=4, bias=True)
    assert "exp" in libm._NUMPY_IS_LIBM
    if not libm._NUMPY_IS_LIBM["exp"] and libm.loops():
        assert libm.loops()["exp"].signatures  # (compiled or loaded already)


def test_deferred_loops_give_maths_bits_without_loading(monkeypatch):
    """Inside defer_loops a function whose loop is not loaded takes math's per element (the same bits): numba is not
    imported by libm and no loop is made there; a loop already loaded is used; after the block the loop loads."""
    monkeypatch.setattr(libm, "_NUMPY_IS_LIBM", dict.fromkeys(libm._NUMPY, False))  # (the loops, whatever numpy is)
    monkeypatch.setattr(libm, "_LOOPS", None)
    x = X[:5000]
    with libm.defer_loops():
        assert np.array_equal(libm.exp(x), np.array([math.exp(v) for v in x]))
        assert np.array_equal(libm.arctan2(x, x[::-1]), np.array([math.atan2(a, b) for a, b in zip(x, x[::-1])]))
    assert libm._LOOPS is None and libm._DEFER == 0
    assert np.array_equal(libm.sin(x), np.array([math.sin(v) for v in x]))  # (outside: the loop made and run)
    if libm.loops():
        assert libm.loops()["sin"].signatures and not libm.loops()["cos"].signatures
        with libm.defer_loops():
            with libm.defer_loops():  # (nested)
                assert np.array_equal(libm.sin(x[::-1]), np.array([math.sin(v) for v in x[::-1]]))
                assert np.array_equal(libm.cos(x), np.array([math.cos(v) for v in x]))
            assert libm._DEFER == 1
        assert not libm.loops()["cos"].signatures  # (math's per element inside: cos's loop never loaded there)


def test_a_sweep_file_check_imports_no_numba():
    """Reading a sweep file builds a controller stack per variant to check it; that must not import numba (its
    import and a libm loop's load were most of a sweep command's start before the figure process forks)."""
    import subprocess
    import sys
    from pathlib import Path

    spec = Path(__file__).resolve().parent.parent / "docs" / "sweeps" / "case2-robustness.toml"
    code = ("import sys; from mwov_hil.sweep import load_spec; s = load_spec(sys.argv[1]); "
            "print(len(s.controllers), sorted(m for m in sys.modules if m.split('.')[0] in ('numba', 'llvmlite')))")
    r = subprocess.run([sys.executable, "-c", code, str(spec)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    n, mods = r.stdout.strip().split(" ", 1)
    assert int(n) >= 1 and mods == "[]", r.stdout
