"""The built-in NGSIM I-80 lane-1 dataset and the smoothing it relies on."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import savgol_filter

from dlirl.data.builtin import list_builtin, load_builtin
from dlirl.data.smoothing import savgol_tracks, segment_starts
from dlirl.errors import ConfigError


def test_list_names_the_lane1_data() -> None:
    (item,) = list_builtin()
    assert item["name"] == "ngsim-i80-lane1" and item["culture"] == "usa"
    assert set(item["series"]) == {"reconstructed", "ngsim_original"}


@pytest.mark.parametrize("series", ["reconstructed", "ngsim_original"])
def test_both_series_load_as_one_lane_of_cars(series: str) -> None:
    ds = load_builtin("ngsim-i80-lane1", series=series)
    s = ds.summary()
    assert s["vehicles"] == 374 and s["rows"] == 68923  # as documented in PROVENANCE.md
    t = ds.tracks
    assert (t["lane_id"] == 1).all() and (t["vy"] == 0).all() and (t["y"] == 0).all()
    assert (t["length"] == 4.5).all() and (t["vehicle_class"] == "car").all()
    assert 10.0 < t["vx"].median() < 25.0  # congested-to-free car following, m/s
    assert ds.meta.source_format == "ngsim-i80-lane1" and ds.meta.extra["series"] == series


def test_unknown_name_or_series() -> None:
    with pytest.raises(ConfigError, match="ngsim-i80-lane1"):
        load_builtin("nope")
    with pytest.raises(ConfigError, match="series"):
        load_builtin("ngsim-i80-lane1", series="raw")


def test_smoothing_equals_scipy_per_track_and_differentiates_cubics() -> None:
    rng = np.random.default_rng(0)
    lengths = [50, 21, 22, 5, 2, 1, 100]
    keys = np.repeat(np.arange(len(lengths)), lengths)
    frames = np.concatenate([np.arange(n) for n in lengths])
    values = rng.normal(size=len(keys)).cumsum()
    starts = segment_starts(keys, frames)
    pos, vel, acc = savgol_tracks(values, starts, window=21, polyorder=3, dt=0.1)
    for s, n in zip(starts, lengths, strict=True):
        if n >= 21:
            for d, out in enumerate((pos, vel, acc)):
                ref = savgol_filter(values[s:s + n], 21, 3, deriv=d, delta=0.1, mode="interp")
                np.testing.assert_allclose(out[s:s + n], ref, atol=1e-9)
    assert np.isnan(vel[starts[5]])  # one-row track: no derivative
    # a cubic x(t) = t^3 is recovered exactly, short and long tracks alike
    t = np.r_[np.arange(30), np.arange(6)] * 0.1
    k = np.r_[np.zeros(30), np.ones(6)]
    f = np.r_[np.arange(30), np.arange(6)]
    _, v, a = savgol_tracks(t**3, segment_starts(k, f), dt=0.1)
    np.testing.assert_allclose(v[:30], 3 * t[:30] ** 2, atol=1e-9)
    np.testing.assert_allclose(a[:30], 6 * t[:30], atol=1e-9)
    assert segment_starts(np.zeros(4), np.array([0, 1, 3, 4])).tolist() == [0, 2]  # a gap splits
