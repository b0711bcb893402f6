"""Kept for tests that import ``featkit``: the builders live in dlirl.testing.features (import that)."""

from dlirl.testing.features import (
    BOUNDS,
    constant_accel_track,
    highway_dataset,
    lane_y,
    make_dataset,
    make_world,
)

__all__ = ["BOUNDS", "constant_accel_track", "highway_dataset", "lane_y", "make_dataset", "make_world"]
