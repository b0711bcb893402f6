"""Who is in an ego's world (dlirl.sim.followers): logged neighbours and IDM follower slots."""

from __future__ import annotations

import numpy as np
import pytest

from dlirl.features.resample import resample
from dlirl.sim.followers import Followers, neighbours
from dlirl.sim.idm import IDMParams
from dlirl.sim.log import LogIndex
from dlirl.testing.sim import LANE_Y, Track, grid, make_dataset

#: track: (lane, x at t = 0 relative to the ego, duration s); every vehicle drives 20 m/s
ROAD = {1: (1, 0.0, 4.0),  # the ego
        2: (1, 50.0, 4.0),  # ahead in its lane
        3: (3, 10.0, 4.0),  # two lanes away
        4: (2, 10.0, 4.0),  # the next lane
        5: (1, 200.0, 4.0),  # beyond the world's reach
        6: (1, -30.0, 4.0),  # behind in its lane
        7: (1, -10.0, 1.0)}  # behind, its log ends after 1 s


@pytest.fixture(scope="module")
def log() -> LogIndex:
    tracks = []
    for tid, (lane, dx, dur) in ROAD.items():
        t = grid(dur)
        tracks.append(Track(tid, t, 100.0 + dx + 20.0 * t, np.full(t.size, LANE_Y[lane])))
    ds = make_dataset(tracks)
    return LogIndex.build(resample(ds, 5.0), ds.meta, 5.0)


def seg_of(log: LogIndex, track: int) -> int:
    return int(log.seg[np.flatnonzero(log.track_id == track)[0]])


def world_tracks(log: LogIndex, reach: float | None, lane: int,
                 followers: list[int] | None = None) -> set[int]:
    """The tracks in the world of ego 1 at t = 0 (x = 100 m, in ``lane``)."""
    fol = np.array([[seg_of(log, t) for t in (followers or [])]], dtype=np.int64)
    grp, rows = neighbours(log, np.array([log.seg_slot0[seg_of(log, 1)]]), np.array([100.0]),
                           reach, np.array([1]), np.array([lane]), fol.reshape(1, -1))
    assert (grp == 0).all()
    return set(log.track_id[rows].tolist())


def test_the_world_holds_the_vehicles_within_reach_and_one_lane(log: LogIndex) -> None:
    assert world_tracks(log, 152.0, 1) == {2, 4, 6, 7}
    assert world_tracks(log, None, 1) == {2, 4, 5, 6, 7}  # no range: the whole recording
    assert world_tracks(log, 152.0, 0) == {2, 3, 4, 6, 7}  # off the lanes: every lane
    assert world_tracks(log, 152.0, 1, followers=[6]) == {2, 4, 7}  # followers are not logged


def test_live_followers_drop_an_ended_log_and_move_up(log: LogIndex) -> None:
    fol = Followers(log, 1, IDMParams(), enabled=True)
    assert fol.enabled and fol.seg.shape == (1, IDMParams().max_followers)
    fol.seg[0, :3] = [seg_of(log, 7), -1, seg_of(log, 6)]
    fol.x[0, :3] = [70.0, 0.0, 50.0]
    slot = log.seg_slot0[seg_of(log, 1)] + 10  # t = 2 s: track 7's log ended at 1 s
    fg, fm, frow = fol.live(np.array([0]), np.array([slot]))
    assert fol.seg[0].tolist() == [seg_of(log, 6), -1, -1, -1]
    assert fol.x[0, 0] == 50.0  # its simulated state moved with it
    assert fg.tolist() == [0] and fm.tolist() == [0]
    assert log.track_id[frow].tolist() == [6] and log.t[frow].tolist() == [2.0]


def test_followers_are_off_with_logged_agents(log: LogIndex) -> None:
    fol = Followers(log, 3, IDMParams(), enabled=False)
    assert not fol.enabled and fol.seg.shape == (3, 0)
