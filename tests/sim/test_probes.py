"""Behavioural probes: known drivers read back their known preferences."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dlirl.cli import main
from dlirl.features.schema import DIRECTIONS, FeatureSchema
from dlirl.models.idm import IDMParams, IDMPolicy
from dlirl.models.policy import Observation
from dlirl.sim import ConstantVelocityPolicy
from dlirl.sim.probes import (
    EGO_LENGTH,
    LANE_CHANGE_GAPS,
    START_HEADWAY,
    ProbeReport,
    describe_change,
    free_road,
    headway,
    lane_change,
    probe,
)

IDM = IDMParams(v0=30.0, T=1.5, s0=2.0, a_max=1.0, b=1.5, k_p=0.5, k_d=1.0)


def idm_policy() -> IDMPolicy:
    return IDMPolicy(IDM, FeatureSchema())


def test_idm_settles_at_its_desired_speed_from_every_start() -> None:
    runs = free_road(idm_policy(), (15.0, 27.0, 40.0))
    assert [r["start_speed"] for r in runs] == [15.0, 27.0, 40.0]
    for r in runs:
        assert r["settled"]
        assert r["speed"] == pytest.approx(30.0, abs=0.1)
    rep = probe(idm_policy(), leader_speeds=(15.0,))
    assert rep.free_road_speed == pytest.approx(30.0, abs=0.1) and rep.notes[:1] == [
        "lane change: it changed lanes into none of the platoon gaps, nor with empty adjacent "
        "lanes: no gap acceptance to read"]


def test_idm_equilibrium_gap_behind_a_constant_leader_is_the_closed_form() -> None:
    speeds = (10.0, 15.0, 20.0)
    for r, v in zip(headway(idm_policy(), speeds), speeds, strict=True):
        # a = 0 with dv = 0:  (s0 + v T)^2 / s^2 = 1 - (v / v0)^4
        gap = (IDM.s0 + v * IDM.T) / np.sqrt(1.0 - (v / IDM.v0) ** 4)
        assert r["following"]
        assert r["gap"] == pytest.approx(gap, rel=0.002)
        assert r["headway"] == pytest.approx(gap / v, rel=0.003)


def test_constant_velocity_keeps_its_start_speed_and_headway() -> None:
    cv = ConstantVelocityPolicy()
    assert [r["speed"] for r in free_road(cv, (12.0, 33.0))] == pytest.approx([12.0, 33.0], abs=1e-9)
    for r in headway(cv, (10.0, 20.0)):
        assert r["following"] and r["headway"] == pytest.approx(START_HEADWAY, abs=1e-6)
    rep = probe(cv, free_start_speeds=(12.0, 33.0), leader_speeds=(10.0,), duration=20.0)
    # no one preferred speed: it ends where it started, so there is no free-road speed to read
    assert rep.free_road_spread == pytest.approx(21.0) and rep.free_road_speed is None
    assert any("no one preferred speed" in n for n in rep.notes)


class HardBrake:
    """Asks for -20 m/s² always: the motion limits hold it to the box and to zero speed."""

    schema = FeatureSchema()

    def act(self, obs: Observation, *, stochastic: bool = False, rng: object = None) -> np.ndarray:
        return np.tile([-20.0, 0.0], (obs.states.shape[0], 1))


def test_the_motion_limits_apply_in_the_probes() -> None:
    for r in free_road(HardBrake(), (20.0, 35.0), duration=20.0):
        assert r["speed"] == 0.0  # stops, never reverses


class GapTaker:
    """Moves left once the left gap (front + back bumper gaps + its length) is at least
    ``accept`` m, and keeps moving once it has started (vy > 0); holds its speed."""

    schema = FeatureSchema()

    def __init__(self, accept: float) -> None:
        self.accept = accept
        self._vy = self.schema.index("vy")
        self._lf, self._lb = DIRECTIONS.index("left_front"), DIRECTIONS.index("left_back")

    def act(self, obs: Observation, *, stochastic: bool = False, rng: object = None) -> np.ndarray:
        g = np.nan_to_num(obs.gaps.astype(np.float64), nan=1e9)  # no neighbour = no limit
        room = g[:, self._lf] + g[:, self._lb] + EGO_LENGTH
        go = (room >= self.accept) | (obs.states[:, -1, self._vy] > 0.05)
        return np.stack([np.zeros(len(go)), np.where(go, 0.6, 0.0)], axis=1)


def test_the_accepted_gap_is_the_smallest_platoon_gap_the_driver_takes() -> None:
    runs = lane_change(GapTaker(accept=30.0))
    taken: dict[float | None, bool] = {r["gap"]: r["lane_changes"] > 0 for r in runs}
    expected: dict[float | None, bool] = {g: g >= 30.0 for g in LANE_CHANGE_GAPS}
    expected[None] = True  # empty adjacent lanes
    assert taken == expected
    rep = probe(GapTaker(accept=30.0), free_start_speeds=(20.0,), leader_speeds=(10.0,),
                duration=10.0)
    assert rep.accepted_gap == min(g for g in LANE_CHANGE_GAPS if g >= 30.0)


def test_a_driver_that_never_changes_lanes_has_no_accepted_gap_and_says_why() -> None:
    rep = probe(idm_policy(), free_start_speeds=(25.0,), leader_speeds=(15.0,), duration=20.0)
    assert rep.accepted_gap is None
    assert all(r["lane_changes"] == 0 for r in rep.lane_change)
    assert any("nor with empty adjacent lanes" in n for n in rep.notes)


def _report(speed: float, heads: list[float | None]) -> ProbeReport:
    return ProbeReport(free_road=[], lane_change=[],
                       headway=[{"leader_speed": 10.0 + i, "gap": None, "headway": h,
                                 "following": h is not None} for i, h in enumerate(heads)],
                       free_road_speed=speed, free_road_spread=0.0,
                       time_headway=None, accepted_gap=None)


def test_the_change_in_words() -> None:
    before = _report(30.0, [1.2, 1.4, None])
    after = _report(26.4, [1.6, 1.8, 2.5])  # the third leader: only one follows, not compared
    assert describe_change(before, after) == "prefers 12 % lower speed, keeps 0.4 s longer headways"
    assert describe_change(after, after) == "prefers the same speed, keeps the same headways"


def test_probe_command_prints_the_probes_of_a_model_folder(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    idm_policy().save(tmp_path / "idm")
    assert main(["probe", str(tmp_path / "idm"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["free_road_speed"] == pytest.approx(30.0, abs=0.1)
    v = out["headway"][0]["leader_speed"]
    gap = (IDM.s0 + v * IDM.T) / np.sqrt(1.0 - (v / IDM.v0) ** 4)
    assert out["headway"][0]["headway"] == pytest.approx(gap / v, rel=0.003)
    assert main(["probe", str(tmp_path / "idm")]) == 0
    assert "free-road speed 30.0 m/s" in capsys.readouterr().out


def test_probe_of_a_missing_model_is_one_line(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["probe", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip()
    assert "nope" in err and "\n" not in err


def test_same_policy_same_numbers() -> None:
    a = probe(idm_policy(), free_start_speeds=(20.0,), leader_speeds=(12.0,), duration=10.0)
    b = probe(idm_policy(), free_start_speeds=(20.0,), leader_speeds=(12.0,), duration=10.0)
    assert a.to_json() == b.to_json()
