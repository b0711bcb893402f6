"""Lane-change starts as a drawn decision (docs/models.md, "Lane-change starts").

The expected action averages a rare start away: a start probability q moves E[ay] by about
q·1 m/s², and a lane change needs about 1 m/s² for 1-2 decision steps. The hazard decision
keeps the expected action for ax and for a lane change under way (|vy| >= LC_START_VY), and in
lane keeping draws the start, seeded, with the model's probability q of a lane-change-sized ay
(|ay| >= LC_START_AY), rescaled by the scale c: q' = q / (q + c·(1 - q)) (c = the training
weight of the starts undoes that weight's prior shift; ``fit_hazard_scale`` picks the c whose
expected starts on the training samples are the logged ones). A start takes an ay drawn from
those bins; no start holds the lane (ay = 0).

A DlirlModel whose config has ``lane_change_scale`` c acts so (dlirl.models.dlirl.DlirlPolicy);
``HazardLaneChanges`` puts the same decision over any policy with ``probs`` and grids.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dlirl.errors import ConfigError
from dlirl.features.schema import FeatureSchema
from dlirl.models import limits
from dlirl.models.policy import Observation

#: A lane-change start: no lateral speed yet (|vy| below this, m/s, last frame) and a lateral
#: action of at least LC_START_AY (m/s²). The SUMO logs start one at 1 m/s² for about 1 s; at
#: the 5 Hz decisions half of the starts show as 0.25-0.5 m/s² (the step straddles the start):
#: 48 + 49 of germany's 34,315 training samples.
LC_START_VY = 0.05
LC_START_AY = 0.25
#: A start is carried through to the next lane, as the SUMO drivers do (the networks take back
#: about two thirds of the lane changes they are pushed into): while the ego has not braked its
#: lateral speed (ay_prev·sign(vy) >= 0) and has not crossed into the next lane (it is on the
#: side of its lane centre it moves to, or within LC_CARRY_OFFSET m of it on the other), ay is
#: at least LC_COMMIT_AY (m/s²) that way below LC_COMMIT_VY (m/s) and at least 0 above. In
#: germany's logs the lane changes accelerate at 1 m/s² to about 1 m/s (ay·sign(vy) has its
#: median at +1 m/s² below 0.4 m/s), coast, then brake in the new lane.
LC_COMMIT_VY = 1.0
LC_COMMIT_AY = 1.0
LC_CARRY_OFFSET = 0.5


def require_vy(schema: FeatureSchema, what: str) -> None:
    """ConfigError unless ``schema`` has the state column vy, which every hazard decision reads
    (``what``: the setting that needs it, for the message)."""
    if "vy" not in schema.columns:
        raise ConfigError(f"{what} needs the state column vy, which this schema lacks")


def check_scale(scale: Any, key: str = "lane-change hazard scale") -> float:
    """``scale`` as a positive finite float within limits.HAZARD_SCALE (ConfigError naming
    ``key``)."""
    return limits.number(scale, key, *limits.HAZARD_SCALE)


def start_mass(p_lat: np.ndarray, lat_grid: np.ndarray) -> np.ndarray:
    """[B] the model's probability q of a lane-change-sized ay (|ay| >= LC_START_AY)."""
    big = np.abs(np.asarray(lat_grid, np.float64)) >= LC_START_AY
    return (np.asarray(p_lat, np.float64) * big).sum(axis=1)


def start_probability(q: np.ndarray, scale: float) -> np.ndarray:
    """[B] the rescaled start probability q' = q / (q + c·(1 - q)) of the start masses q."""
    q = np.asarray(q, np.float64)
    return q / np.maximum(q + scale * (1.0 - q), 1e-300)


def fit_hazard_scale(q: np.ndarray, starts: int) -> float:
    """The scale c whose expected starts Σ q'_i(c) over lane-keeping states with start masses
    ``q`` equal ``starts`` (the logged starts among those states); q' falls with c, so a
    bisection in log c finds it. ConfigError where no c can (no states, or no start mass)."""
    q = np.asarray(q, np.float64)
    if q.size == 0 or not 0 < starts < q.size:
        raise ConfigError(f"the lane-change hazard needs lane-keeping samples with some but not "
                          f"all of them starts, got {starts} starts in {q.size}")
    if not (q > 0).any():
        raise ConfigError("the lateral network gives no lane-change start any probability; "
                          "no hazard scale can match the logged starts")
    lo, hi = np.log(limits.HAZARD_SCALE[0]), np.log(limits.HAZARD_SCALE[1])
    for _ in range(200):  # the bracket is 55 e-folds wide: 2^-200 of it is far below float
        mid = 0.5 * (lo + hi)
        if start_probability(q, float(np.exp(mid))).sum() > starts:
            lo = mid
        else:
            hi = mid
    return float(np.exp(0.5 * (lo + hi)))


