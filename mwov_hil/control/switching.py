"""Switching functions for the reaching law eq (10): sgn (eq 11), saturation (boundary layer), tanh."""

from __future__ import annotations

import math
from typing import Callable

SWITCHING = ("sgn", "sat", "tanh")


def make_switch(kind: str, width: float) -> Callable[[float], float]:
    if kind == "sgn":
        return lambda s: 1.0 if s > 0 else (-1.0 if s < 0 else 0.0)
    if not width > 0:
        raise ValueError(f"switching width must be > 0 for {kind!r}, got {width}")
    inv = 1.0 / width
    if kind == "sat":
        return lambda s: max(-1.0, min(1.0, s * inv))
    if kind == "tanh":
        return lambda s: math.tanh(s * inv)
    raise ValueError(f"unknown switching function {kind!r}; choose one of {', '.join(SWITCHING)}")
