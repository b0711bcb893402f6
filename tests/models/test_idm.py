"""Calibrated IDM baseline: the formula by hand, and calibration recovering known parameters."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dlirl.features.samples import Samples
from dlirl.features.schema import FeatureSchema
from dlirl.models.idm import IDMParams, IDMPolicy, calibrate_idm, idm_acceleration, load_idm
from dlirl.models.policy import Observation

P = IDMParams(v0=30.0, T=1.5, s0=2.0, a_max=1.0, b=1.5)


def test_free_road_and_equilibrium_by_hand() -> None:
    nan = np.array([np.nan])
    assert idm_acceleration(np.array([0.0]), nan, nan, P)[0] == pytest.approx(1.0)
    assert idm_acceleration(np.array([30.0]), nan, nan, P)[0] == pytest.approx(0.0)
    # v = 15, gap = s0 + vT = 24.5 m, no closing: a = -(15/30)^4 = -0.0625
    a = idm_acceleration(np.array([15.0]), np.array([24.5]), np.array([0.0]), P)
    assert a[0] == pytest.approx(-0.0625)


def _samples(n: int, params: IDMParams, seed: int = 0) -> Samples:
    rng = np.random.default_rng(seed)
    schema = FeatureSchema()
    states = np.zeros((n, 4, schema.n_features), np.float32)
    v = rng.uniform(0.0, 35.0, n)
    gap = np.where(rng.random(n) < 0.8, rng.uniform(3.0, 120.0, n), np.nan)
    closing = np.where(np.isfinite(gap), rng.normal(0.0, 3.0, n), np.nan)
    states[:, :, schema.index("vx")] = v[:, None]
    gaps = np.full((n, 8), np.nan, np.float32)
    cl = np.full((n, 8), np.nan, np.float32)
    gaps[:, 0], cl[:, 0] = gap, closing
    actions = np.zeros((n, 2), np.float32)
    actions[:, 0] = idm_acceleration(v.astype(np.float32).astype(np.float64),
                                     gaps[:, 0].astype(np.float64), cl[:, 0].astype(np.float64),
                                     params)
    return Samples(schema=schema, states=states, actions=actions, next_states=states,
                   next_actions=actions, has_next=np.ones(n, bool), gaps=gaps,
                   closing_speeds=cl, recording_id=np.array(["r"] * n), track_id=np.arange(n),
                   frame=np.zeros(n, np.int64), t=np.zeros(n))


def test_calibration_recovers_known_parameters() -> None:
    truth = IDMParams(v0=25.0, T=1.2, s0=3.0, a_max=1.4, b=2.0)
    policy = calibrate_idm(_samples(3000, truth))
    for name in ("v0", "T", "s0", "a_max", "b"):
        assert getattr(policy.params, name) == pytest.approx(getattr(truth, name), rel=0.02), name
    assert policy.meta["one_step_rmse_ax"] < 1e-3


def test_policy_acts_on_observations_and_round_trips(tmp_path: Path) -> None:
    s = _samples(50, P)
    policy = IDMPolicy(P, s.schema)
    obs = Observation(states=s.states, gaps=s.gaps, closing_speeds=s.closing_speeds)
    a = policy.act(obs)
    assert a.shape == (50, 2)
    np.testing.assert_allclose(a[:, 0], s.actions[:, 0], atol=1e-5)
    policy.save(tmp_path / "idm")
    import json

    doc = json.loads((tmp_path / "idm" / "model.json").read_text())
    again = load_idm(tmp_path / "idm", doc)
    np.testing.assert_array_equal(again.act(obs), a)
