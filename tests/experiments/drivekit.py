"""Kept for tests that import ``drivekit``: the builders live in dlirl.testing.drives (import that)."""

from dlirl.testing.drives import (
    DT,
    MULTI,
    ONE_LANE,
    drive,
    evaluate,
    per_ego,
    result,
)

__all__ = ["DT", "MULTI", "ONE_LANE", "drive", "evaluate", "per_ego", "result"]
