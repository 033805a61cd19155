"""Driver profiles, found by name (like python-can interfaces): ``get_profile("mwov")``.

Each profile is a module ``adapters/<name>.py`` defining ``PROFILE`` (a :class:`DriverProfile`
subclass); adding a driver is adding a file and a line to :data:`PROFILE_NAMES`.
"""

from __future__ import annotations

import importlib
from typing import Any

from .base import DriverProfile, Frame, WheelMeasurement

__all__ = ["DriverProfile", "WheelMeasurement", "Frame", "PROFILE_NAMES", "get_profile"]

#: Profile name -> module in this package.
PROFILE_NAMES: dict[str, str] = {"mwov": "mwov", "odrive": "odrive", "dji_c620": "dji_c620"}


def get_profile(name: str, **kwargs: Any) -> DriverProfile:
    """Instantiate the profile called ``name`` with ``kwargs`` (ValueError for an unknown name)."""
    try:
        module = PROFILE_NAMES[name]
    except KeyError:
        raise ValueError(f"unknown driver profile {name!r}; known: {', '.join(sorted(PROFILE_NAMES))}") from None
    cls = importlib.import_module(f".{module}", __name__).PROFILE
    return cls(**kwargs)
