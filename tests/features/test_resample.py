"""Resampling to the decision rate: frames kept, the velocity/action contract, gaps, errors."""

from __future__ import annotations

from functools import partial

import numpy as np
import pandas as pd
import pytest

from dlirl.data.dataset import Dataset
from dlirl.errors import ConfigError
from dlirl.features.resample import decimation, decision_rows, resample, resample_dataset
from dlirl.testing.features import constant_accel_track, make_dataset


def test_every_kth_frame_per_native_rate() -> None:
    assert decimation(25.0, 5.0) == 5
    assert decimation(30.0, 5.0) == 6
    assert decimation(10.0, 5.0) == 2
    assert decimation(5.0, 5.0) == 1
    with pytest.raises(ConfigError, match="not an integer multiple"):
        decimation(25.0, 3.0)


def test_non_integer_ratio_is_rejected_naming_the_recording() -> None:
    ds = make_dataset({1: constant_accel_track(50)}, frame_rate=25.0)
    with pytest.raises(ConfigError, match=r"'r1'.*25 Hz"):
        resample(ds, 4.0)


def test_constant_acceleration_gives_actions_of_one() -> None:
    ds = make_dataset({1: constant_accel_track(100, a=1.0)})  # 4 s at 25 Hz
    rs = resample(ds, 5.0)
    assert rs["frame"].tolist() == list(range(0, 100, 5))
    np.testing.assert_allclose(rs["action_ax"].to_numpy()[:-1], 1.0, atol=1e-9)
    assert np.isnan(rs["action_ax"].iloc[-1])
    np.testing.assert_allclose(rs["action_ay"].to_numpy()[:-1], 0.0, atol=1e-12)
    # ax_prev at t is the action of t-1 (first frame: the native ax)
    np.testing.assert_array_equal(rs["ax_prev"].to_numpy()[1:], rs["action_ax"].to_numpy()[:-1])
    assert rs["ax_prev"].iloc[0] == 1.0


def test_integrating_the_actions_reproduces_the_log() -> None:
    rng = np.random.default_rng(0)
    n = 200
    x = np.cumsum(25.0 + np.cumsum(rng.normal(0, 0.05, n))) / 25.0
    y = -5.25 + 0.3 * np.sin(np.arange(n) / 30.0)
    ds = make_dataset({7: {"frame": np.arange(n), "x": x, "y": y}})
    rs = resample(ds, 5.0)
    dt = 0.2
    px, py = rs["x"].iloc[0], rs["y"].iloc[0]
    vx, vy = rs["vx"].iloc[0], rs["vy"].iloc[0]
    xs, ys = [px], [py]
    for ax, ay in rs[["action_ax", "action_ay"]].to_numpy()[:-1]:
        vx, vy = vx + ax * dt, vy + ay * dt
        px, py = px + vx * dt, py + vy * dt
        xs.append(px)
        ys.append(py)
    np.testing.assert_allclose(xs, rs["x"], atol=1e-9)
    np.testing.assert_allclose(ys, rs["y"], atol=1e-9)


def test_first_frame_keeps_native_velocity_and_later_frames_use_differences() -> None:
    ds = make_dataset({1: {"frame": np.arange(11), "x": np.arange(11) * 1.0, "vx": 99.0}},
                      frame_rate=10.0)
    rs = resample(ds, 5.0)
    assert rs["vx"].tolist() == [99.0, 10.0, 10.0, 10.0, 10.0, 10.0]


def test_decision_frames_are_shared_by_the_vehicles_of_a_recording() -> None:
    ds = make_dataset({1: constant_accel_track(60), 2: {**constant_accel_track(60),
                                                        "frame": np.arange(3, 63)}})
    rs = resample(ds, 5.0)
    assert set(rs.loc[rs.track_id == 2, "frame"]) <= set(range(0, 100, 5))
    assert rs.loc[rs.track_id == 2, "frame"].min() == 5


def test_a_track_with_missing_frames_is_split_into_segments() -> None:
    frames = np.r_[0:30, 50:80]  # native frames 30..49 missing
    ds = make_dataset({1: {"frame": frames, "x": frames * 1.2, "vx": 30.0}})
    rs = resample(ds, 5.0)
    assert rs["segment"].tolist() == [0] * 6 + [1] * 6
    # the new segment restarts the velocity from the native value and the last frame of the
    # first segment has no action
    assert rs.loc[6, "vx"] == 30.0
    assert np.isnan(rs.loc[5, "action_ax"])
    assert rs.loc[7, "vx"] == pytest.approx(30.0)  # 6 m per 0.2 s


def test_neighbour_ids_keep_only_neighbours_at_the_kept_frame() -> None:
    ds = make_dataset({1: constant_accel_track(20), 2: constant_accel_track(20, x0=50.0)})
    df = ds.tracks
    for c in ("preceding_id", "following_id", "left_preceding_id", "left_alongside_id",
              "left_following_id", "right_preceding_id", "right_alongside_id",
              "right_following_id"):
        df[c] = 0
    df.loc[df.track_id == 1, "preceding_id"] = 2
    df.loc[df.track_id == 2, "following_id"] = 1
    df.loc[df.track_id == 2, "right_preceding_id"] = 55  # a vehicle that does not exist
    rs = resample(ds, 5.0)
    assert (rs.loc[rs.track_id == 1, "preceding_id"] == 2).all()
    assert (rs["right_preceding_id"] == 0).all()


def test_resample_dataset_sets_the_decision_rate_and_is_idempotent() -> None:
    ds = make_dataset({1: constant_accel_track(100)})
    d5 = resample_dataset(ds, 5.0)
    assert d5.meta.recordings["r1"].frame_rate == 5.0
    again = resample(d5, 5.0)
    np.testing.assert_allclose(again["vx"].to_numpy()[1:], d5.tracks["vx"].to_numpy()[1:])
    np.testing.assert_allclose(again["action_ax"].to_numpy()[:-1], 1.0, atol=1e-9)


def test_reading_only_the_decision_frames_gives_the_same_resample(tmp_path) -> None:
    """``dlirl features`` reads only the rows ``resample`` keeps (``decision_rows``): by
    hand, track 2 starts at native frame 3 of a recording from frame 0 at 25 Hz, so it keeps
    frames 5, 10, ..., 60 (12 rows) and track 1 frames 0..55 (12 rows); resampling those
    rows again gives the same frame, neighbour ids included."""
    ds = make_dataset({1: constant_accel_track(60), 2: {**constant_accel_track(60),
                                                        "frame": np.arange(3, 63)}})
    for c in ("preceding_id", "following_id", "left_preceding_id", "left_alongside_id",
              "left_following_id", "right_preceding_id", "right_alongside_id",
              "right_following_id"):
        ds.tracks[c] = 0
    ds.tracks.loc[ds.tracks.track_id == 2, "following_id"] = 1
    ds.write(tmp_path / "d")
    part = Dataset.open(tmp_path / "d", keep=partial(decision_rows, rate_hz=5.0))
    assert part.tracks.groupby("track_id")["frame"].apply(list).to_dict() == {
        1: list(range(0, 60, 5)), 2: list(range(5, 65, 5))}
    pd.testing.assert_frame_equal(resample(part, 5.0), resample(Dataset.open(tmp_path / "d"), 5.0))
