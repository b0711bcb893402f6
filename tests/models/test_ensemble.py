"""An ensemble of policies acting as one (dlirl.models.policy.EnsemblePolicy): the mean of
hand-set members' actions and π, an ensemble of one, and the members it refuses."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dlirl.errors import ConfigError, SchemaError
from dlirl.features.schema import FeatureSchema
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.models.lane_hazard import HazardLaneChanges
from dlirl.models.policy import EnsemblePolicy, Observation, Policy

SCHEMA = FeatureSchema.named("car-following")


class ConstantAcceleration:
    """(ax, ay) = (a, 0) for every ego; stochastic adds ±1 m/s² noise from the given rng."""

    def __init__(self, a: float, schema: FeatureSchema = SCHEMA) -> None:
        self.a, self.schema = a, schema

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        out = np.zeros((obs.states.shape[0], 2), np.float32)
        out[:, 0] = self.a
        if stochastic:
            assert rng is not None
            out[:, 0] += rng.choice([-1.0, 1.0], size=out.shape[0]).astype(np.float32)
        return out


class FixedPi:
    """A DLIRL-like member whose π is the same for every ego, on hand-set grids."""

    def __init__(self, p_lon: list[float], p_lat: list[float], lon: list[float] | None = None,
                 lat: list[float] | None = None, schema: FeatureSchema = SCHEMA) -> None:
        self.schema = schema
        self._lon = np.array(lon or [-1.0, 0.0, 1.0])
        self._lat = np.array(lat or [-0.5, 0.0, 0.5])
        self.p_lon, self.p_lat = np.array(p_lon, np.float32), np.array(p_lat, np.float32)

    def probs(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        b = obs.states.shape[0]
        return np.tile(self.p_lon, (b, 1)), np.tile(self.p_lat, (b, 1))

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        p_lon, p_lat = self.probs(obs)
        return np.stack([p_lon @ self._lon, p_lat @ self._lat], axis=1).astype(np.float32)


def _obs(b: int = 3, vx: float = 10.0, gap: float = 20.0) -> Observation:
    """B egos at vx (m/s), a leader ``gap`` m ahead at the same speed."""
    states = np.zeros((b, SCHEMA.window, SCHEMA.n_features), np.float32)
    states[..., SCHEMA.index("vx")] = vx
    gaps = np.full((b, 8), np.nan, np.float32)
    gaps[:, 0] = gap
    closing = np.full((b, 8), np.nan, np.float32)
    closing[:, 0] = 0.0
    return Observation(states=states, gaps=gaps, closing_speeds=closing)


def test_two_constant_accelerations_act_at_their_mean() -> None:
    """+1 and -1 m/s² -> 0 for every ego; +1, +1 and -2.5 -> (1 + 1 - 2.5) / 3 = -1/6."""
    ens = EnsemblePolicy([ConstantAcceleration(1.0), ConstantAcceleration(-1.0)])
    assert isinstance(ens, Policy) and ens.schema == SCHEMA and len(ens) == 2
    a = ens.act(_obs(4))
    assert a.dtype == np.float32 and a.shape == (4, 2)
    assert a.tolist() == [[0.0, 0.0]] * 4
    three = EnsemblePolicy([ConstantAcceleration(1.0), ConstantAcceleration(1.0),
                            ConstantAcceleration(-2.5)])
    assert three.act(_obs(2))[:, 0] == pytest.approx([-1 / 6, -1 / 6])


def test_the_mean_pi_and_its_expected_action() -> None:
    """π (0, .5, .5) and (1, 0, 0) on grid (-1, 0, 1): mean (.5, .25, .25), E[ax] = -0.25,
    the mean of the members' 0.5 and -1; the lateral likewise."""
    ens = EnsemblePolicy([FixedPi([0, .5, .5], [0, 1, 0]), FixedPi([1, 0, 0], [0, 0, 1])])
    p_lon, p_lat = ens.probs(_obs(2))
    assert p_lon.tolist() == [[.5, .25, .25]] * 2 and p_lat.tolist() == [[0, .5, .5]] * 2
    assert ens.act(_obs(2)).tolist() == [[-0.25, 0.25]] * 2


