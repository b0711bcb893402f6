"""The idm cumulant mode: Ψ = the action times the IDM's terms (dlirl.models.idm_cumulants)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dlirl.errors import ConfigError
from dlirl.features.schema import FeatureSchema
from dlirl.models.checkpoint import load_model
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.models.idm_cumulants import IDM_TERMS, derived_quantities, idm_grids, idm_weights
from dlirl.models.rollout import rollout_scale
from dlirl.sim.probes import free_road
from dlirl.testing.states import (
    SCHEMA,
    assert_recovers,
    fitted_on_own_samples,
    random_states,
    sampled_samples,
    state,
)
from dlirl.train.dlirl import recalibrate

#: The IDM of the tests: A 1.2 m/s², B 2.5 m/s², v0 30 m/s, T 1.5 s, s0 3 m, action sd 0.5.
IDM = {"a_max": 1.2, "b": 2.5, "v0": 30.0, "t": 1.5, "s0": 3.0}
PRECISION = 4.0


def test_psi_by_hand_behind_a_closing_leader() -> None:
    # ego 20 m/s, leader 30 m ahead at 18 m/s (closing at 2 m/s), action 1 m/s² on the lon grid
    s = state(vx=20.0, gap_front=30.0, vx_front=18.0, front_valid=1.0, vy=0.3,
              lane_offset=-0.2, ay_prev=0.1)
    lon, lat = idm_grids(s, torch.tensor([1.0, -2.0]), torch.tensor([0.5]), SCHEMA)
    want = [1.0, 1.0, 20.0**4, 1 / 900, 20 / 900, 400 / 900, 800 / 900, 1600 / 900]
    assert lon[0, 0, :8].tolist() == pytest.approx(want)
    assert lon[0, 1, :8].tolist() == pytest.approx([4.0] + [-2.0 * x for x in want[1:]])
    assert lon[0, :, 8:].abs().sum() == 0  # the longitudinal action moves no lateral term
    assert lat[0, 0, 8:].tolist() == pytest.approx([0.25, -0.1, 0.15, 0.05])
    assert lat[0, 0, :8].abs().sum() == 0
    # no leader: the gap terms vanish, the free-road ones stay
    lon, _ = idm_grids(state(vx=20.0, gap_front=30.0), torch.tensor([1.0]),
                       torch.tensor([0.0]), SCHEMA)
    assert lon[0, 0, :8].tolist() == pytest.approx([1.0, 1.0, 20.0**4, 0, 0, 0, 0, 0])


def test_schema_checked_and_terms_named() -> None:
    assert len(IDM_TERMS) == 12
    with pytest.raises(ConfigError, match="gap_front"):
        DlirlModel(FeatureSchema.named("paper"), DlirlConfig(cumulants="idm"))


def generator(states: torch.Tensor) -> DlirlModel:
    """An idm model whose w is the test IDM (lateral: a damped lane keeper)."""
    model = DlirlModel(SCHEMA, DlirlConfig(cumulants="idm"))
    scale = torch.from_numpy(rollout_scale(*model.raw_psi_grids(states)))
    model.phi_std.copy_(scale)
    raw = np.zeros(12)
    raw[:8] = idm_weights(**IDM, precision=PRECISION)
    raw[8:] = [-2.0, -2.0 * 1.0, -2.0 * 1.5, 0.0]  # ay ~ N(-offset - 1.5 vy, 0.5²)
    with torch.no_grad():
        w = torch.from_numpy(raw) * scale.double()
        model.lon.w[0] = w
        model.lat.w[0] = w
    return model.eval()


def test_the_expected_action_is_the_idm_and_w_reads_as_its_parameters(tmp_path) -> None:
    states = random_states(2_000, seed=1)
    model = generator(states)
    # 20 m/s, 30 m behind a leader at 18 m/s: s* = 3 + 30 + 40 / (2√3) = 44.55 m, so the IDM
    # says 1.2 (1 - (20/30)⁴ - (44.55/30)²) = -1.683 m/s²; the left-out cross term adds
    # 2·1.2·3·20·2 / (2√3·900) = +0.092
    s = state(vx=20.0, gap_front=30.0, vx_front=18.0, front_valid=1.0)
    with torch.no_grad():
        ax = float(model.expected_action(s.float())[0, 0])
    assert ax == pytest.approx(-1.683 + 0.092, abs=0.02)
    # alone at 15 m/s: 1.2 (1 - (15/30)⁴) = 1.125 m/s²
    with torch.no_grad():
        ax = float(model.expected_action(state(vx=15.0).float())[0, 0])
    assert ax == pytest.approx(1.125, abs=0.02)
    d = model.derived_quantities()
    assert d is not None
    assert d["preferred_speed"] == pytest.approx(30.0)
    assert d["preferred_headway"] == pytest.approx(1.5)
    assert d["standstill_gap"] == pytest.approx(3.0)
    assert d["max_acceleration"] == pytest.approx(1.2)
    assert d["comfortable_deceleration"] == pytest.approx(2.5)
    assert d["action_sd"] == pytest.approx(0.5)
    # saved and loaded, it drives to its v0 alone on the road, from below and from above
    model.save(tmp_path / "m")
    loaded = load_model(tmp_path / "m", kind="dlirl")
    runs = free_road(loaded.policy(), [20.0, 36.0], duration=120.0)
    assert [r["speed"] for r in runs] == pytest.approx([30.0, 30.0], abs=0.3)


def test_no_such_idm_where_a_weight_has_the_wrong_sign() -> None:
    scale = np.ones(12)
    raw = np.zeros(12)
    raw[:8] = idm_weights(**IDM, precision=PRECISION)
    raw[2] = -raw[2]  # a reward for speed that grows with v⁴: no desired speed
    raw[5] = -raw[5]  # closer is better: no time headway
    d = derived_quantities(raw, np.zeros(12), scale)
    assert d["preferred_speed"] is None and d["preferred_headway"] is None
    assert d["standstill_gap"] == pytest.approx(3.0)


def test_fitted_and_recalibrated_w_recover_the_idm_that_made_the_data() -> None:
    states = random_states(8_000, seed=1)
    model = generator(states)
    rng = np.random.default_rng(2)
    _, fitted = fitted_on_own_samples(model, states, "idm", rng)
    want = model.lon.w.detach()[0].double().numpy()
    assert_recovers(fitted.lon.w.detach()[0].double().numpy()[:8], want[:8])
    assert_recovers(fitted.lat.w.detach()[0].double().numpy()[8:], want[8:])
    d = fitted.derived_quantities()
    assert d is not None
    assert d["preferred_speed"] == pytest.approx(30.0, rel=0.05)
    assert d["preferred_headway"] == pytest.approx(1.5, rel=0.1)
    # a target with a slower culture (v0 24 m/s): w-only recalibration reads it off its logs
    slow = generator(states)
    raw = idm_weights(**{**IDM, "v0": 24.0}, precision=PRECISION)
    with torch.no_grad():
        slow.lon.w[0, :8] = torch.from_numpy(raw) * slow.phi_std.double()[:8]
    target = sampled_samples(slow, states, rng)
    rec = recalibrate(fitted, target.select(np.arange(2_000)), prior=0.0)
    rd = rec.derived_quantities()
    assert rd is not None and rd["preferred_speed"] == pytest.approx(24.0, rel=0.05)
    assert rec.meta["w_posterior"][0]["term"] == "ax2"
    changed = [n for n, p in rec.state_dict().items()
               if not torch.equal(p, fitted.state_dict()[n])]
    assert sorted(changed) == ["lat.w", "lon.w"]  # w-only: nothing else moved
    assert math.isfinite(rd["preferred_headway"])


def test_every_cumulant_mode_of_the_model_is_one_an_experiment_can_name() -> None:
    # the experiment config's Literal and the CLI choices derive from one list; the model's
    # modes must be the same, or a mode would be trainable but not configurable
    from typing import get_args

    from dlirl.experiments.config import Cumulants
    from dlirl.models.dlirl import CUMULANT_MODES

    assert tuple(get_args(Cumulants)) == CUMULANT_MODES
    with pytest.raises(ConfigError, match="cumulants"):
        DlirlConfig(cumulants="idm-like")
