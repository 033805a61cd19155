"""The one schema of scenario files: what every key may hold, checked before anything is built.

Two layers, both here:

1. The document (`check_document`): a scenario file is a regular file of at most MAX_FILE_BYTES of
   UTF-8 TOML (scenario.load_scenario reads it through mwov_hil.fs), nested at most MAX_DEPTH deep,
   with at most MAX_ITEMS entries per table or list and MAX_STR characters per string. No value
   anywhere is NaN, and none is +-inf except where `ALLOW_INF` says infinity means something
   (`[faults] babble_ms = inf`: babble until the end). No number is larger than MAX_ABS (no
   quantity of this robot is; it keeps every product finite) and no date appears.

2. The tables (`table_values`): the keys of [plant], [vehicle], [disturbance], [uncertainty],
   [friction], [sensing] and [faults] are the fields of the dataclass each table builds, typed by
   the field's annotation: `float` takes a finite number (an integer too), `int` an integer (not
   1.5, not 1e8), `bool` true or false (never "no"), `str` a string, `tuple[float, float]` a list of
   two numbers; `X | None` means the key may be left out. So a field added to one of these classes
   (e.g. a plant's `mass_scale: float = 1.0`) is a validated key with no edit here, and `LIMITS` is
   the one place for the ranges the types do not give, above all of every key that sizes memory or
   time. Physical ranges (a mass > 0, a probability in [0, 1]) stay in each class's __post_init__,
   which the loader runs right after these checks.

Every error is a ScenarioError with one line that names the table, the key and the value.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import math
import os
import re
import types
import typing
from dataclasses import dataclass
from typing import Any, Mapping

from mwov_hil.scenarios.errors import ScenarioError

MAX_FILE_BYTES = 1 << 20
MAX_DEPTH = 4  # [controller.nnasmc-robust] or [drives.odrive] plus a list: 3
MAX_ITEMS = 1024
MAX_STR = 4096
MAX_ABS = 1e12
MAX_INT = (1 << 63) - 1  # a C long: seeds, CAN IDs and priorities end up in C
#: the run's length and rate bound the number of control steps; each command also checks that its
#: per-step memory fits (run: runtime/request.py, sim: sim/study.py)
MAX_DURATION_S = 1e9
MAX_RATE_HZ = 100_000.0  # a 10 us control period; no drive or bus here comes near
MAX_SUBSTEPS = 1000  # RK4 substeps per control period: the time one simulated period costs
#: a scenario's `name` names its log and plot files: one safe file-name word
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
#: (table, key) where infinity is a meaning, not a mistake
ALLOW_INF = {("faults", "babble_ms")}


@dataclass(frozen=True)
class Range:
    """lo <= v <= hi (`lo_open`: lo < v). None: unbounded on that side."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False

    def check(self, v: float, where: str) -> None:
        if self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo):
            raise ScenarioError(f"{where} must be {'>' if self.lo_open else '>='} {self.lo:g}, got {v!r}")
        if self.hi is not None and v > self.hi:
            raise ScenarioError(f"{where} must be <= {self.hi:g}, got {v!r}")


#: (table, key) -> range, for keys whose type is not enough ("" is the top level). The emulator's
#: fault settings carry their own (scenarios/faults.py), shared with `--fault` flags.
LIMITS: dict[tuple[str, str], Range] = {
    ("", "duration_s"): Range(0.0, MAX_DURATION_S, lo_open=True),
    ("", "rate_hz"): Range(0.0, MAX_RATE_HZ, lo_open=True),
    ("plant", "substeps"): Range(1, MAX_SUBSTEPS),
    ("plant", "torque_limit_nm"): Range(0.0, 1e4, lo_open=True),
    ("friction", "ripple_per_rev"): Range(1, 1000),
}


def _where(table: str, key: str) -> str:
    return f"[{table}] {key}" if table else key