def test_the_lane_change_hazard_wraps_an_ensemble_like_a_member() -> None:
    """On the `driving` state: its ax is the mean π's expected ax (-0.25, as above)."""
    driving = FeatureSchema.named("driving")
    ens = EnsemblePolicy([FixedPi([0, .5, .5], [0, 1, 0], schema=driving),
                          FixedPi([1, 0, 0], [0, 0, 1], schema=driving)])
    states = np.zeros((2, driving.window, driving.n_features), np.float32)
    o = Observation(states, np.full((2, 8), np.nan, np.float32),
                    np.full((2, 8), np.nan, np.float32))
    assert HazardLaneChanges(ens).act(o)[:, 0].tolist() == [-0.25, -0.25]


def test_an_ensemble_of_one_is_its_member_bit_for_bit() -> None:
    torch.manual_seed(0)
    member = DlirlModel(SCHEMA).eval().policy()
    ens = EnsemblePolicy([member])
    rng = np.random.default_rng(0)
    states = rng.normal(0, 1, (64, SCHEMA.window, SCHEMA.n_features)).astype(np.float32)
    states[..., SCHEMA.index("vx")] += 15
    o = Observation(states, _obs(64).gaps, _obs(64).closing_speeds)
    assert np.array_equal(ens.act(o), member.act(o))
    for mine, theirs in zip(ens.probs(o), member.probs(o), strict=True):
        assert np.array_equal(mine, theirs)
    drawn = ens.act(o, stochastic=True, rng=np.random.default_rng(5))
    assert np.array_equal(drawn, member.act(o, stochastic=True, rng=np.random.default_rng(5)))


def test_stochastic_acting_draws_one_member_per_ego_seeded() -> None:
    """Members at +10 and -10 m/s² (noise ±1): each ego's sample is near one of them, both
    occur over 200 egos, and the same rng seed gives the same samples."""
    ens = EnsemblePolicy([ConstantAcceleration(10.0), ConstantAcceleration(-10.0)])
    a = ens.act(_obs(200), stochastic=True, rng=np.random.default_rng(1))
    assert set(np.abs(a[:, 0]).tolist()) <= {9.0, 11.0}
    assert 50 < int((a[:, 0] > 0).sum()) < 150
    b = ens.act(_obs(200), stochastic=True, rng=np.random.default_rng(1))
    assert np.array_equal(a, b)


def test_members_that_cannot_be_averaged_are_refused() -> None:
    with pytest.raises(ConfigError, match="at least one member"):
        EnsemblePolicy([])
    other = FeatureSchema.named("driving")
    with pytest.raises(SchemaError, match="member 1 has state columns"):
        EnsemblePolicy([ConstantAcceleration(1.0), ConstantAcceleration(1.0, other)])
    with pytest.raises(SchemaError, match=r"member 1 has another ax grid \(5 bins, -2 to 2"):
        EnsemblePolicy([FixedPi([0, 1, 0], [0, 1, 0]),
                        FixedPi([0, 0, 1, 0, 0], [0, 1, 0], lon=[-2, -1, 0, 1, 2])])
    with pytest.raises(SchemaError, match="another ay grid"):
        EnsemblePolicy([FixedPi([0, 1, 0], [0, 1, 0]),
                        FixedPi([0, 1, 0], [0, 1, 0], lat=[-1.0, 0.0, 1.0])])
    torch.manual_seed(0)
    drawn = DlirlModel(FeatureSchema.named("driving"),
                       DlirlConfig(lane_change_scale=1.0)).policy()
    with pytest.raises(ConfigError, match="member 0 draws its lane changes"):
        EnsemblePolicy([drawn])
    # a mix of members with and without π acts, but has no π to average
    mixed = EnsemblePolicy([FixedPi([0, 1, 0], [0, 1, 0]), ConstantAcceleration(1.0)])
    assert mixed.act(_obs(1)).tolist() == [[0.5, 0.0]]
    with pytest.raises(ConfigError, match="no π"):
        mixed.probs(_obs(1))
