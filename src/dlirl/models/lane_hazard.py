"""Lane-change starts as a drawn decision (docs/models.md, "Lane-change starts"): a prototype
policy for DLIRL models whose expected lateral action never starts a lane change.

The expected action averages a rare start away: a start probability q moves E[ay] by about
q·1 m/s², and a lane change needs about 1 m/s² for 1-2 decision steps. ``HazardLaneChanges``
keeps the expected action for ax and for a lane change under way (|vy| >= LC_START_VY), and in
lane keeping draws the start, seeded, with the model's probability q of a lane-change-sized ay
(|ay| >= LC_START_AY), rescaled by ``scale`` c: q' = q / (q + c·(1 - q)) (c = the training
weight of the starts undoes that weight's prior shift; a c fitted to a log's lane changes per
km calibrates it). A start takes an ay drawn from those bins; no start holds the lane (ay = 0).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dlirl.errors import ConfigError
from dlirl.features.schema import FeatureSchema
from dlirl.models.policy import Observation

#: A lane-change start: no lateral speed yet (|vy| below this, m/s, last frame) and a lateral
#: action of at least LC_START_AY (m/s²), as the SUMO logs start one (about 1 m/s² for 1 s).
LC_START_VY = 0.05
LC_START_AY = 0.5


class HazardLaneChanges:
    """A dlirl.models.policy.Policy over a policy with ``probs(obs) -> (p_lon, p_lat)`` and
    grids ``_lon``, ``_lat`` (dlirl.models.dlirl.DlirlPolicy). ``seed`` seeds the draws when
    ``act`` gets no ``rng``; ``act(stochastic=True)`` is the inner policy's sampling."""

    def __init__(self, inner: Any, scale: float = 1.0, seed: int = 0) -> None:
        if not np.isfinite(scale) or scale <= 0:
            raise ConfigError(f"lane-change hazard scale must be a positive number, got {scale}")
        if "vy" not in inner.schema.columns:
            raise ConfigError("lane-change hazard needs the state column vy, which the model's "
                              "schema lacks")
        self.inner, self.scale = inner, float(scale)
        self.schema: FeatureSchema = inner.schema
        self._iv = self.schema.columns.index("vy")
        self._lon = np.asarray(inner._lon, np.float64)
        self._lat = np.asarray(inner._lat, np.float64)
        self._big = np.abs(self._lat) >= LC_START_AY
        self._rng = np.random.default_rng(seed)

    def start_probability(self, p_lat: np.ndarray) -> np.ndarray:
        """[B] the rescaled probability q' of a start from the lateral π [B, A]."""
        q = (np.asarray(p_lat, np.float64) * self._big).sum(axis=1)
        return q / (q + self.scale * (1.0 - q))

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        if stochastic:
            return np.asarray(self.inner.act(obs, stochastic=True, rng=rng), np.float32)
        rng = rng if rng is not None else self._rng
        p_lon, p_lat = (np.asarray(p, np.float64) for p in self.inner.probs(obs))
        b = p_lat.shape[0]
        start = rng.random(b) < self.start_probability(p_lat)
        # the start's ay: a draw from the lane-change-sized bins (inverse CDF)
        big = p_lat * self._big
        cdf = np.cumsum(big, axis=1)
        idx = (cdf < rng.random((b, 1)) * cdf[:, -1:]).sum(axis=1)
        ay_start = self._lat[np.minimum(idx, self._lat.size - 1)]
        moving = np.abs(obs.states[:, -1, self._iv]) >= LC_START_VY
        ay = np.where(moving, p_lat @ self._lat, np.where(start, ay_start, 0.0))
        return np.stack([p_lon @ self._lon, ay], axis=1).astype(np.float32)
