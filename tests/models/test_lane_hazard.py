"""Lane-change starts drawn with the model's hazard (dlirl.models.lane_hazard), on a stand-in
policy whose π is set by hand."""

from __future__ import annotations

import numpy as np
import pytest

from dlirl.errors import ConfigError
from dlirl.features.schema import FeatureSchema
from dlirl.models.lane_hazard import HazardLaneChanges
from dlirl.models.policy import Observation

SCHEMA = FeatureSchema.named("driving")
LAT = np.linspace(-1.5, 1.5, 31)  # 0.1 m/s² bins, as the models' lateral grid
LON = np.array([-1.0, 0.0, 1.0])


def _lat(**mass: float) -> np.ndarray:
    """A lateral π with ``mass`` on the bins named by their ay (a0 = 0.0, p10 = 1.0, m10 = -1.0)."""
    p = np.zeros(LAT.size)
    for name, m in mass.items():
        ay = (-1 if name[0] == "m" else 1) * int(name[1:]) / 10.0
        p[int(np.argmin(np.abs(LAT - ay)))] += m
    return p


class Stand:
    """probs() returns the same π for every row."""

    def __init__(self, p_lon: np.ndarray, p_lat: np.ndarray) -> None:
        self.schema, self._lon, self._lat = SCHEMA, LON, LAT
        self.p_lon, self.p_lat = p_lon, p_lat
        self.sampled = False

    def probs(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        b = obs.states.shape[0]
        return np.tile(self.p_lon, (b, 1)), np.tile(self.p_lat, (b, 1))

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        self.sampled = stochastic
        return np.zeros((obs.states.shape[0], 2), np.float32)


def _obs(b: int, vy: float) -> Observation:
    states = np.zeros((b, SCHEMA.window, SCHEMA.n_features), np.float32)
    states[:, -1, SCHEMA.columns.index("vy")] = vy
    return Observation(states=states, gaps=np.full((b, 8), np.nan, np.float32),
                       closing_speeds=np.full((b, 8), np.nan, np.float32))


P_LON = np.array([0.0, 0.5, 0.5])  # expected ax 0.5


def test_a_lane_change_under_way_takes_the_expected_action() -> None:
    pol = HazardLaneChanges(Stand(P_LON, _lat(a0=0.5, p10=0.5)))
    a = pol.act(_obs(3, vy=0.3))
    assert a[:, 0].tolist() == [0.5] * 3 and a[:, 1].tolist() == pytest.approx([0.5] * 3)


def test_lane_keeping_holds_the_lane_without_a_start_and_starts_with_certainty() -> None:
    """No lane-change-sized mass: ay exactly 0 (not the expected 0.04); all of it: ay = -1."""
    keep = HazardLaneChanges(Stand(P_LON, _lat(a0=0.6, p1=0.4))).act(_obs(5, vy=0.0))
    assert keep[:, 1].tolist() == [0.0] * 5
    go = HazardLaneChanges(Stand(P_LON, _lat(m10=1.0))).act(_obs(5, vy=0.01))
    assert go[:, 1].tolist() == [-1.0] * 5 and go[:, 0].tolist() == [0.5] * 5


def test_starts_are_drawn_with_the_rescaled_probability_and_the_seed_fixes_them() -> None:
    """q = 0.2 with scale 4: q' = 0.2 / (0.2 + 4 · 0.8) = 1/17 of 20,000 rows start (±4 sd)."""
    stand = Stand(P_LON, _lat(a0=0.8, p10=0.2))
    a = HazardLaneChanges(stand, scale=4.0, seed=7).act(_obs(20_000, vy=0.0))
    share = float((a[:, 1] == 1.0).mean())
    assert set(np.unique(a[:, 1]).tolist()) == {0.0, 1.0}
    assert abs(share - 1 / 17) < 4 * np.sqrt((1 / 17) * (16 / 17) / 20_000)
    again = HazardLaneChanges(stand, scale=4.0, seed=7).act(_obs(20_000, vy=0.0))
    assert np.array_equal(a, again)
    rng = np.random.default_rng(7)  # a given rng is the one drawn from
    b = HazardLaneChanges(stand, scale=4.0, seed=99).act(_obs(20_000, vy=0.0), rng=rng)
    assert np.array_equal(a, b)


def test_sampling_is_the_inner_policys_and_a_bad_scale_is_refused() -> None:
    stand = Stand(P_LON, _lat(a0=1.0))
    HazardLaneChanges(stand).act(_obs(2, vy=0.0), stochastic=True)
    assert stand.sampled
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ConfigError, match="scale"):
            HazardLaneChanges(stand, scale=bad)
