"""The policy interface: what the simulator and the experiments drive with.

Every model kind (DLIRL, localized LSTM, IDM, the simulator's references) implements
``Policy``: a batch of raw (not standardised) state windows in, a batch of (ax, ay) out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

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
