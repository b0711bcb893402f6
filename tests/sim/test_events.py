"""Per-ego metrics (dlirl.sim.events), fed frames built by hand."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from dlirl.features.state import World
from dlirl.sim.events import EgoMetrics, run_totals
from dlirl.testing.features import make_world


def two_egos_frame(ego1_x: float) -> tuple[np.ndarray, World]:
    """Egos 0 and 1 (tracks 10, 11, rows 0-1 of the world, 4 m x 2 m, lane 1); ego 0's world
    holds a car 3 m ahead (track 20: boxes overlap by 1 m) and one 30 m behind (track 21);
    ego 1's world a car 3 m behind it (track 22: overlap)."""
    world = make_world([
        {"id": 10, "x": 100.0, "group": 0}, {"id": 11, "x": ego1_x, "group": 1},
        {"id": 20, "x": 103.0, "group": 0}, {"id": 21, "x": 70.0, "group": 0},
        {"id": 22, "x": ego1_x - 3.0, "group": 1},
    ])
    return np.array([0, 1]), world


def test_collisions_keep_every_event_and_the_first_partner_and_side() -> None:
    m = EgoMetrics(2)
    a, world = two_egos_frame(500.0)
    m.frame(a, np.array([1.0, 1.0]), world, 2, np.array([100.0, 500.0]),
            world.y[:2], offroad=np.array([False, False]))
    assert m.collision_t.tolist() == [1.0, 1.0]
    assert m.collision_with.tolist() == [20, 22]
    assert m.collision_ahead.tolist() == [True, False]  # ego 0 ran into it; ego 1 was run into
    assert m.last_collided.tolist() == [True, True]
    # a second frame: ego 0 still overlaps, ego 1 drove 10 m away from its follower
    a, world = two_egos_frame(510.0)
    world.x[4] = 500.0
    m.frame(a, np.array([1.2, 1.2]), world, 2, np.array([100.0, 508.0]),
            world.y[:2], offroad=np.array([False, False]))
    assert m.collision_t.tolist() == [1.0, 1.0]  # the first time stays
    assert m.collision_frames.tolist() == [2, 1]
    assert m.last_collided.tolist() == [True, False]
    events = [(int(e), float(t), int(p)) for ev in m.events for e, t, p in zip(*ev)]
    assert events == [(0, 1.0, 20), (1, 1.0, 22), (0, 1.2, 20)]
    # ADE/FDE against the logged x: 0 and 0 for ego 0; 0 then 2 m for ego 1
    assert m.err_sum.tolist() == [0.0, 2.0] and m.fde.tolist() == [0.0, 2.0]
    assert m.steps.tolist() == [2, 2]


def test_offroad_keeps_its_first_time_and_counts_frames() -> None:
    m = EgoMetrics(2)
    a, world = two_egos_frame(500.0)
    logged = (world.x[:2], world.y[:2])
    for t, off in ((0.2, [False, True]), (0.4, [True, True]), (0.6, [False, False])):
        m.frame(a, np.array([t, t]), world, 2, *logged, offroad=np.array(off))
    assert m.offroad_t.tolist() == [0.4, 0.2]
    assert m.offroad_frames.tolist() == [1, 2]
    assert m.last_offroad.tolist() == [False, False]


def test_lane_changes_count_between_lanes_at_simulated_frames_only() -> None:
    m = EgoMetrics(1)
    a = np.array([0])
    # history frames 1 -> 2 do not count; then 2 -> off the lanes -> 3 is one change, 3 -> 3 none
    for lane, simulated in ((1, False), (2, False), (0, True), (3, True), (3, True)):
        m.lanes(a, np.array([lane]), simulated=simulated)
    assert m.lane_changes.tolist() == [1]


def test_per_ego_columns_and_totals_by_hand() -> None:
    m = EgoMetrics(2)
    m.steps[:] = [4, 0]
    m.err_sum[:] = [2.0, 0.0]
    m.distance[:] = [500.0, 0.0]
    m.collision_t[0] = 0.6
    m.clipped[:] = [1, 0]
    cols = m.columns(0.2)
    assert cols["ade_m"][0] == 0.5 and np.isnan(cols["ade_m"][1])  # no simulated frame: NaN
    assert cols["duration_s"].tolist() == [0.8, 0.0]
    assert cols["collided"].tolist() == [True, False]
    per_ego = pd.DataFrame(cols)
    tot = run_totals(per_ego, 1, {"egos_skipped": 0, "agents": "log", "stochastic": False})
    assert tot["egos"] == 2 and tot["ego_steps"] == 4 and tot["ego_km"] == 0.5
    assert tot["collision_rate"] == 0.5 and tot["collisions_per_100km"] == pytest.approx(200.0)
    assert tot["at_fault_collision_rate"] == 0.0  # the collision was not with a vehicle ahead
    assert tot["clipped_share"] == 0.25
    assert tot["ade_mean"] == 0.5  # over the egos that simulated a frame
