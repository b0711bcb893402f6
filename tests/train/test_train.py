"""Archetype training, w recalibration (and ablations), resume, the localized baseline."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from dlirl.errors import ConfigError, SchemaError
from dlirl.features.extract import extract_samples
from dlirl.features.samples import Samples
from dlirl.features.schema import FeatureSchema
from dlirl.features.splits import make_split, select_fraction
from dlirl.models.checkpoint import load_model
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.synth import synthesize
from dlirl.synth.preset import load_preset, shift_preferences
from dlirl.testing.train import idm_samples, split_by_vehicle
from dlirl.torchdevice import single_thread
from dlirl.train import one_step_error, recalibrate, train_archetype, train_localized
from dlirl.train.dlirl import dlirl_loss, make_batch

SMALL = DlirlConfig(encoder="small")


@pytest.fixture(scope="module")
def archetype(source_split: tuple[Samples, Samples]) -> DlirlModel:
    """The paper's archetype (learned cumulants, w = 1), with the small encoder for speed."""
    train, val = source_split
    return train_archetype(train, val, cumulants="learned", epochs=6, seed=0, config=SMALL,
                           progress=False)


@pytest.fixture(scope="module")
def state_archetype(source_split: tuple[Samples, Samples]) -> DlirlModel:
    train, val = source_split
    return train_archetype(train.select(np.arange(600)), val.select(np.arange(200)),
                           cumulants="state", epochs=3, seed=0, config=SMALL, progress=False)


def _w_free(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v for k, v in state.items() if not k.endswith(".w")}


def test_w_recalibration_changes_only_w(archetype: DlirlModel) -> None:
    before = copy.deepcopy(archetype.state_dict())
    target = idm_samples(22.0, 10, 40, seed=5)
    r = recalibrate(archetype, target, seed=0)
    assert r.meta["trainable_parameters"] == 24
    for k, v in _w_free(r.state_dict()).items():
        assert torch.equal(v, before[k]), k  # bit for bit
    for k, v in archetype.state_dict().items():
        assert torch.equal(v, before[k]), k  # the archetype itself is untouched
    assert not torch.equal(r.lon.w, archetype.lon.w)
    assert not torch.equal(r.lat.w, archetype.lat.w)


def test_recalibrated_w_beats_direct_deployment_on_a_preference_shift(
        archetype: DlirlModel) -> None:
    """Source drivers want 32 m/s, target drivers 22 m/s (same IDM otherwise): w fitted on 2 %
    of the target vehicles must lower the one-step error on the target's held-out vehicles."""
    target = idm_samples(22.0, 250, 60, seed=11, recording="tgt")
    rest, test = split_by_vehicle(target, 0.2, seed=1)
    keys = np.unique(rest.vehicle_keys())
    few = np.random.default_rng(0).choice(keys, max(1, round(0.02 * len(keys))), replace=False)
    small = rest.select(np.isin(rest.vehicle_keys(), few))
    assert len(np.unique(small.vehicle_keys())) == 4
    direct = one_step_error(archetype, test)["rmse_ax"]
    recal = one_step_error(recalibrate(archetype, small, seed=0), test)["rmse_ax"]
    assert recal < 0.85 * direct, (recal, direct)


def test_prior_keeps_w_near_the_archetype(archetype: DlirlModel) -> None:
    target = idm_samples(22.0, 10, 40, seed=5)
    w0 = archetype.lon.w.detach()
    move = {p: float((recalibrate(archetype, target, prior=p).lon.w.detach() - w0).norm())
            for p in (0.0, 0.03, 1e6)}
    assert move[1e6] < 1e-3 < move[0.03] < move[0.0], move  # an infinite prior: w stays put
    with pytest.raises(ConfigError, match="prior must be 'auto' or a number >= 0"):
        recalibrate(archetype, target, prior=-1.0)