# -- layer 1: the document ------------------------------------------------------------------------
def check_document(data: Mapping[str, Any], source: str = "scenario") -> None:
    """Depth, sizes, and no NaN / inf / huge number / date anywhere (ScenarioError, one line)."""

    def walk(v: Any, path: list[str], depth: int) -> None:
        where = (f"[{path[0]}] {'.'.join(path[1:])}" if len(path) > 1 else path[0]) if path else "(top level)"
        if depth > MAX_DEPTH:
            raise ScenarioError(f"{source}: {where} is nested more than {MAX_DEPTH} levels deep")
        if isinstance(v, dict):
            if len(v) > MAX_ITEMS:
                raise ScenarioError(f"{source}: {where} has {len(v)} keys, more than {MAX_ITEMS}")
            for k, x in v.items():
                walk(x, [*path, str(k)], depth + 1)
        elif isinstance(v, list):
            if len(v) > MAX_ITEMS:
                raise ScenarioError(f"{source}: {where} has {len(v)} items, more than {MAX_ITEMS}")
            for i, x in enumerate(v):
                walk(x, [*path[:-1], f"{path[-1] if path else ''}[{i}]"], depth + 1)
        elif isinstance(v, bool):
            return
        elif isinstance(v, float):
            top = (path[0] if len(path) > 1 else "", path[-1] if path else "")
            if math.isnan(v) or (math.isinf(v) and top not in ALLOW_INF):
                raise ScenarioError(f"{source}: {where} must be a finite number, got {v!r}")
            if math.isfinite(v) and abs(v) > MAX_ABS:
                raise ScenarioError(f"{source}: {where} = {v!r} is out of range (|value| <= {MAX_ABS:g})")
        elif isinstance(v, int):
            if abs(v) > MAX_INT:
                raise ScenarioError(f"{source}: {where} = {v} is out of range (|value| <= 2**63 - 1)")
        elif isinstance(v, str):
            if len(v) > MAX_STR:
                raise ScenarioError(f"{source}: {where} is a string of {len(v)} characters, more than {MAX_STR}")
        elif isinstance(v, (datetime.date, datetime.time)):
            raise ScenarioError(f"{source}: {where} is a date or time; no scenario key takes one")

    walk(dict(data), [], 0)


# -- layer 2: the tables --------------------------------------------------------------------------
def _kind(annotation: Any) -> tuple[Any, bool]:
    """(the type without None, whether None is allowed)."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        inner = args[0] if len(args) == 1 else typing.Union[tuple(args)]  # noqa: UP007 (a runtime value)
        return inner, True
    return annotation, False


def field_types(cls: type) -> dict[str, Any]:
    """Field name -> annotation of a dataclass (resolved, `from __future__ import annotations` too)."""
    return dict(_field_types(cls))


@functools.lru_cache(maxsize=None)
def _field_types(cls: type) -> dict[str, Any]:
    # resolved once per class: get_type_hints compiles every string annotation again at each call,
    # which was most of building a scenario (a sweep builds one per run)
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def coerce(annotation: Any, v: Any, where: str) -> Any:
    """`v` checked against a field annotation and converted (int -> float for a float field, list ->
    tuple for a tuple field). ScenarioError, one line, for anything else."""
    kind, _ = _kind(annotation)
    if kind is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ScenarioError(f"{where} must be a number, got {v!r}")
        return float(v)
    if kind is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ScenarioError(f"{where} must be an integer, got {v!r}")
        return v
    if kind is bool:
        if not isinstance(v, bool):
            raise ScenarioError(f"{where} must be true or false, got {v!r}")
        return v
    if kind is str:
        if not isinstance(v, str):
            raise ScenarioError(f"{where} must be a string, got {v!r}")
        return v
    if typing.get_origin(kind) is tuple:
        args = typing.get_args(kind)
        n = None if (len(args) == 2 and args[1] is Ellipsis) else len(args)
        if not isinstance(v, (list, tuple)) or (n is not None and len(v) != n):
            raise ScenarioError(f"{where} must be a list of {n if n is not None else 'some'} numbers, got {v!r}")
        return tuple(coerce(args[0] if n is None else args[i], x, where) for i, x in enumerate(v))
    raise ScenarioError(f"{where} is not a key a scenario file can set")


def table_values(table: str, data: Mapping[str, Any], cls: type, *, exclude: tuple[str, ...] = (),
                 allow_unknown: bool = False) -> dict[str, Any]:
    """The keys of `data` checked against dataclass `cls`'s fields (minus `exclude`) and LIMITS."""
    types_ = {k: v for k, v in field_types(cls).items() if k not in exclude}
    unknown = sorted(set(data) - set(types_))
    if unknown and not allow_unknown:
        raise ScenarioError(f"unknown key(s) in [{table}]: {', '.join(unknown)}; known: {', '.join(sorted(types_))}")
    out = {}
    for k, v in data.items():
        if k not in types_:
            out[k] = v  # the class reports it (e.g. VehicleParams' own message)
            continue
        where = _where(table, k)
        out[k] = coerce(types_[k], v, where)
        rng = LIMITS.get((table, k))
        if rng is not None:
            rng.check(out[k], where)
    return out


