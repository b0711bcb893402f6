"""compute_state on hand-built scenes: neighbours, bumper gaps, TTC conventions, lane state."""

from __future__ import annotations

import numpy as np
import pytest

from dlirl.features.schema import (
    DIRECTIONS,
    GAP_MAX,
    HEADWAY_MAX,
    TTC_ABSENT,
    TTC_CAP,
    FeatureSchema,
)
from dlirl.features.state import SENSING_RANGE, compute_state, neighbour_rows, world_from_rows
from dlirl.testing.features import lane_y, make_world

SCHEMA = FeatureSchema()
D = {d: i for i, d in enumerate(DIRECTIONS)}


def ttc(frame, i: int, d: str) -> float:
    return float(frame.values[i, SCHEMA.index(f"ttc_{d}")])


def test_follower_20m_behind_closing_at_5ms_has_ttc_4s_both_ways() -> None:
    # leader centre 100 (rear bumper 98); follower front bumper 78 -> centre 76: gap 20 m
    w = make_world([{"x": 100.0, "vx": 25.0, "lane": 2}, {"x": 76.0, "vx": 30.0, "lane": 2}])
    f = compute_state(w, SCHEMA)
    assert f.gaps[1, D["front"]] == pytest.approx(20.0)
    assert f.closing_speeds[1, D["front"]] == pytest.approx(5.0)
    assert ttc(f, 1, "front") == pytest.approx(4.0)
    assert ttc(f, 0, "back") == pytest.approx(4.0)
    assert ttc(f, 0, "front") == TTC_ABSENT and ttc(f, 1, "back") == TTC_ABSENT


def test_no_neighbour_on_the_left_gives_minus_one_in_the_three_left_slots() -> None:
    # ego in lane 2, lane 1 empty; a car in lane 3 beside it
    w = make_world([{"x": 50.0, "lane": 2}, {"x": 50.0, "lane": 3}])
    f = compute_state(w, SCHEMA)
    for d in ("left_front", "left_alongside", "left_back"):
        assert ttc(f, 0, d) == TTC_ABSENT
        assert np.isnan(f.gaps[0, D[d]])
    assert ttc(f, 0, "right_alongside") == TTC_CAP  # present, not closing laterally
    # the leftmost lane has no left lane at all, even with traffic to its right
    f = compute_state(make_world([{"x": 50.0, "lane": 1}, {"x": 50.0, "lane": 2}]), SCHEMA)
    assert all(ttc(f, 0, d) == TTC_ABSENT for d in ("left_front", "left_alongside", "left_back"))
    assert ttc(f, 0, "right_alongside") == TTC_CAP


def test_left_lane_front_alongside_back_are_found_with_bumper_gaps() -> None:
    ego = {"id": 10, "x": 50.0, "vx": 30.0, "lane": 2}
    lf = {"id": 11, "x": 62.0, "vx": 25.0, "lane": 1}  # rear bumper 60, ego front 52: gap 8
    la = {"id": 12, "x": 51.0, "vx": 30.0, "vy": -0.5, "lane": 1}  # overlaps, drifts right
    lb = {"id": 13, "x": 30.0, "vx": 34.0, "lane": 1}  # front bumper 32, ego rear 48: gap 16
    far = {"id": 14, "x": 90.0, "vx": 0.0, "lane": 1}  # further ahead: not the nearest
    f = compute_state(make_world([ego, lf, la, lb, far]), SCHEMA)
    assert f.gaps[0, D["left_front"]] == pytest.approx(8.0)
    assert ttc(f, 0, "left_front") == pytest.approx(8.0 / 5.0)
    assert f.gaps[0, D["left_back"]] == pytest.approx(16.0)
    assert ttc(f, 0, "left_back") == pytest.approx(16.0 / 4.0)
    # alongside: lateral side-to-side gap 3.5 - 2 = 1.5 m, closing at 0.5 m/s -> 3 s
    assert f.gaps[0, D["left_alongside"]] == pytest.approx(1.5)
    assert ttc(f, 0, "left_alongside") == pytest.approx(3.0)
    # seen from the alongside car, the ego is its right alongside, closing at 0.5 m/s
    assert ttc(f, 2, "right_alongside") == pytest.approx(3.0)


def test_overlap_gives_zero_and_receding_gives_cap() -> None:
    w = make_world([{"x": 50.0, "vx": 30.0}, {"x": 47.0, "vx": 30.0},  # bumpers overlap
                    {"x": 80.0, "vx": 40.0}])  # ahead of the first, pulling away
    f = compute_state(w, SCHEMA)
    assert ttc(f, 1, "front") == 0.0
    assert ttc(f, 0, "front") == TTC_CAP