def hazard_lateral(p_lat: np.ndarray, lat_grid: np.ndarray, vy: np.ndarray,
                   lane: tuple[np.ndarray, np.ndarray] | None, scale: float,
                   rng: np.random.Generator) -> np.ndarray:
    """[B] ay (m/s²) of the hazard decision from π [B, A], ``vy`` [B] (m/s, last frame) and
    ``lane`` = (lane_offset [m], ay_prev [m/s²]) [B] each (None: the state lacks them): in lane
    keeping (|vy| < LC_START_VY) a start drawn with q' (its ay drawn from the lane-change-sized
    bins) or 0; a lane change not yet in the next lane carried (LC_COMMIT_VY, LC_COMMIT_AY,
    LC_CARRY_OFFSET; never without ``lane``); otherwise the expected ay. Two draws of ``rng``
    per row, in a fixed order."""
    p_lat = np.asarray(p_lat, np.float64)
    grid = np.asarray(lat_grid, np.float64)
    b = p_lat.shape[0]
    start = rng.random(b) < start_probability(start_mass(p_lat, grid), scale)
    big = p_lat * (np.abs(grid) >= LC_START_AY)
    cdf = np.cumsum(big, axis=1)  # the start's ay: inverse CDF over the lane-change-sized bins
    idx = (cdf < rng.random((b, 1)) * cdf[:, -1:]).sum(axis=1)
    ay_start = grid[np.minimum(idx, grid.size - 1)]
    vy = np.asarray(vy, np.float64)
    moving = np.abs(vy) >= LC_START_VY
    expected = p_lat @ grid
    side = np.sign(vy)
    if lane is None:
        carried = np.zeros(b, dtype=bool)
    else:
        offset, ay_prev = (np.nan_to_num(np.asarray(x, np.float64)) for x in lane)
        carried = moving & (side * offset > -LC_CARRY_OFFSET) & (side * ay_prev >= 0)
    push = np.where(np.abs(vy) < LC_COMMIT_VY, LC_COMMIT_AY, 0.0)
    ay_carried = side * np.maximum(side * expected, push)
    return np.where(carried, ay_carried,
                    np.where(moving, expected, np.where(start, ay_start, 0.0)))


def lane_state(obs: Observation, schema: FeatureSchema) -> tuple[np.ndarray, np.ndarray] | None:
    """The egos' (lane_offset, ay_prev) [B] each at the last frame (hazard_lateral's ``lane``),
    None where the schema lacks either."""
    if "lane_offset" not in schema.columns or "ay_prev" not in schema.columns:
        return None
    last = obs.states[:, -1]
    return (np.asarray(last[:, schema.columns.index("lane_offset")], np.float64),
            np.asarray(last[:, schema.columns.index("ay_prev")], np.float64))


class HazardLaneChanges:
    """A dlirl.models.policy.Policy over a policy with ``probs(obs) -> (p_lon, p_lat)`` and
    grids ``_lon``, ``_lat`` (dlirl.models.dlirl.DlirlPolicy). ``seed`` seeds the draws when
    ``act`` gets no ``rng``; ``act(stochastic=True)`` is the inner policy's sampling."""

    def __init__(self, inner: Any, scale: float = 1.0, seed: int = 0) -> None:
        self.scale = check_scale(scale)
        require_vy(inner.schema, "the lane-change hazard")
        self.inner = inner
        self.schema: FeatureSchema = inner.schema
        self._iv = self.schema.columns.index("vy")
        self._lon = np.asarray(inner._lon, np.float64)
        self._lat = np.asarray(inner._lat, np.float64)
        self._rng = np.random.default_rng(seed)

    def start_probability(self, p_lat: np.ndarray) -> np.ndarray:
        """[B] the rescaled probability q' of a start from the lateral π [B, A]."""
        return start_probability(start_mass(p_lat, self._lat), self.scale)

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        if stochastic:
            return np.asarray(self.inner.act(obs, stochastic=True, rng=rng), np.float32)
        p_lon, p_lat = (np.asarray(p, np.float64) for p in self.inner.probs(obs))
        ay = hazard_lateral(p_lat, self._lat, obs.states[:, -1, self._iv],
                            lane_state(obs, self.schema), self.scale,
                            rng if rng is not None else self._rng)
        return np.stack([p_lon @ self._lon, ay], axis=1).astype(np.float32)
