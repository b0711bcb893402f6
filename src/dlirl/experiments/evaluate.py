"""The longitudinal-only wrapper of the experiments, for targets without lateral data."""

from __future__ import annotations

import numpy as np

from dlirl.features.schema import FeatureSchema
from dlirl.models.policy import Observation, Policy


class LongitudinalOnly:
    """Drives a policy's ax and holds the lane (ay = 0): for targets whose data has no lateral
    motion (NGSIM I-80 lane 1), where a lateral model has nothing to be judged on."""

    def __init__(self, policy: Policy) -> None:
        self.inner = policy
        self.schema: FeatureSchema = policy.schema

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        a = np.array(self.inner.act(obs, stochastic=stochastic, rng=rng), dtype=np.float32)
        a[:, 1] = 0.0
        return a