def test_ttc_is_capped() -> None:
    w = make_world([{"x": 140.0, "vx": 29.9}, {"x": 0.0, "vx": 30.0}])  # 136 m at 0.1 m/s
    assert ttc(compute_state(w, SCHEMA), 1, "front") == TTC_CAP


def test_neighbours_beyond_the_sensing_range_are_not_sensed() -> None:
    # leaders 150 m and 150.5 m ahead (centre to centre): the first is sensed, the second not
    near = make_world([{"x": 150.0}, {"x": 0.0}])
    far = make_world([{"x": 150.5}, {"x": 0.0}])
    assert SENSING_RANGE == 150.0
    assert ttc(compute_state(near, SCHEMA), 1, "front") != TTC_ABSENT
    assert ttc(compute_state(far, SCHEMA), 1, "front") == TTC_ABSENT
    assert neighbour_rows(far, sensing_range=None)[1, 0] == 0  # found, then dropped by range


def test_groups_do_not_see_each_other() -> None:
    w = make_world([{"x": 100.0, "group": 1}, {"x": 80.0, "group": 2}])
    f = compute_state(w, SCHEMA)
    assert (f.values[:, 4:12] == TTC_ABSENT).all()


def test_off_lane_vehicles_are_no_neighbours() -> None:
    w = make_world([{"x": 50.0, "lane": 1}, {"x": 60.0, "y": 3.0, "lane": 0}])
    f = compute_state(w, SCHEMA)
    assert (f.values[:, 4:12] == TTC_ABSENT).all()


def test_neighbour_id_path_agrees_with_position_path() -> None:
    rng = np.random.default_rng(3)
    vehicles = [{"id": 100 + i, "x": float(x), "lane": int(ln), "vx": float(v),
                 "vy": float(vy), "length": float(le), "group": int(g)}
                for i, (x, ln, v, vy, le, g) in enumerate(zip(
                    np.arange(30) * 9.0 + rng.uniform(0, 3, 30), rng.integers(1, 4, 30),
                    rng.uniform(20, 35, 30), rng.normal(0, 0.3, 30), rng.uniform(4, 12, 30),
                    rng.integers(0, 2, 30)))]
    w = make_world(vehicles)
    by_pos = compute_state(w, SCHEMA)
    nb = neighbour_rows(w)
    assert (nb >= 0).sum() > 30  # the scene has neighbours in many directions
    ids = np.where(nb >= 0, w.track_id[np.maximum(nb, 0)], 0)
    by_id = compute_state(make_world(vehicles, neighbour_ids=ids), SCHEMA)
    np.testing.assert_array_equal(by_pos.values, by_id.values)
    np.testing.assert_array_equal(by_pos.gaps, by_id.gaps)


def test_unknown_neighbour_id_counts_as_absent() -> None:
    ids = np.zeros((2, 8), dtype=np.int64)
    ids[1, D["front"]] = 1
    ids[0, D["back"]] = 999  # not in the snapshot
    w = make_world([{"id": 1, "x": 100.0, "vx": 25.0}, {"id": 2, "x": 76.0, "vx": 30.0}],
                   neighbour_ids=ids)
    f = compute_state(w, SCHEMA)
    assert ttc(f, 1, "front") == pytest.approx(4.0)
    assert ttc(f, 0, "back") == TTC_ABSENT


def test_state_values_and_lane_state() -> None:
    w = make_world([{"x": 0.0, "y": lane_y(2) + 0.5, "lane": 2, "vx": 31.0, "vy": 0.2,
                     "ax": 0.7, "ay": -0.1}])
    f = compute_state(w, SCHEMA)
    v = dict(zip(SCHEMA.columns, f.values[0].tolist()))
    assert v["vx"] == pytest.approx(31.0) and v["vy"] == pytest.approx(0.2)
    assert v["ax_prev"] == pytest.approx(0.7) and v["ay_prev"] == pytest.approx(-0.1)
    assert v["lane_offset"] == pytest.approx(0.5)
    # y = -4.75, width 2: left side at -3.75, road edge at 0 -> 3.75 m; right side -5.75 vs -10.5
    assert v["dist_left_edge"] == pytest.approx(3.75)
    assert v["dist_right_edge"] == pytest.approx(4.75)
    paper = FeatureSchema.make(lane_state=False)
    assert compute_state(w, paper).values.shape == (1, 12)


def test_world_from_rows_uses_meta_lanes_and_frames(highway) -> None:
    df = highway.tracks
    w = world_from_rows(df, highway.meta)
    f = compute_state(w, SCHEMA)
    first = df["frame"].to_numpy() == 0
    rows = np.flatnonzero(first)
    follower = rows[df["track_id"].to_numpy()[rows] == 2][0]
    assert ttc(f, follower, "front") == pytest.approx(4.0, rel=1e-6)
    assert f.values[follower, SCHEMA.index("lane_offset")] == pytest.approx(0.0)
    # the lane-3 car sees the pair on its left; each frame is its own snapshot
    assert (f.values[:, SCHEMA.index("ttc_left_front")] != TTC_ABSENT).sum() > 0
    assert len(np.unique(w.group)) == 100