def number(v: Any, key: str, table: str = "") -> float:
    """A top-level (or other single) number, with its LIMITS range."""
    where = _where(table, key)
    x = coerce(float, v, where)
    rng = LIMITS.get((table, key))
    if rng is not None:
        rng.check(x, where)
    return x


def check_name(v: Any) -> str:
    if not isinstance(v, str) or not NAME_RE.fullmatch(v) or ".." in v:
        raise ScenarioError(f"name must be 1-64 characters of A-Z a-z 0-9 . _ - starting with a letter or digit "
                            f"(it names log and figure files), got {v!r}")
    return v


def keyword_values(what: str, data: Mapping[str, Any], func: Any, *, exclude: tuple[str, ...] = ()) -> dict[str, Any]:
    """Keyword arguments for `func` (a trajectory's constructor) from a table: each must be one of its
    parameters, of the type its default has (float: a finite number, str: a string)."""
    import inspect

    params = {n: p for n, p in inspect.signature(func).parameters.items()
              if n not in ("self", *exclude) and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    unknown = sorted(set(data) - set(params))
    if unknown:
        raise ScenarioError(
            f"unknown key(s) in [{what}]: {', '.join(unknown)}; known: {', '.join(sorted(params)) or 'none'}"
        )
    out = {}
    for k, v in data.items():
        d = params[k].default
        ann: Any = str if (d is None or isinstance(d, str)) else type(d)
        out[k] = coerce(ann, v, _where(what, k))
    return out


def physical_memory_bytes() -> int | None:
    try:
        return int(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(steps: int, bytes_per_step: float, what: str) -> None:
    """Refuse (ScenarioError) work that keeps `steps` x `bytes_per_step` in memory when that is more
    than half of this machine's memory: a clear error before anything runs, never an OOM kill
    half-way (`sim --duration 1e12` used to grow 27 MB/s until the kernel killed it)."""
    phys = physical_memory_bytes()
    need = steps * bytes_per_step
    if phys is not None and need > phys // 2:
        raise ScenarioError(f"{what} keeps {need / 2**30:.3g} GiB in memory, more than half of this machine's "
                            f"{phys / 2**30:.3g} GiB; use a shorter --duration or a lower --rate")


__all__ = [
    "ALLOW_INF",
    "LIMITS",
    "check_memory",
    "MAX_DEPTH",
    "MAX_DURATION_S",
    "MAX_FILE_BYTES",
    "MAX_RATE_HZ",
    "MAX_SUBSTEPS",
    "Range",
    "check_document",
    "check_name",
    "coerce",
    "field_types",
    "keyword_values",
    "number",
    "table_values",
]
