"""Model selection by driving (dlirl.train.selection): the closed-loop score on hand-built
logs with answers known by hand, and the epoch it makes the trainers choose."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn
from trainkit import idm_samples, split_by_vehicle

from dlirl.errors import ConfigError
from dlirl.features.schema import FeatureSchema
from dlirl.models.checkpoint import load_training_state
from dlirl.models.policy import Observation
from dlirl.sim import ReplayPolicy
from dlirl.train import train_archetype, train_localized
from dlirl.train.loop import fit
from dlirl.train.selection import (
    COLLISION_PENALTY_M,
    CRITERION,
    ClosedLoopValidator,
    epoch_selection,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "sim"))
from simkit import LANE_Y, Track, grid, make_dataset

DT = 0.2
T = grid(10.0)  # 51 frames at 5 Hz: the policy drives frames 4..50 (47 steps)
K = np.arange(1, 48)


def _pairs(gap: float = 30.0):
    """Two lanes, each a leader ``gap`` m (bumper) + 4 m ahead of an ego, all at 20 m/s."""
    tracks = []
    for lead, lane in ((1, 1), (3, 2)):
        y = np.full_like(T, LANE_Y[lane])
        tracks += [Track(lead, T, gap + 4.0 + 20.0 * T, y), Track(lead + 1, T, 20.0 * T, y)]
    return make_dataset(tracks)


EGOS = ["r1/2", "r1/4"]


class ConstantAx:
    """Every ego gets the same ax (lane held)."""

    def __init__(self, ax: float) -> None:
        self.ax, self.schema = ax, FeatureSchema()

    def act(self, obs: Observation, *, stochastic: bool = False, rng=None) -> np.ndarray:
        return np.tile([self.ax, 0.0], (obs.states.shape[0], 1)).astype(np.float32)


@pytest.fixture(scope="module")
def validator() -> ClosedLoopValidator:
    return ClosedLoopValidator(_pairs(), EGOS)


def test_the_log_replayed_scores_zero(validator: ClosedLoopValidator) -> None:
    f = validator.evaluate(ReplayPolicy(FeatureSchema()))
    assert validator.egos == EGOS and validator.usable
    assert f["score"] == 0.0 and f["ade_m"] == 0.0 and f["spacing_rmse_m"] == 0.0
    assert f["at_fault"] == 0


def test_constant_braking_scores_its_displacement(validator: ClosedLoopValidator) -> None:
    # braking at 1 m/s² from the log's 20 m/s: after k steps the ego is behind its log by
    # dt² k (k + 1) / 2 (v_k = 20 - k dt, x_k = x_{k-1} + v_k dt), k = 1..47
    err = DT ** 2 * K * (K + 1) / 2
    f = validator.evaluate(ConstantAx(-1.0))
    assert f["ade_m"] == pytest.approx(err.mean(), rel=1e-6)  # 15.68 m
    assert f["score"] == pytest.approx(err.mean(), rel=1e-6)
    assert f["min_speed_mps"] == pytest.approx(20.0 - 47 * DT * 1.0)
    lon = ClosedLoopValidator(_pairs(), EGOS, longitudinal_only=True)
    g = lon.evaluate(ConstantAx(-1.0))
    assert g["score"] == pytest.approx(np.sqrt(np.mean(err ** 2)), rel=1e-6)  # spacing RMSE
    assert lon(ConstantAx(-1.0)) == g["score"]


def test_an_at_fault_collision_costs_the_penalty(validator: ClosedLoopValidator) -> None:
    # 3 m/s² towards a leader 10 m ahead at the same speed: both egos run into it
    close = ClosedLoopValidator(_pairs(gap=10.0), EGOS)
    f = close.evaluate(ConstantAx(3.0))
    assert f["at_fault"] == 2
    assert f["score"] == pytest.approx(f["ade_m"] + COLLISION_PENALTY_M * 2 / 2)
    assert close.evaluate(ReplayPolicy(FeatureSchema()))["score"] == 0.0


def test_egos_are_a_fixed_seeded_choice_and_capped() -> None:
    ds = _pairs()
    a = ClosedLoopValidator(ds, None, egos=3, seed=0)
    assert len(a.egos) == 3 and set(a.egos) <= {"r1/1", "r1/2", "r1/3", "r1/4"}
    assert ClosedLoopValidator(ds, None, egos=3, seed=0).egos == a.egos
    assert ClosedLoopValidator(ds, None, egos=9).egos == ["r1/1", "r1/2", "r1/3", "r1/4"]


def test_too_few_validation_egos_are_not_usable() -> None:
    one = ClosedLoopValidator(_pairs(), ["r1/2"])
    assert one.egos == ["r1/2"] and not one.usable
    assert epoch_selection(one, None) == (None, True)  # fixed epochs, nothing to select by
    none = ClosedLoopValidator(_pairs(), [])
    assert not none.usable
    with pytest.raises(ConfigError, match="no validation egos"):
        none.evaluate(ReplayPolicy(FeatureSchema()))


# --------------------------------------------------------------------------- the chosen epoch
class BiasModel(nn.Module):
    """One parameter b, the ax of its policy: training moves b, the closed loop sees it."""

    def __init__(self, b: float) -> None:
        super().__init__()
        self.b = nn.Parameter(torch.tensor(b))

    def policy(self) -> ConstantAx:
        return ConstantAx(float(self.b.detach()))


def _fit_bias(start: float, target: float, validator: ClosedLoopValidator, *,
              epochs: int = 5, patience: int = 2) -> tuple[BiasModel, list[dict[str, float]]]:
    model = BiasModel(start)
    criterion, fixed = epoch_selection(validator, model)
    assert not fixed
    history = fit(model, [model.b], 1, lambda idx: ((model.b - target) ** 2, {}),
                  # a validation loss that rises while b nears the target: ignored here
                  lambda: -float((model.b.detach() - start).abs()), epochs=epochs,
                  batch_size=1, lr=0.2, seed=0, patience=patience, checkpoint_dir=None,
                  resume=False, progress=False, identity={}, validate=criterion)
    return model, history


def test_selection_picks_a_later_epoch_while_the_driving_error_falls(
        validator: ClosedLoopValidator) -> None:
    # b goes from -1 m/s² towards 0: every epoch brakes less, so the egos stay nearer their log
    model, history = _fit_bias(-1.0, 0.0, validator)
    scores = [h[CRITERION] for h in history]
    assert len(history) == 5 and all(np.diff(scores) < 0)
    assert [h["val_ade_m"] for h in history] == scores  # the ADE, no collision
    assert validator.evaluate(model.policy())["score"] == pytest.approx(scores[-1])


def test_selection_picks_an_early_epoch_when_the_driving_error_rises(
        validator: ClosedLoopValidator) -> None:
    # b goes from 0 towards -1.5 m/s²: every epoch brakes harder; patience 2 stops at epoch 3
    model, history = _fit_bias(0.0, -1.5, validator)
    scores = [h[CRITERION] for h in history]
    assert len(history) == 3 and all(np.diff(scores) > 0)
    assert validator.evaluate(model.policy())["score"] == pytest.approx(scores[0])


# ------------------------------------------------------------------------------ the trainers
class Falling:
    """A validate whose score falls (or rises) with every epoch; records each epoch's policy
    output on fixed states, to tell which epoch's model the trainer returned."""

    def __init__(self, states: np.ndarray, rising: bool = False) -> None:
        self.states, self.rising, self.seen = states, rising, []

    def __call__(self, policy) -> float:
        obs = Observation(self.states, np.full((len(self.states), 8), np.nan, np.float32),
                          np.full((len(self.states), 8), np.nan, np.float32))
        self.seen.append(policy.act(obs).copy())
        n = len(self.seen)
        return float(n if self.rising else 10 - n)


