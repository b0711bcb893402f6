"""Calibrated IDM baseline: the formula by hand, and both calibrations recovering known parameters."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dlirl.errors import ConfigError, DataFormatError, ModelFileError
from dlirl.features.samples import Samples
from dlirl.features.schema import FeatureSchema
from dlirl.models.idm import (
    IDMParams,
    IDMPolicy,
    calibrate_idm,
    car_following_episodes,
    idm_acceleration,
    load_idm,
    spacing_errors,
    spacing_rmse,
)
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


def test_one_parameter_type_for_the_baseline_and_the_followers() -> None:
    from dlirl.sim import IDMParams as SimIDMParams
    from dlirl.sim.idm import idm_accel

    assert SimIDMParams is IDMParams
    # the followers' numbers of before: T 1.5 s, s0 2 m, a 1 m/s², b 1.5 m/s², delta 4,
    # braking clipped at 9 m/s², v0 floored at 1 m/s, 100 m capture range, 4 per ego
    p = IDMParams()
    assert (p.T, p.s0, p.a_max, p.b, p.delta, p.max_decel) == (1.5, 2.0, 1.0, 1.5, 4.0, 9.0)
    assert (p.v0_min, p.capture_range, p.max_followers) == (1.0, 100.0, 4)
    # v = 20 m/s behind a leader 30 m ahead at the same speed, desired speed 30 m/s:
    # s* = 2 + 20 * 1.5 = 32 m, a = 1 - (20/30)^4 - (32/30)^2 = -0.335305 m/s²
    want = 1.0 - (20 / 30) ** 4 - (32 / 30) ** 2
    v, gap, closing = np.array([20.0]), np.array([30.0]), np.array([0.0])
    assert idm_acceleration(v, gap, closing, IDMParams(v0=30.0))[0] == pytest.approx(want)
    assert idm_accel(v, np.array([30.0]), gap, closing, p)[0] == pytest.approx(want)
    # the followers use their own desired speed, floored at v0_min: 0.5 m/s -> 1 m/s
    slow = idm_accel(np.array([1.0]), np.array([0.5]), np.array([np.nan]), closing, p)
    assert slow[0] == pytest.approx(0.0)
    # and both clip braking at max_decel
    jam = IDMParams(max_decel=4.0)
    assert idm_acceleration(np.array([20.0]), np.array([0.5]), np.array([5.0]), jam)[0] == -4.0


def test_model_file_holds_the_policy_fields_and_old_files_load(tmp_path: Path) -> None:
    import json

    schema = FeatureSchema.make()
    IDMPolicy(IDMParams(v0=25.0, k_p=0.2), schema).save(tmp_path / "idm")
    params = json.loads((tmp_path / "idm" / "model.json").read_text())["params"]
    assert list(params) == ["v0", "T", "s0", "a_max", "b", "delta", "max_decel", "k_p", "k_d"]
    # a file of before (no delta, no max_decel) loads with delta 4 and 9 m/s²
    doc = json.loads((tmp_path / "idm" / "model.json").read_text())
    del doc["params"]["delta"], doc["params"]["max_decel"]
    loaded = load_idm(tmp_path / "idm", doc)
    assert loaded.params == IDMParams(v0=25.0, k_p=0.2)
    # the followers' fields are not the policy's
    doc["params"]["capture_range"] = 50.0
    with pytest.raises(ModelFileError, match="unknown IDM parameter 'capture_range'"):
        load_idm(tmp_path / "idm", doc)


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


# ------------------------------------------------------------- spacing calibration
DT = 0.2


def _leader_speeds(n: int) -> list[np.ndarray]:
    """Stop-and-go, driving away to 33 m/s (free road for the follower), braking hard to 3 m/s."""
    t = np.arange(n) * DT
    return [np.maximum(8.0 + 7.0 * np.sin(2 * np.pi * t / 40.0), 0.0),
            np.clip(10.0 + 1.5 * (t - 20.0), 10.0, 33.0),
            np.clip(25.0 - 3.0 * np.maximum(t - 15.0, 0.0), 3.0, 25.0)]


def _following(truth: IDMParams, *, sigma: float, n: int = 600, seed: int = 1) -> Samples:
    """Followers driven by ``truth`` behind known leaders (three profiles, two starting gaps
    each), integrated as the simulator does (v += a dt, not below 0; x += v dt). Both positions
    are then *measured* with white noise of ``sigma`` m, and speeds, gaps and actions taken from
    the measured positions by the log's differences, as a tracking pipeline would."""
    rng = np.random.default_rng(seed)
    schema = FeatureSchema()
    parts = []
    for tid, (vl, extra) in enumerate((vl, e) for vl in _leader_speeds(n) for e in (0.0, 5.0)):
        v, gap = np.empty(n), np.empty(n)
        v[0], gap[0] = vl[0], truth.s0 + vl[0] * truth.T + extra
        for k in range(n - 1):
            a = idm_acceleration(v[k:k + 1], gap[k:k + 1], v[k:k + 1] - vl[k:k + 1], truth)[0]
            v[k + 1] = max(v[k] + a * DT, 0.0)
            gap[k + 1] = gap[k] + (vl[k + 1] - v[k + 1]) * DT
        xf = np.r_[0.0, np.cumsum(v[1:] * DT)] + rng.normal(0.0, sigma, n)
        xl = np.r_[0.0, np.cumsum(v[1:] * DT)] + gap + rng.normal(0.0, sigma, n)
        vf = np.r_[v[0], np.diff(xf) / DT]
        vlm = np.r_[vl[0], np.diff(xl) / DT]
        parts.append((tid, vf, xl - xf, vf - vlm, np.r_[np.diff(vf) / DT, 0.0]))
    m = n * len(parts)
    states = np.zeros((m, 4, schema.n_features), np.float32)
    gaps = np.full((m, 8), np.nan, np.float32)
    cl = np.full((m, 8), np.nan, np.float32)
    actions = np.zeros((m, 2), np.float32)
    track = np.repeat(np.arange(len(parts)), n)
    for tid, vf, g, c, a in parts:
        sl = slice(tid * n, (tid + 1) * n)
        states[sl, :, schema.index("vx")] = vf[:, None]
        gaps[sl, 0], cl[sl, 0], actions[sl, 0] = g, c, a
    return Samples(schema=schema, states=states, actions=actions, next_states=states,
                   next_actions=actions, has_next=np.ones(m, bool), gaps=gaps, closing_speeds=cl,
                   recording_id=np.array(["r"] * m), track_id=track,
                   frame=np.zeros(m, np.int64), t=np.tile(np.arange(n) * DT, len(parts)))


