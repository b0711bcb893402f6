"""The localized LSTM with an IDM prior (dlirl.models.idm_residual): with a zero residual it
drives as the IDM, it saves and loads with its IDM, and on IDM-driven data it learns almost no
residual."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from dlirl.cli import main
from dlirl.data.dataset import RecordingMeta
from dlirl.errors import ConfigError, ModelFileError
from dlirl.features.extract import extract_samples
from dlirl.features.samples import Samples
from dlirl.features.schema import DIRECTIONS, GAP_MAX, FeatureSchema
from dlirl.models.checkpoint import load_model
from dlirl.models.idm import IDMParams, IDMPolicy
from dlirl.models.idm_residual import prior_params
from dlirl.models.localized import LocalizedConfig, LocalizedModel
from dlirl.models.policy import Observation
from dlirl.testing import canonical
from dlirl.train.localized import train_localized

CF = FeatureSchema.named("car-following")
#: a_max 1 and b 1, so that sqrt(a_max b) = 1 in the hand computations.
HAND = IDMParams(v0=30.0, T=1.5, s0=2.0, a_max=1.0, b=1.0)


def zero_residual(params: IDMParams, schema: FeatureSchema = CF) -> LocalizedModel:
    """A localized model with the IDM prior whose network outputs exactly 0 m/s²."""
    model = LocalizedModel(schema, LocalizedConfig(hidden=4, prior="idm",
                                                   idm=prior_params(params)))
    with torch.no_grad():
        model.head.weight.zero_()
        model.head.bias.zero_()
    return model.eval()


def cf_states(v: list[float], gap: list[float], closing: list[float]) -> np.ndarray:
    """Car-following states [N, 4, F] at constant values; gap NaN = no leader (as the
    features write it: gap GAP_MAX, closing 0, valid 0)."""
    n = len(v)
    st = np.zeros((n, CF.window, CF.n_features), np.float32)
    g = np.asarray(gap, np.float64)
    has = np.isfinite(g)
    st[..., CF.index("vx")] = np.asarray(v)[:, None]
    st[..., CF.index("gap_front")] = np.where(has, g, GAP_MAX)[:, None]
    st[..., CF.index("rel_speed_front")] = np.where(has, closing, 0.0)[:, None]
    st[..., CF.index("vx_front")] = (np.asarray(v) - np.where(has, closing, 0.0))[:, None]
    st[..., CF.index("front_valid")] = has.astype(np.float32)[:, None]
    return st


def test_zero_residual_is_the_idm_on_hand_computed_states() -> None:
    # v 20 m/s, gap 20 m closing at 5 m/s: s* = 2 + 20·1.5 + 20·5 / (2·1) = 82 m,
    # a = 1 · (1 - (20/30)^4 - (82/20)^2) = 1 - 0.19753 - 16.81 = -16.0075, clipped to -9;
    # v 10, gap 40, closing 0: s* = 2 + 15 = 17, a = 1 - (1/3)^4 - (17/40)^2 = 0.80703;
    # v 15, gap 50, opening at 2 m/s: s* = 2 + 22.5 - 15 = 9.5, a = 1 - 1/16 - 0.0361 = 0.9014;
    # v 24 on a free road: a = 1 - 0.8^4 = 0.5904.
    want = [-9.0, 1 - (1 / 3) ** 4 - (17 / 40) ** 2, 1 - 0.5**4 - (9.5 / 50) ** 2, 1 - 0.8**4]
    states = cf_states([20.0, 10.0, 15.0, 24.0], [20.0, 40.0, 50.0, np.nan], [5.0, 0.0, -2.0, 0.0])
    model = zero_residual(HAND)
    obs = Observation(states=states, gaps=np.full((4, 8), np.nan, np.float32),
                      closing_speeds=np.full((4, 8), np.nan, np.float32))
    obs.gaps[:3, 0] = [20.0, 40.0, 50.0]
    obs.closing_speeds[:3, 0] = [5.0, 0.0, -2.0]
    a = model.policy().act(obs)
    np.testing.assert_allclose(a[:, 0], want, atol=1e-4)
    np.testing.assert_array_equal(a[:, 1], 0.0)  # no lateral prior
    # the IDM baseline agrees on the same observations (it reads the gap from the observation)
    np.testing.assert_allclose(a[:, 0], IDMPolicy(HAND, CF).act(obs)[:, 0], atol=1e-4)


def test_a_residual_adds_to_the_idm() -> None:
    model = zero_residual(HAND)
    with torch.no_grad():
        model.head.bias.copy_(torch.tensor([1.0, 0.0]))  # +1 standardised = +action_std
        model.action_std.fill_(0.25)
    states = cf_states([10.0], [40.0], [0.0])
    ax = model(torch.from_numpy(states))[0, 0].item()
    assert ax == pytest.approx(1 - (1 / 3) ** 4 - (17 / 40) ** 2 + 0.25, abs=1e-5)


def test_the_idm_prior_needs_the_front_gap() -> None:
    paper = FeatureSchema.named("paper")
    with pytest.raises(ConfigError, match=r"prior .idm. needs the front gap.*paper") as exc:
        LocalizedModel(paper, LocalizedConfig(prior="idm", idm=prior_params(HAND)))
    assert "\n" not in str(exc.value)
    with pytest.raises(ConfigError, match="idm must be an object"):
        LocalizedConfig(prior="idm")
    with pytest.raises(ConfigError, match=r"idm\.T must be a finite number in"):
        LocalizedConfig(prior="idm", idm={**prior_params(HAND), "T": -1.0})
    with pytest.raises(ConfigError, match="prior must be one of"):
        LocalizedConfig(prior="gipps")


def test_save_and_load_keep_the_idm(tmp_path: Path) -> None:
    model = zero_residual(IDMParams(v0=25.0, T=1.2, s0=3.0, a_max=1.4, b=2.1))
    with torch.no_grad():
        model.head.bias.copy_(torch.tensor([0.3, -0.2]))
    model.save(tmp_path / "m")
    doc = json.loads((tmp_path / "m" / "model.json").read_text())
    assert doc["kind"] == "localized"
    assert doc["config"]["prior"] == "idm"
    assert doc["config"]["idm"]["T"] == 1.2 and doc["config"]["idm"]["b"] == 2.1
    back = load_model(tmp_path / "m")
    assert isinstance(back, LocalizedModel) and back.config == model.config
    x = torch.from_numpy(cf_states([20.0, 12.0], [25.0, np.nan], [1.0, 0.0]))
    torch.testing.assert_close(back(x), model(x), rtol=0, atol=0)
    # a bad IDM parameter, or the prior on a state without the front gap: one line naming
    # model.json
    doc["config"]["idm"]["T"] = 99.0
    (tmp_path / "m" / "model.json").write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match=r"model\.json: bad config \(idm\.T must be"):
        load_model(tmp_path / "m")
    doc["config"]["idm"]["T"] = 1.2
    doc["schema"] = FeatureSchema.named("paper").to_json()
    (tmp_path / "m" / "model.json").write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match=r"model\.json: prior 'idm' needs the front gap"):
        load_model(tmp_path / "m")
    # an old plain model.json (no prior keys) still loads as the plain LSTM
    plain = LocalizedModel(CF, LocalizedConfig(hidden=4))
    plain.save(tmp_path / "p")
    d = json.loads((tmp_path / "p" / "model.json").read_text())
    assert d["config"] == {"hidden": 4, "prior": "none", "idm": None}
    assert load_model(tmp_path / "p").prior is None


TRUE = IDMParams(v0=28.0, T=1.3, s0=2.5, a_max=1.2, b=1.8)


NOISE = 0.1  # m/s², the followers' own noise on TRUE's acceleration


def idm_platoons(n_platoons: int = 8, seconds: float = 60.0, seed: int = 0) -> Samples:
    """Car-following samples of followers driven by the IDM TRUE plus N(0, NOISE) at 5 Hz (the
    simulator's integrator: v += a·dt, x += v·dt) behind leaders whose speed varies smoothly;
    platoons of a leader and two followers, 3 km apart."""
    rng = np.random.default_rng(seed)
    dt, n = 0.2, round(seconds * 5) + 1
    t = np.arange(n) * dt
    rows = []
    for p in range(n_platoons):
        base, amp, period = rng.uniform(12, 24), rng.uniform(2, 5), rng.uniform(15, 40)
        v_lead = base + amp * np.sin(2 * np.pi * t / period + rng.uniform(0, 6))
        x_lead = 100.0 + 3000.0 * p + np.cumsum(np.r_[0.0, v_lead[1:]]) * dt
        tracks = [(x_lead, v_lead)]
        for _ in range(2):
            xl, vl = tracks[-1]
            x, v = np.empty(n), np.empty(n)
            v[0] = vl[0] + rng.uniform(-2, 2)
            x[0] = xl[0] - 4.5 - rng.uniform(15, 40)
            for k in range(n - 1):
                a = _idm(v[k], xl[k] - x[k] - 4.5, v[k] - vl[k]) + rng.normal(0, NOISE)
                v[k + 1] = max(v[k] + a * dt, 0.0)
                x[k + 1] = x[k] + v[k + 1] * dt
            tracks.append((x, v))
        for i, (x, v) in enumerate(tracks):
            rows.append(pd.DataFrame({
                "recording_id": "r1", "track_id": 10 * p + i + 1, "frame": np.arange(n),
                "t": t, "x": x, "y": 1.875, "vx": v, "vy": 0.0,
                "ax": np.r_[np.diff(v) / dt, 0.0], "ay": 0.0, "length": 4.5, "width": 1.8,
                "lane_id": 1, "vehicle_class": "car"}))
    ds = canonical(pd.concat(rows, ignore_index=True), {"r1": RecordingMeta(
        frame_rate=5.0, lane_boundaries=(3.75, 0.0), road_length=3000.0 * n_platoons + 2000.0)},
        culture="idmland")
    return extract_samples(ds, CF)


def _idm(v: float, gap: float, closing: float) -> float:
    from dlirl.models.idm import idm_acceleration

    return float(idm_acceleration(np.array([v]), np.array([gap]), np.array([closing]), TRUE)[0])


def test_on_idm_driven_data_the_residual_is_small() -> None:
    s = idm_platoons(6, 40.0)
    led = np.isfinite(s.gaps[:, 0])
    assert led.mean() > 0.6  # the followers, with their leaders in the state
    s = s.select(led)  # the followers alone: every action is the IDM's plus noise
    keys = s.vehicle_keys()
    val_keys = np.unique(keys)[::4]
    train, val = s.select(~np.isin(keys, val_keys)), s.select(np.isin(keys, val_keys))
    model = train_localized(train, val, epochs=3, seed=0, progress=False, prior="idm")
    assert model.meta["prior"]["calibration"] in ("one-step", "spacing")
    x = torch.from_numpy(val.states)
    with torch.no_grad():
        residual = (model(x) - model.prior_action(x))[:, 0].numpy()
        prior = model.prior_action(x)[:, 0].numpy()
    target = val.actions[:, 0]
    true = IDMPolicy(TRUE, CF).act(Observation(val.states, val.gaps, val.closing_speeds))[:, 0]
    assert true.std() > 5 * NOISE  # the followers do accelerate and brake
    # the calibrated prior acts as the IDM that drove (its s0 is barely identified at these
    # gaps, so compare the accelerations, not the parameters)
    assert np.sqrt(np.mean((prior - true) ** 2)) < 0.3 * NOISE
    # the network learns about nothing on top: well below the noise it was trained on (which
    # it cannot predict), and the model's error is that noise
    assert np.sqrt(np.mean(residual**2)) < 0.5 * NOISE
    assert np.sqrt(np.mean((prior + residual - target) ** 2)) < 1.3 * NOISE


def test_train_localized_prior_idm_needs_the_front_gap() -> None:
    paper = FeatureSchema.named("paper")
    n = 40
    z = np.zeros((n, paper.window, paper.n_features), np.float32)
    s = Samples(schema=paper, states=z, actions=np.zeros((n, 2), np.float32), next_states=z,
                next_actions=np.zeros((n, 2), np.float32), has_next=np.ones(n, bool),
                gaps=np.full((n, len(DIRECTIONS)), np.nan, np.float32),
                closing_speeds=np.full((n, len(DIRECTIONS)), np.nan, np.float32),
                recording_id=np.full(n, "r"), track_id=np.arange(n, dtype=np.int64),
                frame=np.zeros(n, np.int64), t=np.zeros(n))
    with pytest.raises(ConfigError, match="prior 'idm' needs the front gap"):
        train_localized(s, s, epochs=1, progress=False, prior="idm")


def test_cli_prior_idm(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from dlirl.testing.train import toy_dataset

    data = toy_dataset(8, 8, seed=0).write(tmp_path / "d")
    rc = main(["train", "localized", str(data), "--fraction", "1", "--prior", "idm",
               "-o", str(tmp_path / "m")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "prior 'idm' needs the front gap" in err and "\n" not in err
    assert not (tmp_path / "m").exists()
    rc = main(["train", "localized", str(data), "--fraction", "1", "--prior", "idm",
               "--schema", "car-following", "--recovery", "none", "--selection", "loss",
               "--epochs", "1", "-o", str(tmp_path / "m"), "--json"])
    assert rc == 0
    doc = json.loads((tmp_path / "m" / "model.json").read_text())
    # free-road drivers only (no leader in range): the one-step fit is the prior
    assert doc["config"]["prior"] == "idm" and doc["prior"]["calibration"] == "one-step"
    assert 28.0 < doc["config"]["idm"]["v0"] < 36.0  # desired speeds 30 ± 2 m/s