def _returned(model, f: Falling) -> np.ndarray:
    obs = Observation(f.states, np.full((len(f.states), 8), np.nan, np.float32),
                      np.full((len(f.states), 8), np.nan, np.float32))
    return model.policy().act(obs)


@pytest.fixture(scope="module")
def small_split():
    return split_by_vehicle(idm_samples(30.0, 16, 30, seed=3), 0.25, seed=0)


@pytest.mark.parametrize("rising", [False, True])
def test_localized_keeps_the_epoch_its_validate_chooses(small_split, rising: bool) -> None:
    train, val = small_split
    f = Falling(train.states[:16], rising=rising)
    model = train_localized(train, val, epochs=4, patience=2, seed=0, progress=False,
                            validate=f)
    hist = model.meta["history"]
    best = int(np.argmin([h[CRITERION] for h in hist]))
    assert best == (0 if rising else 3)
    assert len(hist) == (3 if rising else 4)  # rising: stopped after 2 epochs without gain
    np.testing.assert_array_equal(_returned(model, f), f.seen[best])
    assert not np.array_equal(f.seen[0], f.seen[-1])  # the epochs' models do differ


def test_archetype_keeps_a_later_epoch_when_validate_falls(small_split) -> None:
    train, val = small_split
    f = Falling(train.states[:16])
    model = train_archetype(train, val, epochs=3, patience=1, seed=0, progress=False,
                            validate=f)
    assert [h[CRITERION] for h in model.meta["history"]] == [9.0, 8.0, 7.0]
    np.testing.assert_array_equal(_returned(model, f), f.seen[-1])


def test_without_validation_egos_training_runs_every_epoch_and_keeps_the_last(
        small_split, tmp_path: Path) -> None:
    train, val = small_split
    one = ClosedLoopValidator(_pairs(), ["r1/2"])
    model = train_localized(train, val, epochs=3, patience=1, seed=0, progress=False,
                            validate=one, checkpoint_dir=tmp_path)
    hist = model.meta["history"]
    assert [h["epoch"] for h in hist] == [1, 2, 3] and CRITERION not in hist[0]
    tensors, _ = load_training_state(tmp_path / "last")
    for k, v in model.named_parameters():  # (residual_std is set after training)
        torch.testing.assert_close(v, tensors[f"model.{k}"])  # the last epoch's parameters


def test_decision_frames_half_a_step_off_the_grid_keep_their_own_keys(
        validator: ClosedLoopValidator) -> None:
    """At 5 Hz an ego can decide at t = 172.5, 172.7, 172.9 s; rint(t x 5) would give
    862, 864, 864 (halves round to even) and pair one simulated frame with two logged ones."""
    import pandas as pd

    keys = validator._step(pd.DataFrame({"t": [172.5, 172.7, 172.9, 173.1]}))
    assert len(set(keys.tolist())) == 4
    assert np.array_equal(np.diff(keys), [2, 2, 2])  # one decision step = two keys