def test_recalibrated_w_beats_direct_deployment_on_a_sumo_preference_shift() -> None:
    """A germany archetype moved to a SUMO culture whose drivers differ only in preference:
    w fitted on 2 % of the target's training vehicles (7), over three draws, lowers the one-step
    action error (RMSE of the (ax, ay) vector) on the target's test split."""
    source = extract_samples(synthesize("germany", 8, 0, progress=False))
    # every driver type calmer: gentler acceleration and braking, longer desired headway,
    # a lower desired speed
    calm = shift_preferences(load_preset("germany"),
                             {"accel": 0.6, "decel": 0.7, "tau": 1.5, "speedFactor": 0.8},
                             name="germany-calm")
    target = extract_samples(synthesize(calm, 16, 1, progress=False))
    ss = make_split(source, test=0.2, val=0.1, seed=0)
    # on one thread, as an experiment's worker trains: the thread count changes the float
    # rounding of training, and so which archetype (and which w) comes out
    with single_thread():
        archetype = train_archetype(ss.samples(source, "train"), ss.samples(source, "val"),
                                    epochs=8, seed=0, progress=False)
    ts = make_split(target, test=0.3, val=0.1, seed=0)
    train, test = ts.samples(target, "train"), ts.samples(target, "test")
    keys = np.unique(train.vehicle_keys())

    def action_error(model: DlirlModel) -> float:
        e = one_step_error(model, test)
        return math.hypot(e["rmse_ax"], e["rmse_ay"])

    direct = action_error(archetype)
    recal = []
    for seed in (0, 1, 2):
        few = train.select(np.isin(train.vehicle_keys(), select_fraction(keys, 0.02, seed)))
        assert len(np.unique(few.vehicle_keys())) == round(0.02 * len(keys)) == 7
        recal.append(action_error(recalibrate(archetype, few, seed=seed)))
    # Better on average, and no draw more than 0.5 % worse: since neighbours beyond the shared
    # 150 m sensing range are absent in the samples too, one draw of 7 vehicles lands 0.16 %
    # above direct. (Before the shared range the paper's plain fit, prior=0, was 4-25 % worse
    # in every draw: BENCHMARKS.md, preference shifts.)
    assert np.mean(recal) < direct, (recal, direct)
    assert max(recal) < 1.005 * direct, (recal, direct)


def test_state_mode_recalibration_changes_only_w(state_archetype: DlirlModel) -> None:
    r = recalibrate(state_archetype, idm_samples(22.0, 5, 30, seed=5))
    assert r.meta["trainable_parameters"] == 24
    for k, v in _w_free(r.state_dict()).items():
        assert torch.equal(v, state_archetype.state_dict()[k]), k
    assert not torch.equal(r.lon.w, state_archetype.lon.w)


def test_ablation_modes_free_more_parameters(archetype: DlirlModel) -> None:
    target = idm_samples(22.0, 10, 30, seed=6)
    head = recalibrate(archetype, target, mode="w+head", epochs=1)
    assert head.meta["trainable_parameters"] == 24 + 2 * (64 * 12 + 12)  # w and Ψ heads
    enc = {k: v for k, v in head.state_dict().items() if "encoder" in k}
    for k, v in enc.items():
        assert torch.equal(v, archetype.state_dict()[k]), k
    full = recalibrate(archetype, target, mode="full", epochs=1)
    assert full.meta["trainable_parameters"] == sum(p.numel() for p in archetype.parameters())
    with pytest.raises(ConfigError, match="mode"):
        recalibrate(archetype, target, mode="everything")


def test_recalibration_refuses_other_schema(archetype: DlirlModel) -> None:
    other = idm_samples(22.0, 3, 10, seed=1, schema=FeatureSchema.make(lane_state=False))
    with pytest.raises(SchemaError):
        recalibrate(archetype, other)


def test_learned_mode_keeps_w_at_one_and_itd_reaches_phi(
        source_split: tuple[Samples, Samples]) -> None:
    train, val = source_split
    small = train.select(np.arange(300))
    m = train_archetype(small, val.select(np.arange(100)), cumulants="learned", epochs=1,
                        config=SMALL, progress=False)
    assert torch.equal(m.lon.w, torch.ones(1, 12)) and torch.equal(m.lat.w, torch.ones(1, 12))
    m.zero_grad()
    loss, parts = dlirl_loss(m, make_batch(m, small))
    loss.backward()
    assert m.lon.phi_head is not None and m.lat.phi_head is not None
    assert float(m.lon.phi_head.weight.grad.abs().sum()) > 0
    assert float(m.lat.phi_head.weight.grad.abs().sum()) > 0
    assert parts["lon_itd"] > 0


