"""Sane bounds of every model setting, the one place they live (docs/models.md, "Verifying a
model file").

The config classes check their fields against these when they are built, so a model.json
asking for ``"fusion": 200000000`` (a 51 GB layer) or ``"gamma": "abc"`` is refused before any
tensor is allocated. Errors are ConfigError naming the key; the model loader turns them into a
ModelFileError naming the file.
"""

from __future__ import annotations

import math
from typing import Any

from dlirl.errors import ConfigError, short_repr

MAX_LAYER = 4096  # units of any layer (action embedding, fusion, LSTM hidden)
MAX_GRID = 401  # actions per axis grid
MAX_ACCELERATION = 50.0  # m/s², largest |bound| of an action grid
MAX_GROUPS = 1024  # driver groups (one w each)
MAX_MEMBERS = 1024  # members of a seed ensemble
MAX_LOSS_WEIGHT = 1e6
HAZARD_SCALE = (1e-12, 1e12)  # the lane-change hazard's scale c (dlirl.models.lane_hazard)


def integer(value: Any, key: str, low: int, high: int) -> int:
    """``value`` as an int in [low, high] (a JSON integer: not a bool, float or string)."""
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ConfigError(f"{key} must be an integer in [{low}, {high}], got {short_repr(value)}")
    return value


def number(value: Any, key: str, low: float, high: float, *, below_high: bool = False) -> float:
    """``value`` as a finite float in [low, high] (or [low, high) with ``below_high``)."""
    ok = not isinstance(value, bool) and isinstance(value, int | float)
    if ok:  # a JSON integer can exceed the float range (math.isfinite would overflow)
        ok = abs(value) < 2**1023 if isinstance(value, int) else math.isfinite(value)
    if ok:
        ok = low <= value < high if below_high else low <= value <= high
    if not ok:
        span = f"[{low:g}, {high:g})" if below_high else f"[{low:g}, {high:g}]"
        raise ConfigError(f"{key} must be a finite number in {span}, got {short_repr(value)}")
    return float(value)


def choice(value: Any, key: str, options: tuple[str, ...] | list[str]) -> str:
    """``value`` as one of the strings ``options``."""
    if not isinstance(value, str) or value not in options:
        raise ConfigError(f"{key} must be one of {sorted(options)}, not {short_repr(value)}")
    return value
