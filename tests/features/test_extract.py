"""Samples: windows, actions, next samples, the no-leak rule, skipped tracks, empty results."""

from __future__ import annotations

import numpy as np
import pytest

from dlirl.errors import DlirlError
from dlirl.features.extract import extract, extract_samples
from dlirl.features.schema import FeatureSchema
from dlirl.testing.features import constant_accel_track, make_dataset

SCHEMA = FeatureSchema()


def test_constant_acceleration_gives_actions_of_one_and_windows_of_four() -> None:
    ds = make_dataset({1: constant_accel_track(100, a=1.0)})  # 20 decision frames
    s = extract_samples(ds)
    # steps t = 3 .. 18 (a window needs t-3, an action needs t+1)
    assert len(s) == 16
    assert s.states.shape == (16, 4, SCHEMA.n_features)
    np.testing.assert_allclose(s.actions[:, 0], 1.0, atol=1e-5)
    np.testing.assert_allclose(s.actions[:, 1], 0.0, atol=1e-6)
    assert s.frame.tolist() == list(range(15, 95, 5))
    np.testing.assert_allclose(s.t, s.frame / 25.0)
    # vx in the window grows by a*dt = 0.2 m/s per step
    vx = s.states[:, :, SCHEMA.index("vx")]
    np.testing.assert_allclose(np.diff(vx, axis=1), 0.2, atol=1e-4)


def test_the_action_is_never_inside_the_state() -> None:
    rng = np.random.default_rng(1)
    n = 150
    v = 25.0 + np.cumsum(rng.normal(0, 0.3, n))
    x = np.cumsum(v) / 25.0
    s = extract_samples(make_dataset({1: {"frame": np.arange(n), "x": x}}))
    axp = s.states[:, :, SCHEMA.index("ax_prev")]
    # ax_prev at t is the action of t-1, the last-but-one of the window is the action of t-2 ...
    np.testing.assert_allclose(axp[1:, -1], s.actions[:-1, 0], rtol=1e-5, atol=1e-5)
    # ... and the action of t differs from everything the state shows of t
    assert not np.allclose(axp[:, -1], s.actions[:, 0], atol=1e-3)


def test_next_sample_is_one_step_later_and_masked_at_the_end() -> None:
    ds = make_dataset({1: constant_accel_track(60, a=0.5)})  # 12 decision frames
    s = extract_samples(ds)
    assert len(s) == 8  # t = 3 .. 10
    np.testing.assert_array_equal(s.next_states[:-1], s.states[1:])
    np.testing.assert_array_equal(s.next_actions[:-1], s.actions[1:])
    assert s.has_next.tolist() == [True] * 7 + [False]
    np.testing.assert_array_equal(s.next_actions[-1], s.actions[-1])


def test_gaps_and_ttc_of_a_follower() -> None:
    frames = np.arange(100)
    t = frames / 25.0
    ds = make_dataset({1: {"frame": frames, "x": 100.0 + 25.0 * t, "lane": 2},
                       2: {"frame": frames, "x": 76.0 + 30.0 * t, "lane": 2}})
    s = extract_samples(ds)
    f = s.select(s.track_id == 2)
    # the gap shrinks by 1 m per decision step; TTC = gap / 5
    gap0 = 20.0 - 5.0 * f.t[0]
    assert f.gaps[0, 0] == pytest.approx(gap0, abs=1e-4)
    assert f.states[0, -1, SCHEMA.index("ttc_front")] == pytest.approx(gap0 / 5.0, abs=1e-4)
    assert np.isnan(f.gaps[:, 1]).all()  # nobody behind the follower


def test_too_short_tracks_are_skipped_and_counted() -> None:
    ds = make_dataset({1: constant_accel_track(100), 2: constant_accel_track(20, x0=80.0),
                       3: constant_accel_track(24, x0=200.0, lane=1)})  # 4 and 5 decision steps
    samples, report = extract(ds, progress=False)
    assert report.tracks == 3 and report.tracks_skipped == 1
    assert set(samples.track_id.tolist()) == {1, 3}
    assert (samples.track_id == 3).sum() == 1  # 5 steps: exactly one sample


def test_an_empty_result_is_an_error() -> None:
    ds = make_dataset({1: constant_accel_track(10), 2: constant_accel_track(12, x0=50.0)})
    with pytest.raises(DlirlError, match="no samples: all 2 tracks are shorter than 5"):
        extract_samples(ds)


def test_paper_schema_has_twelve_values() -> None:
    s = extract_samples(make_dataset({1: constant_accel_track(50)}),
                        FeatureSchema.make(lane_state=False))
    assert s.states.shape[2] == 12


def test_windows_never_cross_a_gap_in_a_track() -> None:
    frames = np.r_[0:40, 60:100]  # 8 + 8 decision frames
    ds = make_dataset({1: {"frame": frames, "x": frames * 1.2}})
    s = extract_samples(ds)
    assert len(s) == 8  # 4 per segment
    assert not np.isin(s.frame, [40, 45, 50, 55]).any()
