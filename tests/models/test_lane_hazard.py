"""Lane-change starts drawn with the model's hazard (dlirl.models.lane_hazard), on a stand-in
policy whose π is set by hand and on a DlirlModel whose lateral π is uniform (w = 0)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from dlirl.errors import ConfigError
from dlirl.features.schema import FeatureSchema
from dlirl.models.checkpoint import load_policy
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.models.lane_hazard import HazardLaneChanges, fit_hazard_scale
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


def _obs(b: int, vy: float, offset: float = 0.0, ay_prev: float = 0.0) -> Observation:
    states = np.zeros((b, SCHEMA.window, SCHEMA.n_features), np.float32)
    for col, v in (("vy", vy), ("lane_offset", offset), ("ay_prev", ay_prev)):
        states[:, -1, SCHEMA.columns.index(col)] = v
    return Observation(states=states, gaps=np.full((b, 8), np.nan, np.float32),
                       closing_speeds=np.full((b, 8), np.nan, np.float32))


P_LON = np.array([0.0, 0.5, 0.5])  # expected ax 0.5


def test_a_lane_change_in_its_new_lane_takes_the_expected_action() -> None:
    """vy 0.3 m/s to the left, 1 m right of the new lane's centre: crossed, E[ay] = 0.5."""
    pol = HazardLaneChanges(Stand(P_LON, _lat(a0=0.5, p10=0.5)))
    a = pol.act(_obs(3, vy=0.3, offset=-1.0))
    assert a[:, 0].tolist() == [0.5] * 3 and a[:, 1].tolist() == pytest.approx([0.5] * 3)


def test_a_started_lane_change_is_carried_into_the_next_lane() -> None:
    """Not yet across (offset +0.2 m the way it moves), not braked: at least 1 m/s² that way
    below 1 m/s (E[ay] = -0.5 would take it back), at least 0 above; braked: E[ay]."""
    stand = Stand(P_LON, _lat(a0=0.5, m10=0.5))
    pol = HazardLaneChanges(stand)
    assert pol.act(_obs(2, vy=0.3, offset=0.2, ay_prev=1.0))[:, 1].tolist() == [1.0, 1.0]
    assert pol.act(_obs(2, vy=1.2, offset=0.2, ay_prev=0.0))[:, 1].tolist() == [0.0, 0.0]
    # to the right (vy < 0): the mirror image, -1 m/s²
    right = HazardLaneChanges(Stand(P_LON, _lat(a0=0.5, p10=0.5)))
    assert right.act(_obs(2, vy=-0.3, offset=-0.2, ay_prev=-1.0))[:, 1].tolist() == [-1.0, -1.0]
    braked = pol.act(_obs(2, vy=0.3, offset=0.2, ay_prev=-0.5))[:, 1]
    assert braked.tolist() == pytest.approx([-0.5, -0.5])


def test_lane_keeping_holds_the_lane_without_a_start_and_starts_with_certainty() -> None:
    """No lane-change-sized mass (|ay| >= 0.25): ay exactly 0 (not the expected 0.08); all of
    it on -1: ay = -1."""
    keep = HazardLaneChanges(Stand(P_LON, _lat(a0=0.6, p2=0.4))).act(_obs(5, vy=0.0))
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


def test_the_fitted_scale_makes_the_expected_starts_the_logged_ones() -> None:
    """100 states with q = 0.5 and 10 logged starts: 1 / (1 + c) = 0.1, so c = 9; the rarer
    the starts the model predicts (q = 0.01 for the same 10), the smaller c. No start, only
    starts, or no start mass: refused."""
    assert fit_hazard_scale(np.full(100, 0.5), 10) == pytest.approx(9.0, rel=1e-9)
    # q = 0.01: 0.01 / (0.01 + 0.99 c) = 0.1  ->  c = 0.09 / 0.99
    assert fit_hazard_scale(np.full(100, 0.01), 10) == pytest.approx(0.09 / 0.99, rel=1e-9)
    for q, n in ((np.full(100, 0.5), 0), (np.full(100, 0.5), 100), (np.zeros(100), 10)):
        with pytest.raises(ConfigError, match="start"):
            fit_hazard_scale(q, n)


def _uniform_lateral(scale: float | None) -> DlirlModel:
    """A model whose lateral w is 0: π uniform over the 31 bins, q = 26/31 (|ay| >= 0.25)."""
    torch.manual_seed(0)
    model = DlirlModel(SCHEMA, DlirlConfig(lane_change_scale=scale))
    with torch.no_grad():
        model.lat.w.zero_()
    return model.eval()


def test_a_dlirl_policy_with_a_known_hazard_starts_the_expected_number_over_n_steps(
        tmp_path: Path) -> None:
    """Uniform lateral π: q = 26/31; scale 46.8 = 9 · 26/5 gives q' = 26 / (26 + 5 · 46.8) =
    0.1 per lane-keeping step: 20,000 egos-steps start 2,000 ± 4 sd times, the same ones again
    for the same seed, and after a save and load."""
    model = _uniform_lateral(46.8)
    n = 20_000
    ay = model.policy().act(_obs(n, vy=0.0))[:, 1]
    starts = int((ay != 0.0).sum())
    assert abs(starts - 0.1 * n) < 4 * np.sqrt(0.1 * 0.9 * n)
    drawn = np.abs(ay[ay != 0].astype(np.float64))  # from the bins 0.3 ... 1.5 m/s² each way
    assert drawn.min() > 0.29 and np.allclose(drawn * 10, np.round(drawn * 10), atol=1e-4)
    model.save(tmp_path / "m")
    again = load_policy(tmp_path / "m").act(_obs(n, vy=0.0))[:, 1]
    assert np.array_equal(ay, again)
    # without a scale, the expected ay of the uniform π: 0 (not drawn)
    plain = _uniform_lateral(None).policy().act(_obs(4, vy=0.0))[:, 1]
    assert plain.tolist() == pytest.approx([0.0] * 4, abs=1e-6)


def test_a_bad_scale_in_the_config_is_refused_naming_the_key() -> None:
    for bad in (0.0, -2.0, float("inf"), "1"):
        with pytest.raises(ConfigError, match="lane_change_scale"):
            replace(DlirlConfig(), lane_change_scale=bad)  # type: ignore[arg-type]


def test_a_model_file_with_a_bad_scale_is_refused_naming_the_file_and_key(
        tmp_path: Path) -> None:
    import json

    from dlirl.errors import ModelFileError

    _uniform_lateral(2.0).save(tmp_path / "m")
    meta = tmp_path / "m" / "model.json"
    doc = json.loads(meta.read_text())
    assert doc["config"]["lane_change_scale"] == 2.0
    doc["config"]["lane_change_scale"] = -1.0
    meta.write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match=r"model\.json.*lane_change_scale"):
        load_policy(tmp_path / "m")
