"""The rollout cumulant mode: Ψ by a rollout of the ego dynamics (dlirl.models.rollout)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dlirl.errors import ConfigError
from dlirl.features.schema import FeatureSchema
from dlirl.models.checkpoint import load_model
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.models.policy import Observation
from dlirl.models.rollout import (
    ROLLOUT_TERMS,
    derived_quantities,
    rollout_psi,
    rollout_scale,
    rollout_steps,
)
from dlirl.sim.probes import free_road
from dlirl.testing.states import (
    SCHEMA,
    assert_recovers,
    fitted_on_own_samples,
    random_states,
    state,
)
from dlirl.train.dlirl import recalibrate


def term(psi: torch.Tensor, name: str) -> float:
    return float(psi[0, 0, ROLLOUT_TERMS.index(name)])


def test_psi_by_hand_two_steps_behind_a_leader() -> None:
    # ego 20 m/s, leader 30 m ahead at 20 m/s, a = 1 m/s² held for 2 steps of 0.2 s, γ = 0.9
    s = state(vx=20.0, gap_front=30.0, vx_front=20.0, front_valid=1.0)
    psi = rollout_psi(s, torch.tensor([1.0]), torch.tensor([0.0]), SCHEMA, gamma=0.9, steps=2)
    # v_1 = 20.2, v_2 = 20.4
    assert term(psi, "vx") == pytest.approx(20.2 + 0.9 * 20.4)
    assert term(psi, "vx2") == pytest.approx(20.2**2 + 0.9 * 20.4**2)
    assert term(psi, "ax2") == pytest.approx(1.0 + 0.9 * 1.0)
    assert term(psi, "jerk_x2") == pytest.approx((1.0 / 0.2) ** 2)  # from ax_prev 0, then none
    # x_1 = 20.2·0.2 = 4.04, x_2 = 4.04 + 4.08; the leader 4 and 8 m: gaps 29.96 and 29.88 m
    assert term(psi, "headway") == pytest.approx(29.96 / 20.2 + 0.9 * 29.88 / 20.4)
    assert term(psi, "headway2") == pytest.approx((29.96 / 20.2) ** 2 + 0.9 * (29.88 / 20.4) ** 2)
    assert term(psi, "risk_front") == pytest.approx(0.2 / 30.16 + 0.9 * 0.4 / 30.28)
    assert term(psi, "closing2") == pytest.approx(0.2**2 + 0.9 * 0.4**2)
    for lat in ("ay2", "jerk_y2", "lane_offset2", "vy2"):
        assert term(psi, lat) == 0.0


def test_psi_braking_to_a_stop_and_no_leader() -> None:
    # 0.1 m/s braking at 1 m/s²: stopped after the first step (effective a = -0.5), then still
    s = state(vx=0.1)
    psi = rollout_psi(s, torch.tensor([-1.0]), torch.tensor([0.0]), SCHEMA, gamma=0.9, steps=2)
    assert term(psi, "vx") == pytest.approx(0.0)
    assert term(psi, "ax2") == pytest.approx(0.25)
    assert term(psi, "jerk_x2") == pytest.approx(2.5**2 + 0.9 * 2.5**2)
    for name in ("headway", "headway2", "risk_front", "closing2"):  # no leader
        assert term(psi, name) == 0.0


def test_psi_lateral_terms() -> None:
    # vy 0.5, offset 0.1, ay = -0.5 held: vy 0.4, 0.3; offset 0.18, 0.24
    s = state(vx=20.0, vy=0.5, lane_offset=0.1)
    psi = rollout_psi(s, torch.tensor([0.0]), torch.tensor([-0.5]), SCHEMA, gamma=0.5, steps=2)
    assert term(psi, "vy2") == pytest.approx(0.4**2 + 0.5 * 0.3**2)
    assert term(psi, "lane_offset2") == pytest.approx(0.18**2 + 0.5 * 0.24**2)
    assert term(psi, "ay2") == pytest.approx(0.25 * 1.5)
    assert term(psi, "jerk_y2") == pytest.approx((0.5 / 0.2) ** 2)


def test_steps_and_schema_checked() -> None:
    assert rollout_steps(3.0, SCHEMA) == 15
    with pytest.raises(ConfigError, match="gap_front"):
        DlirlModel(FeatureSchema.named("paper"), DlirlConfig(cumulants="rollout"))


W_LON = np.array([3.0, -2.0, -1.5, -2.0, 1.0, -1.0, -1.0, -0.5, 0, 0, 0, 0])
W_LAT = np.array([0, 0, 0, 0, 0, 0, 0, 0, -1.5, -1.0, -2.0, -1.0])


def generator(states: torch.Tensor) -> DlirlModel:
    """A rollout model with the known w (W_LON, W_LAT) on the scale of ``states``."""
    model = DlirlModel(SCHEMA, DlirlConfig(cumulants="rollout"))
    model.phi_std.copy_(torch.from_numpy(rollout_scale(*model.raw_psi_grids(states))))
    with torch.no_grad():
        model.lon.w[0] = torch.from_numpy(W_LON)
        model.lat.w[0] = torch.from_numpy(W_LAT)
    return model.eval()


def test_fitted_w_recovers_the_w_that_made_the_data() -> None:
    states = random_states(8_000, seed=1)
    model = generator(states)
    train, fitted = fitted_on_own_samples(model, states, "rollout", np.random.default_rng(2))
    assert torch.allclose(fitted.phi_std, model.phi_std)  # the same data: the same scale
    assert_recovers(fitted.lon.w.detach()[0].numpy(), W_LON)
    assert_recovers(fitted.lat.w.detach()[0].numpy(), W_LAT)
    # recalibrating on the same data from the fit moves w by little; w+head has no head
    rec = recalibrate(fitted, train.select(np.arange(500)), prior=1.0, max_steps=100)
    assert rec.computed and rec.meta["w_posterior"][0]["term"] == "vx"
    with pytest.raises(ConfigError, match="rollout"):
        recalibrate(fitted, train, mode="w+head")


def test_derived_preferred_speed_and_the_speed_it_drives(tmp_path) -> None:
    # raw weights 2·30·c on v and -c on v²: the reward peaks at 30 m/s; comfort keeps a small
    scale = np.ones(12, np.float32)
    scale[[0, 1, 2]] = [10.0, 400.0, 2.0]
    raw = np.zeros(12)
    raw[[0, 1, 2]] = [60.0 * 0.02, -0.02, -0.2]
    w_lon, w_lat = raw * scale, np.zeros(12)
    w_lat[8:] = [-1.0, 0.0, -1.0, -1.0]
    d = derived_quantities(w_lon, w_lat, scale)
    assert d["preferred_speed"] == pytest.approx(30.0)
    assert d["preferred_headway"] is None  # no headway weight: no preferred headway
    assert d["lon_norm"] == pytest.approx(np.linalg.norm(w_lon))
    assert d["lon_direction"]["vx"] == pytest.approx(w_lon[0] / np.linalg.norm(w_lon))
    flipped = w_lon.copy()
    flipped[1] = -flipped[1]  # a positive weight on v²: faster is always better
    assert derived_quantities(flipped, w_lat, scale)["preferred_speed"] is None
    backwards = w_lon.copy()
    backwards[0] = -backwards[0]  # concave, but the maximum at -30 m/s: slower is always better
    assert derived_quantities(backwards, w_lat, scale)["preferred_speed"] is None
    # the model with that w, saved and loaded, drives to 30 m/s alone on the road
    model = DlirlModel(SCHEMA, DlirlConfig(cumulants="rollout"), phi_std=scale)
    with torch.no_grad():
        model.lon.w[0] = torch.from_numpy(w_lon)
        model.lat.w[0] = torch.from_numpy(w_lat)
    model.save(tmp_path / "m")
    loaded = load_model(tmp_path / "m", kind="dlirl")
    obs = Observation(states=random_states(5, seed=3).numpy(),
                      gaps=np.full((5, 8), np.nan, np.float32),
                      closing_speeds=np.full((5, 8), np.nan, np.float32))
    assert np.array_equal(loaded.policy().act(obs), model.policy().act(obs))
    runs = free_road(loaded.policy(), [20.0, 40.0])
    assert [r["speed"] for r in runs] == pytest.approx([30.0, 30.0], abs=0.5)
