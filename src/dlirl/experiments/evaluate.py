"""Open-loop helpers of the experiments: one-step action errors and the longitudinal-only
wrapper for targets without lateral data."""

from __future__ import annotations

import numpy as np

from dlirl.features.samples import Samples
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


def one_step_errors(policy: Policy, samples: Samples, *, batch: int = 8192) -> dict[str, float]:
    """RMSE (m/s²) of the policy's deterministic action against the recorded one."""
    if len(samples) == 0:
        return {}
    pred = np.concatenate([
        policy.act(Observation(states=samples.states[i:i + batch], gaps=samples.gaps[i:i + batch],
                               closing_speeds=samples.closing_speeds[i:i + batch]))
        for i in range(0, len(samples), batch)
    ])
    err = pred.astype(np.float64) - samples.actions.astype(np.float64)
    return {"rmse_ax": float(np.sqrt(np.mean(err[:, 0] ** 2))),
            "rmse_ay": float(np.sqrt(np.mean(err[:, 1] ** 2)))}
