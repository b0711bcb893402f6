"""Culture profiles of hand-built datasets: lane changes, densities, styles, TTC, headway."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from dlirl.culture.profile import BINS, CultureProfile, profile
from dlirl.culture.schema import PROFILE_SCHEMA, check
from dlirl.errors import DataFormatError
from dlirl.testing.features import constant_accel_track, lane_y, make_dataset


def _lane_changer(n: int = 100):
    frames = np.arange(n)
    y = np.where(frames < n // 2, lane_y(2), lane_y(1))  # one move from lane 2 to lane 1
    return {"frame": frames, "x": 30.0 * frames / 25.0, "y": y, "vy": 0.0, "ay": 0.0}


def test_a_scripted_lane_change_counts_once_and_staying_counts_zero() -> None:
    ds = make_dataset({1: _lane_changer(), 2: constant_accel_track(100, x0=200.0, a=0.0)})
    p = profile(ds)
    assert p.lane_change_frequency == 0.5
    assert p.lane_changes_per_vehicle == 0.5
    # back and forth is two changes but still one trajectory with lane changes
    frames = np.arange(90)
    y = np.where((frames >= 30) & (frames < 60), lane_y(1), lane_y(2))
    p2 = profile(make_dataset({1: {"frame": frames, "x": frames * 1.0, "y": y}}))
    assert (p2.lane_change_frequency, p2.lane_changes_per_vehicle) == (1.0, 2.0)


def test_frames_off_the_lanes_are_not_lane_changes() -> None:
    frames = np.arange(60)
    y = np.where((frames >= 20) & (frames < 40), 3.0, lane_y(1))  # lane 1 -> off road -> lane 1
    p = profile(make_dataset({1: {"frame": frames, "x": frames * 1.0, "y": y}}))
    assert p.lane_change_frequency == 0.0
    assert p.lane_share == {"0": pytest.approx(1 / 3), "1": pytest.approx(2 / 3)}


def test_constant_speed_density_sits_in_one_bin() -> None:
    p = profile(make_dataset({1: constant_accel_track(50, v0=30.2, a=0.0)}))
    d = p.densities["vx"]
    lo, _, width = BINS["vx"]
    k = int((30.2 - lo) // width)
    assert d["density"][k] == pytest.approx(1 / width)
    assert sum(d["density"]) * width == pytest.approx(1.0)
    assert d["mean"] == pytest.approx(30.2)


def test_values_outside_the_bins_are_counted_beside() -> None:
    p = profile(make_dataset({1: constant_accel_track(50, v0=70.0, a=0.0)}))
    assert p.densities["vx"]["above"] == 1.0 and sum(p.densities["vx"]["density"]) == 0.0


def test_driving_styles_split_into_three_equal_groups_with_known_centroids() -> None:
    speeds = [10.0, 11.0, 20.0, 21.0, 30.0, 31.0]
    ds = make_dataset({i + 1: constant_accel_track(30, x0=100.0 * i, v0=v, a=0.0, lane=1 + i % 3)
                       for i, v in enumerate(speeds)})
    st = profile(ds).styles
    c = st["centroids"]
    assert [c[s]["n"] for s in ("conservative", "moderate", "aggressive")] == [2, 2, 2]
    assert c["conservative"]["v"] == pytest.approx(10.5)
    assert c["moderate"]["v"] == pytest.approx(20.5)
    assert c["aggressive"]["v"] == pytest.approx(30.5)
    assert c["aggressive"]["a"] == pytest.approx(0.0, abs=1e-9)
    assert st["points"]["group"] == [0, 0, 1, 1, 2, 2]
    assert st["sigma_v"] == pytest.approx(float(np.std(speeds)))


def test_ttc_and_headway_of_a_follower_closing_in(highway) -> None:
    # follower: gap 20 - 5 t m, closing at 5 m/s, own speed 30 m/s; frames thinned to 5 Hz
    p = profile(highway)
    t = np.arange(0, 4.0, 0.2)
    assert p.ttc_source == "frames"
    assert p.ttc["front"]["mean"] == pytest.approx(float(np.mean(4.0 - t)), abs=1e-6)
    assert p.ttc["back"]["mean"] == pytest.approx(float(np.mean(4.0 - t)), abs=1e-6)
    assert p.ttc["front"]["present_share"] == pytest.approx(1 / 3)
    # the lane-3 car has the follower ahead on its left; nobody is ever alongside
    assert p.ttc["left_front"]["present_share"] == pytest.approx(1 / 3)
    assert p.ttc["left_alongside"]["present_share"] == 0.0 and p.ttc["left_alongside"]["n"] == 0
    assert p.time_headway["mean"] == pytest.approx(float(np.mean((20.0 - 5.0 * t) / 30.0)))


def test_the_papers_averaged_ttc_on_two_cars() -> None:
    frames = np.arange(100)
    t = frames / 25.0
    ds = make_dataset({1: {"frame": frames, "x": 100.0 + 25.0 * t, "lane": 2},
                       2: {"frame": frames, "x": 76.0 + 30.0 * t, "lane": 2}})
    p = profile(ds)
    # x term: centre distance (24 - 5 t) / 5; y term: no lateral relative speed -> TTC_CAP
    ts = np.arange(0, 4.0, 0.2)
    assert p.ttc_paper is not None
    assert p.ttc_paper["mean"] == pytest.approx(float(np.mean(4.8 - ts + 100.0)), abs=1e-6)


def test_only_the_given_vehicles_are_profiled_but_all_are_neighbours(highway) -> None:
    p = profile(highway, vehicles=["r1/2"])
    assert p.n_vehicles == 1 and p.n_rows == 100
    assert p.ttc["front"]["present_share"] == 1.0  # the leader is not profiled but seen
    with pytest.raises(DataFormatError, match="none of the given vehicles"):
        profile(highway, vehicles=["r1/77"])


def test_ttc_columns_of_rollouts_are_used_and_safety_counts_read() -> None:
    ds = make_dataset({1: constant_accel_track(20, frame_rate=5.0)}, frame_rate=5.0)
    for d in ("front", "back", "left_front", "left_alongside", "left_back", "right_front",
              "right_alongside", "right_back"):
        ds.tracks[f"ttc_{d}"] = -1.0
    ds.tracks["ttc_front"] = 7.5
    ds = replace(ds, meta=replace(ds.meta, extra={"totals": {"collisions": 1,
                                                             "collision_rate": 0.25}}))
    p = profile(ds)
    assert p.ttc_source == "columns" and p.ttc_paper is None
    assert p.ttc["front"]["mean"] == 7.5 and p.ttc["front"]["present_share"] == 1.0
    assert p.safety == {"collisions": 1, "collision_rate": 0.25}


def test_at_the_decision_rate_the_acceleration_is_the_action() -> None:
    ds = make_dataset({1: constant_accel_track(100, a=1.0)})
    p = profile(ds, rate_hz=5.0)
    assert p.rate_hz == 5.0 and p.n_rows == 20
    assert p.densities["ax"]["mean"] == pytest.approx(1.0)
    assert p.densities["vx"]["n"] == 20


def test_json_round_trip_and_schema(tmp_path, highway) -> None:
    p = profile(highway)
    doc = json.loads(json.dumps(p.to_json()))
    check(doc, PROFILE_SCHEMA, what="profile")
    p.save(tmp_path / "p.json")
    assert CultureProfile.load(tmp_path / "p.json") == p
    del doc["styles"]
    with pytest.raises(DataFormatError, match="'styles' is a required property"):
        CultureProfile.from_json(doc)
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(DataFormatError, match=r"bad\.json"):
        CultureProfile.load(tmp_path / "bad.json")
