"""Against copying the previous action: dropout and removal of ax_prev, their sensitivities,
and the flags that select them."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dlirl.cli import main
from dlirl.errors import ConfigError, SchemaError
from dlirl.features.samples import Samples
from dlirl.features.schema import FeatureSchema
from dlirl.models.checkpoint import load_model
from dlirl.testing.train import toy_dataset
from dlirl.train.copycat import PrevActionDropout, sensitivities, without_prev_action
from dlirl.train.dlirl import train_archetype
from dlirl.train.localized import train_localized

CF = FeatureSchema.named("car-following")


def spacing_control(vx: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """The drivers' rule: ax from speed and gap only, towards a gap of 2 m + 1.5 s · vx and a
    speed of 14 m/s (1 m/s slower: +0.16 m/s², unclipped)."""
    return np.clip(0.04 * (gap - 2.0 - 1.5 * vx) + 0.1 * (14.0 - vx), -3.0, 2.0)


def copycat_samples(n: int, seed: int) -> Samples:
    """Car-following samples whose action is ``spacing_control`` of the last frame plus a
    persistent deviation of the driver (unobserved, std 0.6 m/s²); ax_prev is that action
    plus a little noise in every frame (highly autocorrelated, as in real driving), so copying
    it predicts better than knowing the rule."""
    rng = np.random.default_rng(seed)
    vx = rng.uniform(5.0, 30.0, n)
    gap = rng.uniform(5.0, 100.0, n)
    a = spacing_control(vx, gap) + rng.normal(0, 0.6, n)
    w = CF.window
    st = np.zeros((n, w, CF.n_features), np.float32)
    for k in range(w):  # earlier frames: nearly the same situation
        c = {"vx": vx, "ax_prev": a + rng.normal(0, 0.05, n), "gap_front": gap,
             "rel_speed_front": np.zeros(n), "vx_front": vx, "ax_front": np.zeros(n),
             "headway_front": gap / vx, "front_valid": np.ones(n)}
        for name, v in c.items():
            st[:, k, CF.index(name)] = v
    actions = np.stack([a, np.zeros(n)], axis=1).astype(np.float32)
    return Samples(schema=CF, states=st, actions=actions, next_states=st.copy(),
                   next_actions=actions.copy(), has_next=np.zeros(n, bool),
                   gaps=np.full((n, 8), np.nan, np.float32),
                   closing_speeds=np.full((n, 8), np.nan, np.float32),
                   recording_id=np.full(n, "r"), track_id=np.arange(n, dtype=np.int64),
                   frame=np.zeros(n, np.int64), t=np.zeros(n))


@pytest.fixture(scope="module")
def data() -> tuple[Samples, Samples, Samples]:
    return copycat_samples(3000, 0), copycat_samples(300, 1), copycat_samples(1000, 2)


class LinearPolicy:
    """ax = 0.5 ax_prev(last frame) - 0.2 vx + 0.01 gap (last frame), by hand."""

    schema = CF

    def act(self, obs, *, stochastic=False, rng=None):  # type: ignore[no-untyped-def]
        last = obs.states[:, -1].astype(np.float64)
        ax = (0.5 * last[:, CF.index("ax_prev")] - 0.2 * last[:, CF.index("vx")]
              + 0.01 * last[:, CF.index("gap_front")])
        return np.stack([ax, np.zeros_like(ax)], axis=1)


def test_sensitivities_of_a_linear_policy_are_its_coefficients(data) -> None:  # type: ignore[no-untyped-def]
    test = data[2]
    s = sensitivities(LinearPolicy(), test)
    assert s["ax_prev_last"] == pytest.approx(-0.5, abs=1e-9)
    assert s["ax_prev_all"] == pytest.approx(-0.5, abs=1e-9)
    assert s["vx_all"] == pytest.approx(0.2, abs=1e-9)
    gap = test.states[:, -1, CF.index("gap_front")].astype(np.float64)
    assert s["gap_half"] == pytest.approx(-0.01 * gap.mean() / 2, rel=1e-6)


@pytest.mark.parametrize("trainer", ["localized", "archetype"])
def test_without_the_previous_action_the_model_uses_speed_and_gap(data, trainer: str) -> None:  # type: ignore[no-untyped-def]
    train, val, test = data

    def fit(**kw):  # type: ignore[no-untyped-def]
        if trainer == "localized":
            return train_localized(train, val, epochs=8, seed=0, progress=False, **kw).policy()
        return train_archetype(train, val, epochs=4, seed=0, progress=False, **kw).policy()

    plain = sensitivities(fit(), test)
    dropped = sensitivities(fit(drop_prev_action=True), test)
    blanked = sensitivities(fit(ax_prev_dropout=0.5), test)
    # plain cloning copies ax_prev: nearly all of a -1 m/s² change comes through, and halving
    # the gap hardly matters
    assert plain["ax_prev_all"] < -0.7 and abs(plain["gap_half"]) < 0.2
    assert dropped["ax_prev_all"] == 0.0 and dropped["ax_prev_last"] == 0.0
    assert blanked["ax_prev_all"] > plain["ax_prev_all"] + 0.3  # far less copying
    # without it the model follows the rule: halving the gap brakes about as the rule does
    vx, gap = test.states[:, -1, CF.index("vx")], test.states[:, -1, CF.index("gap_front")]
    want = float(spacing_control(vx, gap / 2).mean() - spacing_control(vx, gap).mean())
    assert 1.4 * want < dropped["gap_half"] < 0.6 * want < 0
    assert blanked["gap_half"] < plain["gap_half"] - 0.3
    assert dropped["vx_all"] > plain["vx_all"] + 0.02  # slower: accelerates (also via headway)


def test_dropout_is_seeded_per_epoch_and_blanks_to_the_mean(data) -> None:  # type: ignore[no-untyped-def]
    train = data[0]
    d = PrevActionDropout(0.5, CF, train.states, seed=3)
    d.start_epoch(2)
    rows = d.rows(1000)
    d.start_epoch(2)
    assert np.array_equal(rows.numpy(), d.rows(1000).numpy())
    assert 0.4 < float(rows.float().mean()) < 0.6
    import torch

    x = torch.from_numpy(train.states[:1000])
    out = d.apply(x, rows).numpy()
    i = CF.index("ax_prev")
    mean = float(np.mean(train.states[..., i], dtype=np.float64))
    assert np.allclose(out[rows.numpy()][:, :, i], mean, atol=1e-5)
    assert np.array_equal(out[~rows.numpy()], train.states[:1000][~rows.numpy()])
    others = [k for k in range(CF.n_features) if k != i]
    assert np.array_equal(out[..., others], train.states[:1000][..., others])
    with pytest.raises(ConfigError, match="probability"):
        PrevActionDropout(1.0, CF, train.states, seed=0)
    with pytest.raises(ConfigError, match="needs ax_prev"):
        PrevActionDropout(0.2, CF.without("ax_prev"), train.states[..., 1:], seed=0)


def test_same_seed_same_model_with_dropout(data) -> None:  # type: ignore[no-untyped-def]
    train, val, _ = data
    a, b = (train_localized(train, val, epochs=1, seed=4, progress=False, ax_prev_dropout=0.3)
            for _ in range(2))
    for (k, p), q in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert p.equal(q), k
    assert a.meta["prev_action"] == {"dropout": 0.3, "dropped": False}


def test_state_cumulants_without_the_previous_action_are_refused(data) -> None:  # type: ignore[no-untyped-def]
    train, val, _ = data
    with pytest.raises(ConfigError, match="state cumulants need"):
        train_archetype(without_prev_action(train), val, cumulants="state", epochs=1,
                        progress=False)


def test_flags_reach_the_trainers(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ds = toy_dataset(20, 12, seed=0, desired_speed=30.0, culture="src").write(tmp_path / "src")
    loc = tmp_path / "loc"
    assert main(["train", "localized", str(ds), "--fraction", "1", "--epochs", "1",
                 "--schema", "car-following", "--drop-prev-action", "-o", str(loc),
                 "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["test_error"]["rmse_ax"] > 0  # the test split is evaluated without ax_prev too
    meta = json.loads((loc / "model.json").read_text())
    assert meta["schema"]["columns"] == list(CF.without("ax_prev", "ay_prev").columns)
    assert meta["prev_action"] == {"dropout": 0.0, "dropped": True}
    arch = tmp_path / "arch"
    assert main(["train", "archetype", str(ds), "--epochs", "1", "--schema", "driving",
                 "--ax-prev-dropout", "0.25", "-o", str(arch), "--json"]) == 0
    capsys.readouterr()
    model = load_model(arch, kind="dlirl")
    assert model.schema == FeatureSchema.named("driving")
    assert model.meta["prev_action"] == {"dropout": 0.25, "dropped": False}
    assert main(["train", "localized", str(ds), "--fraction", "1", "--ax-prev-dropout", "1.5",
                 "-o", str(tmp_path / "never")]) == 2
    assert "--ax-prev-dropout must be a probability" in capsys.readouterr().err
    assert main(["train", "localized", str(ds), "--fraction", "1", "--schema", "driving",
                 "--no-lane-state", "-o", str(tmp_path / "never")]) == 2
    assert "--no-lane-state applies to --schema paper only" in capsys.readouterr().err


def test_a_model_without_the_previous_action_takes_full_samples(data) -> None:  # type: ignore[no-untyped-def]
    from dlirl.train.dlirl import one_step_error, recalibrate

    train, val, test = data
    arch = train_archetype(train, val, epochs=1, seed=0, progress=False, drop_prev_action=True)
    assert "ax_prev" not in arch.schema.columns and "ay_prev" not in arch.schema.columns
    model = recalibrate(arch, train.select(np.arange(200)), seed=0)  # full-schema samples
    assert model.schema == arch.schema
    assert 0 < one_step_error(model, test)["rmse_ax"] < 3.0
    other = replace(train.select(np.arange(50)), schema=CF.named("car-following",
                                                                  decision_rate_hz=10.0))
    with pytest.raises(SchemaError, match="decision rate"):  # any other mismatch is refused
        recalibrate(arch, other)
