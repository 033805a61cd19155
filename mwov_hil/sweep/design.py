"""From a SweepSpec to runs: the sample matrix, the scenario of each run, the chunks.

Everything here is a pure function of the spec, so every process (local pool, Dask worker, a
resumed sweep) derives the same run from the same (variant, point) pair, whatever the chunking.

- A *point* is one draw of the scenario distributions, times each combination of scenario grids:
  point p = grid combination p // samples, draw p % samples. Every variant sees the same points
  (paired comparison).
- A *variant* is a controller with one combination of its gain grids. Gain distributions are
  drawn per (variant, point) from a stream of their own.
- Run id = variant * points + point.
- Each point has its own sensor-noise seed (sensing.seed), the same for every variant.
"""

from __future__ import annotations

import itertools
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from mwov_hil.scenarios.scenario import (
    BUILTIN,
    Scenario,
    ScenarioError,
    load_scenario,
    scenario_from_mapping,
)
from mwov_hil.sweep.spec import Dist, SweepError, SweepSpec, deep_merge, set_dotted


def unit_samples(n: int, d: int, sampler: str, seed: int, stream: int) -> np.ndarray:
    """(n, d) points in [0, 1): random, Latin hypercube or scrambled Sobol (scipy.stats.qmc)."""
    ss = np.random.SeedSequence([seed, stream])
    if d == 0:
        return np.zeros((n, 0))
    if sampler == "random":
        return np.random.default_rng(ss).random((n, d))
    try:
        from scipy.stats import qmc
    except ImportError:
        raise SweepError(f"sampler {sampler!r} needs scipy (pip install scipy, or use sampler = \"random\")") from None
    rng = np.random.default_rng(ss)
    cls = qmc.LatinHypercube if sampler == "lhs" else qmc.Sobol
    kw: dict[str, Any] = {} if sampler == "lhs" else {"scramble": True}
    try:
        eng = cls(d, rng=rng, **kw)  # scipy >= 1.15
    except TypeError:
        eng = cls(d, seed=rng, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Sobol warns when n is not a power of two
        return np.asarray(eng.random(n))


@dataclass(frozen=True)
class Run:
    run_id: int
    variant: int
    point: int
    label: str  # "nnasmc-robust[gamma=300]"
    controller: str
    params: dict[str, Any]  # sampled and grid scenario values, by dotted key
    gains: dict[str, Any]  # gain grid and sampled values
    seed: int


class Design:
    """The runs of a sweep. Cheap to build; `run(v, p)` is O(1) after the first call."""

    def __init__(self, spec: SweepSpec) -> None:
        self.spec = spec
        self.variants = spec.variants()
        self.points = spec.points
        self._u = unit_samples(spec.samples, len(spec.dists), spec.sampler, spec.seed, 0)
        self._grid = list(itertools.product(*[g.args for g in spec.grids])) or [()]
        self._gain_u: dict[int, np.ndarray] = {}
        seeds = np.random.SeedSequence([spec.seed, 0x5E115]).generate_state(self.points, dtype=np.uint32)
        self._seeds = [int(s) for s in seeds]
        self._traj_kind = _trajectory_kind(spec)

    def label(self, v: int) -> str:
        c, combo = self.variants[v]
        if not combo:
            return c.name
        return f"{c.name}[{','.join(f'{k}={_fmt(x)}' for k, x in combo.items())}]"

    def point_params(self, p: int) -> dict[str, Any]:
        s = self.spec
        g, i = divmod(p, s.samples)
        out = {d.key: _plain(d.transform(float(u))) for d, u in zip(s.dists, self._u[i])}
        out.update({d.key: v for d, v in zip(s.grids, self._grid[g])})
        return out

    def gains(self, v: int, p: int) -> dict[str, Any]:
        c, combo = self.variants[v]
        out = dict(c.fixed)
        out.update(combo)
        if c.dists:
            if v not in self._gain_u:
                self._gain_u[v] = unit_samples(self.points, len(c.dists), self.spec.sampler, self.spec.seed, 1 + v)
            out.update({d.key: _plain(d.transform(float(u))) for d, u in zip(c.dists, self._gain_u[v][p])})
        return out

    def run(self, v: int, p: int) -> Run:
        return Run(v * self.points + p, v, p, self.label(v), self.variants[v][0].name, self.point_params(p),
                   self.gains(v, p), self._seeds[p])

    def mapping(self, r: Run) -> dict[str, Any]:
        """The scenario TOML mapping of run r: base + fixed changes + sampled values + gains + seed."""
        data = deep_merge(dict(self.spec.base_data), {})
        for k, val in r.params.items():
            set_dotted(data, k, val)
        if any(k.startswith("trajectory.") for k in r.params) and "kind" not in data.get("trajectory", {}):
            data["trajectory"]["kind"] = self._traj_kind
        data.setdefault("sensing", {})["seed"] = r.seed
        ctl = data.setdefault("controller", {})
        ctl[r.controller] = {**ctl.get(r.controller, {}), **r.gains}
        data["name"] = f"{self.spec.name}-{r.run_id}"
        return data

    def scenario(self, r: Run) -> Scenario:
        from pathlib import Path

        base_dir = Path(self.spec.base_dir) if self.spec.base_dir else None
        try:
            return scenario_from_mapping(
                self.mapping(r), source=f"sweep {self.spec.name} run {r.run_id}", base_dir=base_dir
            )
        except ScenarioError as e:
            raise SweepError(f"run {r.run_id} ({r.label}): {e}") from None

    def chunks(self, workers: int = 1, done: dict[int, list[tuple[int, int]]] | None = None
               ) -> list[tuple[int, int, int]]:
        """(variant, first point, end point) covering every point not in `done` ({variant: [(first,
        end)]}, the finished chunks), in a fixed order: each stretch cut into equal pieces of at
        most spec.chunk runs, as many as a multiple of `workers`, so that the workers finish
        together (200 runs on 2 workers: 100 + 100, not 128 + 72 with one core idle for a third)."""
        out = []
        for v in range(len(self.variants)):
            a = 0
            for s, e in sorted((done or {}).get(v, [])) + [(self.points, self.points)]:
                if s > a:
                    out += [(v, x, y) for x, y in split(a, s, self.spec.chunk, workers)]
                a = max(a, e)
        return out


def split(a: int, b: int, chunk: int, workers: int = 1) -> list[tuple[int, int]]:
    """[a, b) in n equal pieces (sizes differ by at most one) of at most `chunk` points, n a
    multiple of `workers` where there are points enough."""
    n = -(-(b - a) // chunk)
    n = min(b - a, -(-n // max(1, workers)) * max(1, workers))
    return [(a + i * (b - a) // n, a + (i + 1) * (b - a) // n) for i in range(n)] if n > 0 else []


def _trajectory_kind(spec: SweepSpec) -> str:
    tr = spec.base_data.get("trajectory")
    if isinstance(tr, dict) and "kind" in tr:
        return str(tr["kind"])
    if isinstance(tr, str):
        return tr
    b = spec.base_data.get("base")
    return BUILTIN[b].trajectory if isinstance(b, str) and b in BUILTIN else "s-curve"


def _plain(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    return v


def _fmt(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def check_spec(spec: SweepSpec) -> None:
    """Build the first and the middle run of every variant and its controller stack (one-line errors)."""
    from mwov_hil.libm import defer_loops
    from mwov_hil.scenarios.build import build_stack

    d = Design(spec)
    for v in range(len(d.variants)):
        for p in sorted({0, d.points // 2}):
            r = d.run(v, p)
            sc = d.scenario(r)
            try:
                with defer_loops():  # built to be checked, never run: no numba import and no loop load here
                    build_stack(sc, r.controller)
            except ScenarioError as e:
                raise SweepError(f"{r.label}: {e}") from None
    for dist in spec.dists + spec.grids:
        _check_key(spec, dist)


def _check_key(spec: SweepSpec, dist: Dist) -> None:
    top = dist.key.split(".")[0]
    known = {"duration_s", "rate_hz", "start_pose", "trajectory", "disturbance", "uncertainty", "plant", "vehicle",
             "outer", "sensing", "controller", "friction"}
    if top not in known:
        raise SweepError(f"[params] {dist.key}: not a scenario key (first part one of {', '.join(sorted(known))})")


def base_scenario(spec: SweepSpec) -> Scenario:
    """The sweep's base scenario with its fixed changes (no sampled values)."""
    from pathlib import Path

    try:
        return scenario_from_mapping(dict(spec.base_data), source=spec.source,
                                     base_dir=Path(spec.base_dir) if spec.base_dir else None)
    except ScenarioError as e:
        raise SweepError(str(e)) from None


__all__ = ["Design", "Run", "base_scenario", "check_spec", "load_scenario", "unit_samples"]
