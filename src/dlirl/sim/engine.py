"""The simulator's names where they were imported from before it was split into parts
(docs/architecture.md): batched state and stepping in dlirl.sim.batch, followers and
neighbours in dlirl.sim.followers, per-ego metrics in dlirl.sim.events, runs in
dlirl.sim.rollout. Kept so that ``dlirl.sim.engine.X`` still imports."""

from __future__ import annotations

from dlirl.sim.batch import (
    ACTION_HIGH,
    ACTION_LOW,
    CLIP_TOL,
    DEFAULT_WORLD_RANGE,
    JERK_MAX,
    Agents,
    BatchSim,
    MotionLimits,
    check_schema,
)
from dlirl.sim.rollout import (
    FOLLOWING_COLUMNS,
    ROLLOUT_EXTRA_COLUMNS,
    TTC_COLUMNS,
    ObservedStates,
    SimResult,
    clip_exempt,
    simulate,
)

__all__ = [
    "ACTION_HIGH",
    "ACTION_LOW",
    "CLIP_TOL",
    "DEFAULT_WORLD_RANGE",
    "FOLLOWING_COLUMNS",
    "JERK_MAX",
    "ROLLOUT_EXTRA_COLUMNS",
    "TTC_COLUMNS",
    "Agents",
    "BatchSim",
    "MotionLimits",
    "ObservedStates",
    "SimResult",
    "check_schema",
    "clip_exempt",
    "simulate",
]
