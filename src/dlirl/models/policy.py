"""The policy interface: what the simulator and the experiments drive with.

Every model kind (DLIRL, localized LSTM, IDM, the simulator's references) implements
``Policy``: a batch of raw (not standardised) state windows in, a batch of (ax, ay) out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from dlirl.features.samples import Samples
from dlirl.features.schema import FeatureSchema


@dataclass
class Observation:
    """What a policy sees for B egos at one decision step."""

    states: np.ndarray  # float32 [B, W, F], raw state values of the schema, oldest frame first
    gaps: np.ndarray  # float32 [B, 8], bumper gap (m) per direction at the last frame, NaN = none
    closing_speeds: np.ndarray  # float32 [B, 8], m/s, positive = approaching, NaN = none


@runtime_checkable
class Policy(Protocol):
    schema: FeatureSchema

    def act(
        self,
        obs: Observation,
        *,
        stochastic: bool = False,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """Actions [B, 2] = (ax, ay) in m/s²: the expected action, or a sample if stochastic."""
        ...


def one_step_errors(policy: Policy, samples: Samples, *, batch: int = 8192) -> dict[str, float]:
    """RMSE (m/s²) of the policy's deterministic action against the recorded one, per axis
    (NaN for no samples)."""
    if len(samples) == 0:
        return {"rmse_ax": float("nan"), "rmse_ay": float("nan")}
    pred = np.concatenate([
        policy.act(Observation(states=samples.states[i:i + batch], gaps=samples.gaps[i:i + batch],
                               closing_speeds=samples.closing_speeds[i:i + batch]))
        for i in range(0, len(samples), batch)
    ])
    err = pred.astype(np.float64) - samples.actions.astype(np.float64)
    return {"rmse_ax": float(np.sqrt(np.mean(err[:, 0] ** 2))),
            "rmse_ay": float(np.sqrt(np.mean(err[:, 1] ** 2)))}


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
