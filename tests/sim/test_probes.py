"""Behavioural probes: known drivers read back their known preferences."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pandas as pd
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
    log_statistics,
    preset_truth,
    probe,
)
from dlirl.synth.preset import DriverType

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


def test_the_truth_of_a_preset_is_its_cars_preferences_weighted_by_the_driver_mix() -> None:
    from dlirl.synth.preset import load_preset

    t = preset_truth(load_preset("germany"))
    # shares 0.3 / 0.5 / 0.2 of the conservative, moderate, aggressive drivers; limit 36.1 m/s
    assert t.desired_speed == pytest.approx(36.1 * (0.3 * 0.85 + 0.5 * 0.97 + 0.2 * 1.15))
    assert t.tau == pytest.approx(0.3 * 1.8 + 0.5 * 1.5 + 0.2 * 1.1)
    assert (t.accel, t.decel) == pytest.approx((0.3 * 1.2 + 0.5 * 1.6 + 0.2 * 2.3,
                                                0.3 * 2.5 + 0.5 * 3.0 + 0.2 * 3.5))
    slower, longer = preset_truth(load_preset("germany-speedfactor")), preset_truth(
        load_preset("germany-tau"))
    assert slower.desired_speed == pytest.approx(0.8 * t.desired_speed, rel=1e-3)
    assert longer.tau == pytest.approx(1.6 * t.tau, rel=1e-3)
    assert longer.probe_headway > t.probe_headway + 0.6 * t.tau  # the gap grows by >= v 0.6 tau


def test_the_headway_truth_is_what_the_probe_reads_of_that_idm_driver() -> None:
    one = DriverType("only", 1.0, {"speedFactor": 1.0, "tau": IDM.T, "minGap": IDM.s0,
                                   "delta": 4.0, "accel": IDM.a_max, "decel": IDM.b})
    preset = SimpleNamespace(road={"speed_limit": IDM.v0}, drivers=(one,))
    truth = preset_truth(preset)
    read = [r["headway"] for r in headway(idm_policy())]
    assert truth.desired_speed == IDM.v0
    assert truth.probe_headway == pytest.approx(float(np.mean(read)), rel=0.003)
    # behind a leader at or above the desired speed there is nothing to follow
    assert preset_truth(preset, (20.0, 30.0)).probe_headway == pytest.approx(
        (IDM.s0 + 20.0 * IDM.T) / np.sqrt(1.0 - (20.0 / 30.0) ** 4) / 20.0)


def drives(rows: list[tuple[int, int, float, float, float, int, float, float]]) -> pd.DataFrame:
    """A drives table of (rollout, track, t, x, vx, lane, ax, thw) rows, one recording."""
    df = pd.DataFrame(rows, columns=["rollout", "track_id", "t", "x", "vx", "lane_id", "ax",
                                     "thw"])
    return df.assign(recording_id="r", y=0.0, simulated=True)


def test_log_statistics_of_a_drives_table_by_hand() -> None:
    rows = [(0, 1, float(t), 20.0 * t, 20.0, 1 if t < 3 else 2, 0.0, 1.0 + t) for t in range(5)]
    rows += [(0, 2, float(t), 30.0 * t, 30.0, 2, 1.0, np.nan) for t in range(5)]
    s = log_statistics(drives(rows))
    # 80 m + 120 m driven, one lane change; half the frames at ax 0, half at 1
    assert s == pytest.approx({"mean_speed": 25.0, "median_time_headway": 3.0, "std_ax": 0.5,
                               "lane_changes_per_km": 1 / 0.2})
    # a second rollout of track 1 starting back in lane 1 is a new run, not a lane change;
    # frames not simulated are not measured; lane 0 (off the road) is no lane
    again = [(1, 1, float(t), 20.0 * t, 20.0, 1, 0.0, 1.0 + t) for t in range(5)]
    df = drives(rows + again + [(1, 1, 5.0, 100.0, 99.0, 0, 9.0, 99.0),
                                (1, 1, 6.0, 120.0, 20.0, 1, 0.0, 1.0)])
    df.loc[df["vx"] == 99.0, "simulated"] = False
    s2 = log_statistics(df)
    assert s2["lane_changes_per_km"] == pytest.approx(1 / 0.32)  # 200 m + 80 m + 40 m
    assert s2["mean_speed"] == pytest.approx((25.0 * 10 + 20.0 * 6) / 16)


def test_log_statistics_without_frames_are_none() -> None:
    empty = drives([]).astype({"x": float, "vx": float, "ax": float, "thw": float})
    assert set(log_statistics(empty).values()) == {None}