def test_state_mode_learns_w(state_archetype: DlirlModel) -> None:
    m = state_archetype
    assert not torch.equal(m.lon.w, torch.ones(1, 12))
    assert m.meta["trainable_parameters"] == sum(p.numel() for p in m.parameters())
    assert m.meta["history"][-1]["val_loss"] < m.meta["history"][0]["val_loss"]


def test_resumed_run_ends_where_an_uninterrupted_one_does(
        tmp_path: Path, source_split: tuple[Samples, Samples]) -> None:
    train, val = source_split
    train, val = train.select(np.arange(600)), val.select(np.arange(150))
    cfg = DlirlConfig(encoder="small")
    kw = {"cumulants": "learned", "seed": 4, "progress": False, "patience": 10, "config": cfg}
    full = train_archetype(train, val, epochs=3, checkpoint_dir=tmp_path / "a", **kw)
    train_archetype(train, val, epochs=1, checkpoint_dir=tmp_path / "b", **kw)  # "interrupted"
    resumed = train_archetype(train, val, epochs=3, checkpoint_dir=tmp_path / "b", resume=True, **kw)
    assert [h["epoch"] for h in resumed.meta["history"]] == [1, 2, 3]
    for k, v in full.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), k
    assert full.meta["history"] == resumed.meta["history"]
    with pytest.raises(ConfigError, match="another run"):
        train_archetype(train, val, epochs=3, checkpoint_dir=tmp_path / "b", resume=True,
                        **{**kw, "seed": 5})


def test_saved_recalibrated_model_reports_24(tmp_path: Path, archetype: DlirlModel) -> None:
    r = recalibrate(archetype, idm_samples(22.0, 5, 20, seed=2), fraction=0.02, culture="toy")
    r.save(tmp_path / "m")
    back = load_model(tmp_path / "m")
    assert back.meta["trainable_parameters"] == 24 and back.meta["fraction"] == 0.02
    assert back.meta["role"] == "recalibrated" and back.meta["culture"] == "toy"


def test_localized_learns_the_target(source_split: tuple[Samples, Samples]) -> None:
    train, val = source_split
    m = train_localized(train, val, epochs=3, seed=0, progress=False)
    err = one_step_error(m, val)
    constant = float(np.sqrt(np.mean((val.actions[:, 0] - train.actions[:, 0].mean()) ** 2)))
    assert err["rmse_ax"] < 0.7 * constant, (err, constant)
    res = float(m.residual_std[0])
    assert 0.0 < res < constant


@pytest.mark.parametrize("cumulants", ["state", "learned"])
def test_one_w_per_driver_group_over_a_shared_psi(cumulants: str) -> None:
    fast = idm_samples(32.0, 10, 30, seed=3, recording="fast")
    slow = idm_samples(20.0, 10, 30, seed=4, recording="slow")
    both = Samples.concat([fast, slow])
    groups = np.r_[np.zeros(len(fast), np.int64), np.ones(len(slow), np.int64)]
    m = train_archetype(both, both.select(np.arange(0, len(both), 5)), cumulants=cumulants,
                        epochs=3, n_groups=2, group_ids=groups, config=SMALL, progress=False)
    assert m.lon.w.shape == (2, 12) and not torch.equal(m.lon.w[0], m.lon.w[1])
    probe = fast.select(np.arange(200))
    a_fast = m.policy(group=0).act(_obs(probe))[:, 0].mean()
    a_slow = m.policy(group=1).act(_obs(probe))[:, 0].mean()
    assert a_fast > a_slow  # the same states: the slow group's w brakes more
    r = recalibrate(m, slow)
    assert r.lon.w.shape == (1, 12) and r.meta["trainable_parameters"] == 24
    with pytest.raises(ConfigError, match="group_ids"):
        train_archetype(both, both, n_groups=2, epochs=1, progress=False)


def _obs(s: Samples):  # type: ignore[no-untyped-def]
    from dlirl.models.policy import Observation

    return Observation(s.states, s.gaps, s.closing_speeds)
