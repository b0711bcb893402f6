"""highD and AD4CHE readers and the highD writer, on hand-made files with known answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dlirl.data.dataset import Dataset, DatasetMeta, RecordingMeta
from dlirl.data.formats.ad4che import read_ad4che
from dlirl.data.formats.highd import (
    RECORDING_META_HEADER,
    TRACKS_HEADER,
    read_highd,
    write_highd,
)
from dlirl.errors import DataFormatError
from dlirl.testing.raw import highd_track_rows, write_highd_recording


def _veh(ds: Dataset, rec: str, tid: int) -> pd.DataFrame:
    t = ds.tracks
    return t[(t["recording_id"] == rec) & (t["track_id"] == tid)].reset_index(drop=True)


def test_upper_carriageway_vehicle_drives_forward_with_centre_and_lane_one(tmp_path: Path) -> None:
    ds = read_highd(write_highd_recording(tmp_path / "raw"))
    assert set(ds.meta.recordings) == {"01-upper", "01-lower"}
    v = _veh(ds, "01-upper", 1)
    # image vx = -30 m/s (toward smaller image x) -> forward +30 m/s
    np.testing.assert_allclose(v["vx"], 30.0)
    # centre = corner + half size: image (100 + 2.5, 12.5 + 1) = (102.5, 13.5); direction 1
    # turns by half a turn: x = -102.5, y = +13.5 (image y grows toward this driver's left)
    assert v["x"][0] == pytest.approx(-102.5)
    assert v["y"][0] == pytest.approx(13.5)
    np.testing.assert_allclose(np.diff(v["x"]), 30.0 / 25.0)  # moves forward 1.2 m per frame
    assert v["vy"][0] == pytest.approx(0.5)  # image-down is leftward for direction 1
    assert v["length"][0] == 5.0 and v["width"][0] == 2.0
    # highD laneId 3 (12-16 m, next to the median) is lane 1 = leftmost in the direction of travel
    assert (v["lane_id"] == 1).all()
    b = ds.meta.recordings["01-upper"].lane_boundaries
    assert b == (16.0, 12.0, 8.0)  # left to right for a driver heading toward smaller image x
    assert b[0] > v["y"][0] > b[1]  # its centre lies in lane 1, the leftmost lane
    np.testing.assert_allclose(v["t"], [0.0, 0.04, 0.08])  # t = (frame - 1) / 25
    assert v["vehicle_class"][0] == "car"
    assert v["left_following_id"][0] == 7  # neighbour ids kept (relative to travel direction)


def test_lower_carriageway_vehicle(tmp_path: Path) -> None:
    ds = read_highd(write_highd_recording(tmp_path / "raw", speed_limit=-1.0))
    v = _veh(ds, "01-lower", 2)
    assert v["x"][0] == pytest.approx(52.0)  # 50 + 4 / 2
    assert v["y"][0] == pytest.approx(-21.5)  # -(20.5 + 1)
    assert v["vx"][0] == pytest.approx(20.0)
    assert v["vy"][0] == pytest.approx(-0.5)  # image-down is rightward for direction 2
    assert ds.meta.recordings["01-lower"].lane_boundaries == (-20.0, -24.0, -28.0)
    assert (v["lane_id"] == 1).all()  # laneId 5 = first lower lane = next to the median
    assert v["vehicle_class"][0] == "truck"
    assert ds.meta.recordings["01-lower"].speed_limit is None
    assert ds.meta.recordings["01-lower"].frame_rate == 25.0


def test_speed_limit_and_extra_columns_tolerated(tmp_path: Path) -> None:
    tracks = highd_track_rows(5, [1, 2], x0=10.0, y=21.0, vx_img=10.0, lane=6, extraCol=9)
    folder = write_highd_recording(tmp_path / "raw", speed_limit=33.33,
                                   tracks=tracks, metas=[{"id": 5, "class": "Car",
                                                          "drivingDirection": 2}],
                                   track_header=[*TRACKS_HEADER, "extraCol"])
    ds = read_highd(folder)
    assert ds.meta.recordings["01-lower"].speed_limit == pytest.approx(33.33)
    assert list(ds.meta.recordings) == ["01-lower"]  # no vehicle upstairs, no recording
    assert (ds.tracks["lane_id"] == 2).all()  # laneId 6 = second lower lane


def test_single_tracks_file_path(tmp_path: Path) -> None:
    folder = write_highd_recording(tmp_path / "raw")
    ds = read_highd(folder / "01_tracks.csv")
    assert len(ds.tracks) == 6


def _canonical(n_frames: int = 30) -> Dataset:
    rows = []
    for rec, tid, x0, y, v, lane, cls in (("07-lower", 1, 10.0, -2.0, 30.0, 1, "car"),
                                          ("07-lower", 2, 40.0, -2.0, 25.0, 1, "truck"),
                                          ("07-upper", 3, -300.0, 14.0, 20.0, 2, "bus")):
        f = np.arange(1, n_frames + 1)
        rows.append(pd.DataFrame({
            "recording_id": rec, "track_id": tid, "frame": f, "t": (f - 1) / 25.0,
            "x": x0 + v * (f - 1) / 25.0, "y": y + 0.01 * f, "vx": v, "vy": 0.25, "ax": 0.1,
            "ay": -0.05, "length": 4.5, "width": 1.8, "lane_id": lane, "vehicle_class": cls,
            "preceding_id": 2 if tid == 1 else 0, "following_id": 1 if tid == 2 else 0,
            "left_preceding_id": 0, "left_alongside_id": 0, "left_following_id": 0,
            "right_preceding_id": 0, "right_alongside_id": 0, "right_following_id": 0}))
    df = pd.concat(rows, ignore_index=True)
    recs = {"07-lower": RecordingMeta(25.0, (0.0, -4.0, -8.0), 100.0, 30.0, 5.0),
            "07-upper": RecordingMeta(25.0, (16.0, 12.0, 8.0), 100.0, 30.0, -310.0)}
    return Dataset(df, DatasetMeta("test", "germany", recs))


def test_write_then_read_round_trip(tmp_path: Path) -> None:
    ds = _canonical()
    out = write_highd(ds, tmp_path / "hd", recording_number=7)
    assert sorted(p.name for p in out.iterdir()) == [
        "07_recordingMeta.csv", "07_tracks.csv", "07_tracksMeta.csv"]
    assert (out / "07_tracks.csv").read_text().splitlines()[0] == ",".join(TRACKS_HEADER)
    back = read_highd(out)
    a, b = ds.tracks, back.tracks
    assert list(b["recording_id"]) == list(a["recording_id"])
    for c in a.columns:
        if c in ("recording_id", "vehicle_class"):
            assert list(b[c]) == list(a[c]), c
        else:
            np.testing.assert_allclose(b[c].to_numpy(), a[c].to_numpy(), atol=1e-9, err_msg=c)
    for name, rm in ds.meta.recordings.items():
        assert back.meta.recordings[name].lane_boundaries == rm.lane_boundaries
        assert back.meta.recordings[name].speed_limit == rm.speed_limit
    meta = pd.read_csv(out / "07_tracksMeta.csv")
    assert list(meta["class"]) == ["Car", "Truck", "Bus"]
    assert list(meta["drivingDirection"]) == [2, 2, 1]
    # vehicle 1 follows vehicle 2: front-to-front 30 m at frame 1, closing at 5 m/s
    tr = pd.read_csv(out / "07_tracks.csv")
    first = tr[(tr["id"] == 1) & (tr["frame"] == 1)].iloc[0]
    assert first["dhw"] == pytest.approx(30.0)
    assert first["ttc"] == pytest.approx((30.0 - 4.5) / 5.0)


def test_writer_puts_other_recordings_on_the_lower_carriageway(tmp_path: Path) -> None:
    ds = _canonical().filter(recordings=["07-lower"])
    df = ds.tracks.assign(recording_id="sumo")
    other = Dataset(df, DatasetMeta("sumo-fcd", "x", {"sumo": ds.meta.recordings["07-lower"]}))
    back = read_highd(write_highd(other, tmp_path / "hd"))
    assert list(back.meta.recordings) == ["01-lower"]
    np.testing.assert_allclose(back.tracks["y"], df["y"])
    np.testing.assert_allclose(back.tracks["vx"], df["vx"])


def test_ad4che_classes_offmain_and_extra_columns(tmp_path: Path) -> None:
    header = [*TRACKS_HEADER, "orientation", "ego_offset"]
    tracks = (highd_track_rows(1, [1, 2], x0=10.0, y=20.5, vx_img=10.0, lane=5, rate=30.0,
                               orientation=0.1, ego_offset=0.2)
              + highd_track_rows(2, [1, 2], x0=30.0, y=24.5, vx_img=10.0, lane=101, rate=30.0,
                                 orientation=0.0, ego_offset=0.0))
    metas = [{"id": 1, "class": "BUS", "drivingDirection": 2},
             {"id": 2, "class": "car", "drivingDirection": 2}]
    folder = write_highd_recording(tmp_path / "DJI_0001", rate=30.0, tracks=tracks, metas=metas,
                                   track_header=header)
    ds = read_ad4che(tmp_path)  # searched recursively
    assert ds.meta.culture == "china"
    assert ds.meta.recordings["01-lower"].frame_rate == 30.0
    v1, v2 = _veh(ds, "01-lower", 1), _veh(ds, "01-lower", 2)
    assert v1["vehicle_class"][0] == "bus" and v2["vehicle_class"][0] == "car"
    assert v1["on_main_line"].all() and not v2["on_main_line"].any()
    assert (v1["lane_id"] == 1).all() and (v2["lane_id"] == 0).all()
    assert v1["t"][1] == pytest.approx(1 / 30)
    assert folder.is_dir()


def test_ad4che_without_lane_markings_derives_lanes(tmp_path: Path) -> None:
    rec_header = [c for c in RECORDING_META_HEADER
                  if c not in ("upperLaneMarkings", "lowerLaneMarkings")]
    tracks = (highd_track_rows(1, [1, 2], x0=10.0, y=21.0, vx_img=10.0, width=2.0, lane=2)
              + highd_track_rows(2, [1, 2], x0=30.0, y=24.5, vx_img=10.0, width=2.0, lane=3))
    metas = [{"id": 1, "class": "car", "drivingDirection": 2},
             {"id": 2, "class": "truck", "drivingDirection": 2}]
    ds = read_ad4che(write_highd_recording(tmp_path / "r", tracks=tracks, metas=metas,
                                           rec_header=rec_header))
    # centres at image y 22 and 25.5 -> canonical -22 (left lane) and -25.5 (right lane)
    assert list(_veh(ds, "01-lower", 1)["lane_id"]) == [1, 1]
    assert list(_veh(ds, "01-lower", 2)["lane_id"]) == [2, 2]
    b = ds.meta.recordings["01-lower"].lane_boundaries
    np.testing.assert_allclose(b, [-20.25, -23.75, -27.25])
    assert ds.meta.extra["derived_lanes_01"] == ["lower"]


def test_the_old_import_paths_give_the_same_readers() -> None:
    from dlirl.data import highd, ngsim, readers, sumo_fcd
    from dlirl.data.formats import ngsim as f_ngsim
    from dlirl.data.formats import sumo_fcd as f_sumo

    assert (highd.read_highd, highd.read_ad4che, highd.write_highd) == (
        read_highd, read_ad4che, write_highd)
    assert highd.TRACKS_HEADER == TRACKS_HEADER
    assert ngsim.read_ngsim is f_ngsim.read_ngsim
    assert sumo_fcd.read_sumo_fcd is f_sumo.read_sumo_fcd
    assert [readers.get_reader(f) for f in ("highd", "ad4che", "ngsim", "sumo-fcd")] == [
        read_highd, read_ad4che, f_ngsim.read_ngsim, f_sumo.read_sumo_fcd]



@pytest.mark.parametrize(("column", "value", "match"), [
    ("height", "0", "vehicle size must be positive"),
    ("x", "nan", "missing, NaN or infinite value"),
    ("precedingId", "2.5", "not a whole number"),
])
def test_a_bad_value_deep_in_a_large_file_names_its_row(tmp_path: Path, column: str, value: str,
                                                         match: str) -> None:
    """XX_tracks.csv is parsed in blocks of about 1 MB and checked block by block; an error
    names the file's row all the same: here data row 20,001 of 24,000 (about 3 MB, the
    third block or later)."""
    out = write_highd(_canonical(n_frames=8000), tmp_path / "hd", recording_number=7)
    path = out / "07_tracks.csv"
    lines = path.read_text().splitlines()
    assert len(lines) == 24_001 and path.stat().st_size > 2_500_000
    k = TRACKS_HEADER.index(column)
    fields = lines[20_001].split(",")
    fields[k] = value
    lines[20_001] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match=rf"07_tracks.csv.*'{column}'.*row 20001.*|"
                                              rf"07_tracks.csv.*row 20001.*'{column}'") as err:
        read_highd(out)
    assert match in str(err.value)