def test_spacing_calibration_recovers_a_known_idm_where_the_one_step_fit_fails() -> None:
    truth = IDMParams(v0=28.0, T=1.3, s0=2.5, a_max=1.2, b=1.8)
    # 0.1 m of position noise is 0.7 m/s on differenced speeds and ~5 m/s² on actions: the
    # one-step regression chases that noise; the simulated spacing averages it out
    train = _following(truth, sigma=0.1, n=400)
    spacing = calibrate_idm(train, method="spacing")
    one_step = calibrate_idm(train, method="one-step")
    for name in ("v0", "T", "s0", "a_max", "b"):
        assert getattr(spacing.params, name) == pytest.approx(getattr(truth, name), rel=0.10), name
    assert spacing.meta["calibration"] == "spacing" and one_step.meta["calibration"] == "one-step"
    assert spacing.meta["car_following_episodes"] == 6
    assert spacing.meta["spacing_rmse_m"] < 0.5 * one_step.meta["spacing_rmse_m"]
    ep = car_following_episodes(train)
    assert spacing_rmse(ep, spacing.params) == pytest.approx(spacing.meta["spacing_rmse_m"])


def test_noise_free_following_has_zero_spacing_error_under_the_true_model() -> None:
    truth = IDMParams(v0=28.0, T=1.3, s0=2.5, a_max=1.2, b=1.8)
    ep = car_following_episodes(_following(truth, sigma=0.0, n=200))
    assert len(ep) == 6 and int(ep.valid.sum()) == 6 * 200
    assert spacing_rmse(ep, truth) < 1e-6
    # a longer headway falls behind: the simulated gap grows above the logged one
    assert spacing_errors(ep, IDMParams(v0=28.0, T=2.0, s0=2.5, a_max=1.2, b=1.8)).mean() > 0


def test_episodes_end_at_a_new_leader_or_a_missing_one() -> None:
    truth = IDMParams(v0=28.0, T=1.3, s0=2.5, a_max=1.2, b=1.8)
    s = _following(truth, sigma=0.0, n=100).select(np.arange(100))  # one follower
    s.gaps[40:, 0] += 20.0  # a new leader 20 m further at step 40: two episodes of 40 and 60
    s.gaps[90:, 0] = np.nan  # no leader from step 90: the second ends there (50 frames)
    ep = car_following_episodes(s)
    assert ep.valid.sum(axis=1).tolist() == [40, 50]
    # below the minimum length an episode is dropped
    assert len(car_following_episodes(s, min_steps=45)) == 1


def test_spacing_calibration_bad_input_and_saved_method(tmp_path: Path) -> None:
    s = _samples(200, P)  # independent samples: no vehicle has two steps behind one leader
    with pytest.raises(ConfigError, match="unknown value 'closed-loop'"):
        calibrate_idm(s, method="closed-loop")
    with pytest.raises(DataFormatError, match="needs car-following episodes of at least 10"):
        calibrate_idm(s, method="spacing")
    pol = calibrate_idm(_following(P, sigma=0.0, n=100), method="spacing")
    pol.save(tmp_path / "idm")
    import json

    doc = json.loads((tmp_path / "idm" / "model.json").read_text())
    assert doc["kind"] == "idm" and doc["calibration"] == "spacing"
    assert load_idm(tmp_path / "idm", doc).meta["calibration"] == "spacing"
