"""Kept for tests that import ``simkit``: the builders live in dlirl.testing.sim (import that)."""

from dlirl.testing.sim import (
    BOUNDS,
    LANE_Y,
    ScriptedPolicy,
    Track,
    grid,
    make_dataset,
)

__all__ = ["BOUNDS", "LANE_Y", "ScriptedPolicy", "Track", "grid", "make_dataset"]
