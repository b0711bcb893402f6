"""NGSIM reader on hand-made files in both layouts, and on the real Peachtree rows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dlirl.data.formats.ngsim import read_ngsim
from dlirl.testing.raw import default_ngsim_rows, ngsim_rows, write_ngsim_dtg, write_ngsim_original

FT = 0.3048
PEACHTREE = Path(__file__).resolve().parents[1] / "fixtures" / "ngsim-peachtree-rows"


@pytest.mark.parametrize("layout", ["original", "dtg25"])
def test_speed_position_size_lane_in_metres(tmp_path: Path, layout: str) -> None:
    if layout == "original":
        ds = read_ngsim(write_ngsim_original(tmp_path / "trajectories-0400-0415.txt"))
        rec = "trajectories-0400-0415-1"
    else:
        ds = read_ngsim(write_ngsim_dtg(tmp_path / "ngsim.csv"))
        rec = "us-101-1"
    assert list(ds.meta.recordings) == [rec]
    t = ds.tracks
    v1 = t[t["track_id"] == 1]
    np.testing.assert_allclose(v1["vx"], 15.24, atol=1e-9)  # 50 ft/s
    np.testing.assert_allclose(v1["ax"], 0.0, atol=1e-9)
    np.testing.assert_allclose(v1["vy"], 0.0, atol=1e-9)
    # front-centre 100 ft at the first frame, 15 ft long -> centre at 92.5 ft
    assert v1["x"].iloc[0] == pytest.approx(92.5 * FT)
    np.testing.assert_allclose(v1["y"], -6.0 * FT)  # Local_X grows to the right
    assert v1["length"].iloc[0] == pytest.approx(15 * FT)
    assert v1["width"].iloc[0] == pytest.approx(6 * FT)
    assert (v1["lane_id"] == 1).all() and (v1["vehicle_class"] == "car").all()
    v2 = t[t["track_id"] == 2]
    np.testing.assert_allclose(v2["vx"], 30 * FT, atol=1e-9)
    assert (v2["vehicle_class"] == "truck").all() and (v2["lane_id"] == 2).all()
    np.testing.assert_allclose(v1["t"].to_numpy(), np.arange(40) / 10.0)
    # lanes centred at 6 and 18 ft -> boundaries 0, 12, 24 ft to the right
    np.testing.assert_allclose(ds.meta.recordings[rec].lane_boundaries, [0.0, -12 * FT, -24 * FT],
                               atol=1e-9)
    assert ds.meta.recordings[rec].frame_rate == 10.0
    assert ds.meta.extra["smoothing"]["window_frames"] == 21
    assert ds.meta.culture == "usa"


def test_periods_split_by_frame_clock_and_ids_restart(tmp_path: Path) -> None:
    # two 15-min periods: same Vehicle_ID and Frame_IDs, Global_Time 15 min apart
    rows = (ngsim_rows(1, range(0, 30), y0_ft=0.0, v_ftps=40.0, x_ft=6.0, lane=1)
            + ngsim_rows(1, range(0, 30), y0_ft=0.0, v_ftps=20.0, x_ft=6.0, lane=1,
                         base_ms=1113433136100 + 900_000))
    ds = read_ngsim(write_ngsim_dtg(tmp_path / "two.csv", rows, location="i-80"))
    assert sorted(ds.meta.recordings) == ["i-80-1", "i-80-2"]
    by_rec = ds.tracks.groupby("recording_id")["vx"].mean()
    assert by_rec["i-80-1"] == pytest.approx(40 * FT) and by_rec["i-80-2"] == pytest.approx(20 * FT)


def test_lane_quirks_are_reported_as_lane_zero(tmp_path: Path) -> None:
    rows = default_ngsim_rows()
    for r in rows[:5]:
        r["Lane_ID"] = 9999
    for r in rows[5:7]:
        r["Lane_ID"] = 7  # I-80 on-ramp
    ds = read_ngsim(write_ngsim_dtg(tmp_path / "q.csv", rows, location="i-80"))
    # I-80 main lanes are 1-6: 9999 (5 rows) and the on-ramp 7 (2 rows) are off the main line
    assert ds.meta.extra["off_main_lane_ids"] == {"7": 2, "9999": 5}
    assert (ds.tracks["lane_id"] == 0).sum() == 7


def test_i80_ramp_lane_is_off_main_line(tmp_path: Path) -> None:
    rows = default_ngsim_rows()
    for r in rows:
        if r["Vehicle_ID"] == 2:
            r["Lane_ID"] = 7  # Powell St on-ramp
    ds = read_ngsim(write_ngsim_dtg(tmp_path / "q.csv", rows, location="i-80"))
    v2 = ds.tracks[ds.tracks["track_id"] == 2]
    assert (v2["lane_id"] == 0).all() and not v2["on_main_line"].any()
    assert ds.meta.extra["off_main_lane_ids"] == {"7": 40}


def test_reused_vehicle_id_becomes_two_tracks(tmp_path: Path) -> None:
    rows = (ngsim_rows(5, range(0, 25), y0_ft=0.0, v_ftps=40.0, x_ft=6.0, lane=1)
            + ngsim_rows(5, range(0, 25), y0_ft=300.0, v_ftps=40.0, x_ft=18.0, lane=2,
                         length_ft=17.0))
    ds = read_ngsim(write_ngsim_dtg(tmp_path / "r.csv", rows))
    assert sorted(ds.tracks["track_id"].unique()) == [5, 100005]
    assert ds.meta.extra["reused_vehicle_ids"] == 1


@pytest.mark.parametrize("name", ["peachtree_dtg25col_5000rows.csv", "peachtree_21col_5000rows.csv"])
def test_real_peachtree_rows_parse_with_quirks_reported(name: str) -> None:
    ds = read_ngsim(PEACHTREE / name)
    assert len(ds.tracks) == 5000
    assert ds.meta.extra["global_time_wrong_magnitude"] is True
    assert all(r.startswith("peachtree-") for r in ds.meta.recordings)
    assert np.isfinite(ds.tracks[["x", "y", "vx", "vy", "ax", "ay"]].to_numpy()).all()
    for b in (r.lane_boundaries for r in ds.meta.recordings.values()):
        assert list(b) == sorted(b, reverse=True)
    quirks = ds.meta.extra["off_main_lane_ids"]
    assert "11" in quirks
    if "21col" in name:
        assert {"0", "9999"} <= set(quirks)
        assert ds.meta.extra["reused_vehicle_ids"] > 0  # Vehicle_ID reused at the same time
    assert (ds.tracks["lane_id"] == 0).sum() == sum(quirks.values())
