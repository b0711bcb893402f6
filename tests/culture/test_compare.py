"""Comparisons: zero for identical profiles, and a speed shift moves only the vx density."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from dlirl.culture.compare import compare, density_wasserstein
from dlirl.culture.profile import BINS, density, profile
from dlirl.culture.schema import COMPARISON_SCHEMA, check
from dlirl.testing.features import constant_accel_track, lane_y, make_dataset


def _numbers(obj: Any) -> list[float]:
    if isinstance(obj, dict):
        return [x for v in obj.values() for x in _numbers(v)]
    if isinstance(obj, int | float) and not isinstance(obj, bool):
        return [float(obj)]
    return []


def _traffic():
    rng = np.random.default_rng(5)
    tracks = {}
    for i in range(12):
        n = 120
        frames = np.arange(n) + 3 * i
        v = 25.0 + 3.0 * rng.random() + np.cumsum(rng.normal(0, 0.02, n))
        x = 25.0 * i + np.cumsum(v) / 25.0
        y = lane_y(1 + i % 3) + np.cumsum(rng.normal(0, 0.01, n))
        tracks[i + 1] = {"frame": frames, "x": x, "y": y}
    return make_dataset(tracks)


def test_a_profile_compared_with_itself_is_zero_everywhere(highway) -> None:
    for ds in (highway, _traffic()):
        p = profile(ds)
        cmp = compare(p, p.to_json())
        check(cmp, COMPARISON_SCHEMA, what="comparison")
        nums = _numbers({k: v for k, v in cmp.items() if k != "comparison_version"})
        assert len(nums) > 30 and all(x == 0.0 for x in nums)


def test_shifting_speeds_by_5_moves_the_vx_density_and_no_other() -> None:
    ds = _traffic()
    shifted = make_dataset({1: constant_accel_track(10)})  # replaced below
    shifted.tracks = ds.tracks.assign(vx=ds.tracks["vx"] + 5.0)
    shifted.meta = ds.meta
    a, b = profile(ds), profile(shifted)
    cmp = compare(a, b)
    assert cmp["density_mse"]["vx"] > 0
    assert cmp["density_mse"]["ax"] == cmp["density_mse"]["ay"] == cmp["density_mse"]["vy"] == 0
    # 5 m/s is 10 bins of 0.5 m/s: the same density, moved
    k = round(5.0 / BINS["vx"][2])
    np.testing.assert_allclose(np.roll(a.densities["vx"]["density"], k),
                               b.densities["vx"]["density"], atol=1e-12)
    assert cmp["wasserstein"]["vx"] == pytest.approx(5.0, abs=1e-9)
    assert cmp["wasserstein"]["ax"] == 0.0
    # relative speeds are unchanged, so is every TTC; headways shrink with the higher speed
    assert cmp["ttc"]["rmse"] == 0.0
    assert cmp["time_headway"]["density_mse"] > 0
    assert cmp["styles"]["rmse"]["v"] == pytest.approx(5.0, rel=0.05)


def test_lane_change_difference_and_lane_share() -> None:
    frames = np.arange(100)
    changer = {"frame": frames, "x": frames * 1.2, "y": np.where(frames < 50, lane_y(2),
                                                                  lane_y(1))}
    a = profile(make_dataset({1: changer, 2: constant_accel_track(100, x0=300.0, lane=2)}))
    b = profile(make_dataset({1: constant_accel_track(100, lane=2),
                              2: constant_accel_track(100, x0=300.0, lane=2)}))
    cmp = compare(a, b)
    assert cmp["lane_change"]["abs_diff"] == 0.5
    assert cmp["lane_share"]["total_variation"] == pytest.approx(0.25)


def test_wasserstein_of_binned_densities_is_the_shift() -> None:
    a = density(np.full(100, 1.0), "ax")
    b = density(np.full(100, 2.0), "ax")
    assert density_wasserstein(a, b) == pytest.approx(1.0)
    assert density_wasserstein(a, density(np.zeros(0), "ax")) is None