def _brute_force_neighbours(w) -> np.ndarray:
    """The neighbour definitions of state.py, checked vehicle by vehicle (slow, obvious)."""
    n = len(w)
    out = np.full((n, 8), -1)
    front = w.x + w.length / 2
    rear = w.x - w.length / 2
    for i in range(n):
        if w.lane_id[i] < 1:
            continue
        same = [j for j in range(n) if j != i and w.group[j] == w.group[i]]
        lane = [j for j in same if w.lane_id[j] == w.lane_id[i]]
        ahead = [j for j in lane if w.x[j] > w.x[i]]
        behind = [j for j in lane if w.x[j] < w.x[i]]
        if ahead:
            out[i, D["front"]] = min(ahead, key=lambda j: w.x[j])
        if behind:
            out[i, D["back"]] = max(behind, key=lambda j: w.x[j])
        for side, dl in (("left", -1), ("right", 1)):
            other = [j for j in same if w.lane_id[j] == w.lane_id[i] + dl and w.lane_id[j] >= 1]
            f = [j for j in other if rear[j] > front[i]]
            b = [j for j in other if front[j] < rear[i]]
            a = [j for j in other if rear[j] <= front[i] and front[j] >= rear[i]]
            if f:
                out[i, D[f"{side}_front"]] = min(f, key=lambda j: rear[j])
            if b:
                out[i, D[f"{side}_back"]] = max(b, key=lambda j: front[j])
            if a:
                out[i, D[f"{side}_alongside"]] = min(a, key=lambda j: abs(w.x[j] - w.x[i]))
    return out


