"""Closed-loop deployment: a batched log-replay highway simulator and a gymnasium env.

``simulate(policy, dataset, ...)`` drives many egos at once in logged traffic and returns
rollouts as a canonical dataset (see docs/simulator.md). Importing this package registers the
gymnasium environment ``dlirl/HighwayReplay-v0``::

    import gymnasium, dlirl.sim
    env = gymnasium.make("dlirl/HighwayReplay-v0", dataset="path/to/canonical")
"""

from __future__ import annotations

import gymnasium

from dlirl.sim.batch import (
    ACTION_HIGH,
    ACTION_LOW,
    DEFAULT_WORLD_RANGE,
    JERK_MAX,
    BatchSim,
    MotionLimits,
    check_schema,
)
from dlirl.sim.idm import IDMParams
from dlirl.sim.references import (
    REFERENCE_NAMES,
    ConstantVelocityPolicy,
    LogAware,
    ReplayPolicy,
    reference_policy,
)
from dlirl.sim.rollout import SimResult, simulate

ENV_ID = "dlirl/HighwayReplay-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="dlirl.sim.env:HighwayReplayEnv")

__all__ = [
    "ACTION_HIGH",
    "ACTION_LOW",
    "DEFAULT_WORLD_RANGE",
    "ENV_ID",
    "JERK_MAX",
    "REFERENCE_NAMES",
    "BatchSim",
    "ConstantVelocityPolicy",
    "IDMParams",
    "LogAware",
    "MotionLimits",
    "ReplayPolicy",
    "SimResult",
    "check_schema",
    "reference_policy",
    "simulate",
]
