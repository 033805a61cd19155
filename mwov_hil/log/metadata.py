"""The MCAP metadata records of a run: versions, git state, run description; JSON value encoding.

MCAP metadata maps strings to strings. Every value here is JSON-encoded (`"abc"` for a string, `1.5`,
`{"a": 1}`), so nested config and numbers round-trip exactly and a reader never guesses types.
"""

from __future__ import annotations

import functools
import json
import math
import os
import platform
import subprocess
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, Mapping

#: distributions whose versions every log records (the metadata key is the distribution name)
VERSIONED = ("numpy", "python-can", "cantools", "mcap", "mcap-protobuf-support", "foxglove-schemas-protobuf",
             "protobuf", "rerun-sdk", "mwov-hil")


def _jsonable(v: Any) -> Any:
    """Make numpy scalars/arrays, Paths, tuples and non-finite floats JSON-safe."""
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, bool) or v is None or isinstance(v, (int, str)):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if hasattr(v, "tolist"):  # numpy scalar or array
        return _jsonable(v.tolist())
    if isinstance(v, Path):
        return str(v)
    return str(v)


def encode(d: Mapping[str, Any]) -> dict[str, str]:
    """A metadata record's key/values: top-level keys stay keys, values become JSON text."""
    return {str(k): json.dumps(_jsonable(v), sort_keys=True) for k, v in d.items()}


def decode(d: Mapping[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        try:
            out[k] = json.loads(v)
        except (TypeError, ValueError):
            out[k] = v  # a foreign writer's plain string
    return out


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in VERSIONED:
        try:
            out[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


@functools.lru_cache(maxsize=1)
def git_state() -> dict[str, Any]:
    """Revision and dirty flag of the checkout mwov_hil is imported from; 'unknown' outside a checkout.

    Read-only: GIT_OPTIONAL_LOCKS=0 stops `git status` from refreshing (writing) the index.
    """
    pkg = Path(__file__).resolve().parents[1]
    env = {**os.environ, "GIT_OPTIONAL_LOCKS": "0"}
    try:
        rev = subprocess.run(["git", "-C", str(pkg), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5, env=env)
        if rev.returncode != 0:
            return {"revision": "unknown", "dirty": "unknown"}
        st = subprocess.run(["git", "-C", str(pkg), "status", "--porcelain"], capture_output=True, text=True,
                            timeout=10, env=env)
        dirty: Any = bool(st.stdout.strip()) if st.returncode == 0 else "unknown"
        return {"revision": rev.stdout.strip(), "dirty": dirty}
    except (OSError, subprocess.SubprocessError):
        return {"revision": "unknown", "dirty": "unknown"}