@pytest.mark.parametrize("seed", range(5))
def test_position_neighbours_match_a_brute_force_search(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 60
    vehicles = [{"x": float(x), "lane": int(ln), "length": float(le), "group": int(g)}
                for x, ln, le, g in zip(rng.uniform(0, 300, n), rng.integers(0, 4, n),
                                        rng.choice([4.0, 4.5, 12.0, 18.0], n),
                                        rng.integers(0, 3, n))]
    for v in vehicles:
        if v["lane"] == 0:
            v["y"] = 3.0  # off the road, to the left
    w = make_world(vehicles)
    np.testing.assert_array_equal(neighbour_rows(w, sensing_range=None), _brute_force_neighbours(w))


@pytest.mark.parametrize("use_ids", [False, True])
def test_states_of_some_rows_equal_those_rows_of_all(use_ids: bool) -> None:
    # The simulator asks only for its egos: their values must not depend on that.
    rng = np.random.default_rng(7)
    n = 40
    vehicles = [{"id": 100 + i, "x": float(x), "lane": int(ln), "vx": float(v),
                 "length": float(le), "group": int(g)}
                for i, (x, ln, v, le, g) in enumerate(zip(
                    rng.uniform(0, 300, n), rng.integers(1, 4, n), rng.uniform(15, 35, n),
                    rng.choice([4.5, 12.0], n), rng.integers(0, 2, n)))]
    w = make_world(vehicles)
    if use_ids:
        nb = neighbour_rows(w)
        w = make_world(vehicles, neighbour_ids=np.where(nb >= 0, w.track_id[np.maximum(nb, 0)], 0))
    rows = np.array([5, 0, 17, 33])
    full, part = compute_state(w, SCHEMA), compute_state(w, SCHEMA, rows)
    np.testing.assert_array_equal(part.values, full.values[rows])
    np.testing.assert_array_equal(part.gaps, full.gaps[rows])
    np.testing.assert_array_equal(part.closing_speeds, full.closing_speeds[rows])


DRIVING = FeatureSchema.named("driving")
CAR_FOLLOWING = FeatureSchema.named("car-following")


def values(frame, schema: FeatureSchema, i: int) -> dict[str, float]:
    return dict(zip(schema.columns, frame.values[i].tolist(), strict=True))


def test_leader_20m_ahead_5ms_slower_gives_gap_rel_speed_ttc_and_headway() -> None:
    # leader centre 100 (rear bumper 98), braking at -1.5; ego front bumper 78 at 15 m/s
    w = make_world([{"x": 100.0, "vx": 10.0, "ax": -1.5, "lane": 2},
                    {"x": 76.0, "vx": 15.0, "ax": 0.3, "lane": 2}])
    for schema in (DRIVING, CAR_FOLLOWING):
        v = values(compute_state(w, schema), schema, 1)
        assert v["gap_front"] == pytest.approx(20.0)
        assert v["rel_speed_front"] == pytest.approx(5.0)
        assert v["vx_front"] == pytest.approx(10.0)
        assert v["ax_front"] == pytest.approx(-1.5)
        assert v["headway_front"] == pytest.approx(20.0 / 15.0)
        assert v["front_valid"] == 1.0
        assert v["ax_prev"] == pytest.approx(0.3)
    v = values(compute_state(w, DRIVING), DRIVING, 1)
    assert v["ttc_front"] == pytest.approx(4.0)
    # the leader sees its follower behind: 20 m, closing at 5 m/s
    lead = values(compute_state(w, DRIVING), DRIVING, 0)
    assert lead["gap_back"] == pytest.approx(20.0) and lead["rel_speed_back"] == pytest.approx(5.0)
    assert lead["back_valid"] == 1.0


def test_absent_neighbour_is_a_far_non_closing_one_with_valid_zero() -> None:
    w = make_world([{"x": 100.0, "vx": 12.0, "ax": 0.4, "lane": 2}])
    v = values(compute_state(w, DRIVING), DRIVING, 0)
    for d in ("front", "back", "left_front", "left_back", "right_front", "right_back"):
        assert v[f"{d}_valid"] == 0.0
        assert v[f"gap_{d}"] == GAP_MAX
        assert v[f"rel_speed_{d}"] == 0.0
    for d in ("front", "left_front", "right_front"):
        assert v[f"vx_{d}"] == pytest.approx(12.0)  # as fast as the ego
        assert v[f"ax_{d}"] == 0.0
        assert v[f"headway_{d}"] == HEADWAY_MAX
    assert v["ttc_front"] == TTC_ABSENT  # the paper's TTCs keep their convention


def test_far_gaps_overlaps_and_a_stopped_ego_are_bounded() -> None:
    # a leader 300 m ahead is beyond the sensing range: absent (the fill values, not valid);
    # one 140 m ahead is sensed; overlapping: gap 0, headway 0
    far = make_world([{"x": 304.0, "vx": 20.0}, {"x": 0.0, "vx": 20.0}])
    v = values(compute_state(far, CAR_FOLLOWING), CAR_FOLLOWING, 1)
    assert v["gap_front"] == GAP_MAX and v["front_valid"] == 0.0
    assert v["headway_front"] == pytest.approx(min(GAP_MAX / 20.0, HEADWAY_MAX))
    near = make_world([{"x": 144.0, "vx": 20.0}, {"x": 0.0, "vx": 20.0}])
    v = values(compute_state(near, CAR_FOLLOWING), CAR_FOLLOWING, 1)
    assert v["gap_front"] == pytest.approx(140.0) and v["front_valid"] == 1.0
    assert v["headway_front"] == pytest.approx(140.0 / 20.0)
    over = make_world([{"x": 2.0, "vx": 20.0}, {"x": 0.0, "vx": 20.0}])
    v = values(compute_state(over, CAR_FOLLOWING), CAR_FOLLOWING, 1)
    assert v["gap_front"] == 0.0 and v["headway_front"] == 0.0
    # a stopped ego 5 m behind its leader: headway capped, not infinite
    stop = make_world([{"x": 9.0, "vx": 0.0}, {"x": 0.0, "vx": 0.0}])
    v = values(compute_state(stop, CAR_FOLLOWING), CAR_FOLLOWING, 1)
    assert v["gap_front"] == pytest.approx(5.0) and v["headway_front"] == HEADWAY_MAX


def test_side_leaders_are_found_in_the_adjacent_lanes() -> None:
    # ego in lane 2 at x=0; left-lane car 30 m ahead (bumper gap 26 m) at 25 m/s
    w = make_world([{"x": 0.0, "vx": 30.0, "lane": 2}, {"x": 30.0, "vx": 25.0, "lane": 1}])
    v = values(compute_state(w, DRIVING), DRIVING, 0)
    assert v["gap_left_front"] == pytest.approx(26.0) and v["left_front_valid"] == 1.0
    assert v["rel_speed_left_front"] == pytest.approx(5.0)
    assert v["vx_left_front"] == pytest.approx(25.0)
    assert v["right_front_valid"] == 0.0 and v["front_valid"] == 0.0


def test_the_paper_schema_is_unchanged_by_the_new_columns() -> None:
    w = make_world([{"x": 100.0, "vx": 25.0, "lane": 2}, {"x": 76.0, "vx": 30.0, "lane": 2}])
    paper = compute_state(w, FeatureSchema.named("paper"))
    driving = compute_state(w, DRIVING)
    assert FeatureSchema.named("paper") == SCHEMA
    np.testing.assert_array_equal(driving.values[:, :SCHEMA.n_features], paper.values)
