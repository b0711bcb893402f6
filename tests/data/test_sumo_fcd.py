"""SUMO FCD reader: hand-written CSV and XML fixtures whose canonical values are known."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dlirl.cli import main
from dlirl.data.formats.sumo_fcd import SumoRoad, VehicleType, read_sumo_fcd, read_vtypes
from dlirl.errors import DataFormatError

HEADER = ("timestep_time;vehicle_id;vehicle_x;vehicle_y;vehicle_angle;vehicle_type;"
          "vehicle_speed;vehicle_lane;vehicle_acceleration;vehicle_accelerationLat;"
          "vehicle_posLat;vehicle_speedLat;vehicle_extra")
# Road along +x, 3 lanes of 3.5 m below y = 0 (SUMO lane index 0 = rightmost, y -8.75).
# Vehicle "a" (car, 5 m) drives in lane index 2 (leftmost) at 20 m/s; vehicle "b" (truck,
# 12 m) changes from index 0 to index 1 at 1 m/s to the left; an empty timestep comes first.
ROWS = [
    "0.00;;;;;;;;;;;;",
    "0.50;a;25.00;-1.75;90.00;car;20.00;main_2;0.50;0.00;0.00;0.00;x",
    "0.50;b;40.00;-8.75;90.00;trk;15.00;main_0;0.00;0.00;0.00;0.00;x",
    "1.00;a;35.00;-1.75;90.00;car;20.00;main_2;0.50;0.00;0.00;0.00;x",
    "1.00;b;47.50;-8.25;93.81;trk;15.00;main_0;0.00;0.20;0.50;1.00;x",
    "1.50;a;45.00;-1.75;90.00;car;20.00;main_2;0.50;0.00;0.00;0.00;x",
    "1.50;b;55.00;-7.75;93.81;trk;15.00;main_1;0.00;0.00;-2.50;1.00;x",
    "1.50;c;10.00;-5.25;90.00;car;20.00;:junction_0;0.00;0.00;0.00;0.00;x",
]
VTYPES = {"car": VehicleType(5.0, 1.8, "car", "moderate"),
          "trk": VehicleType(12.0, 2.5, "truck", "conservative")}
ROAD = SumoRoad(lane_boundaries=(0.0, -3.5, -7.0, -10.5), road_length=1000.0,
                speed_limit=30.0, edges=("main",), recording_id="r1")


def _write(tmp_path: Path, rows: list[str], header: str = HEADER, name: str = "fcd.csv") -> Path:
    p = tmp_path / name
    p.write_text("\n".join([header, *rows]) + "\n")
    return p


def _xml(tmp_path: Path) -> Path:
    p = tmp_path / "fcd.xml"
    p.write_text("""<?xml version="1.0" encoding="UTF-8"?>
<fcd-export>
    <timestep time="0.00"/>
    <timestep time="0.50">
        <vehicle id="a" x="25.00" y="-1.75" angle="90.00" type="car" speed="20.00" lane="main_2" acceleration="0.50" accelerationLat="0.00" posLat="0.00" speedLat="0.00"/>
        <vehicle id="b" x="40.00" y="-8.75" angle="90.00" type="trk" speed="15.00" lane="main_0" acceleration="0.00" accelerationLat="0.00" posLat="0.00" speedLat="0.00"/>
    </timestep>
    <timestep time="1.00">
        <vehicle id="a" x="35.00" y="-1.75" angle="90.00" type="car" speed="20.00" lane="main_2" acceleration="0.50" accelerationLat="0.00" posLat="0.00" speedLat="0.00"/>
        <vehicle id="b" x="47.50" y="-8.25" angle="93.81" type="trk" speed="15.00" lane="main_0" acceleration="0.00" accelerationLat="0.20" posLat="0.50" speedLat="1.00"/>
    </timestep>
    <timestep time="1.50">
        <vehicle id="a" x="45.00" y="-1.75" angle="90.00" type="car" speed="20.00" lane="main_2" acceleration="0.50" accelerationLat="0.00" posLat="0.00" speedLat="0.00"/>
        <vehicle id="b" x="55.00" y="-7.75" angle="93.81" type="trk" speed="15.00" lane="main_1" acceleration="0.00" accelerationLat="0.00" posLat="-2.50" speedLat="1.00"/>
        <vehicle id="c" x="10.00" y="-5.25" angle="90.00" type="car" speed="20.00" lane=":junction_0" acceleration="0.00" accelerationLat="0.00" posLat="0.00" speedLat="0.00"/>
    </timestep>
</fcd-export>
""")
    return p


@pytest.mark.parametrize("fmt", ["csv", "xml"])
def test_canonical_values_known_by_hand(tmp_path: Path, fmt: str) -> None:
    path = _write(tmp_path, ROWS) if fmt == "csv" else _xml(tmp_path)
    ds = read_sumo_fcd(path, culture="testland", road=ROAD, vtypes=VTYPES)
    df = ds.tracks
    assert ds.meta.culture == "testland" and ds.meta.source_format == "sumo-fcd"
    rec = ds.meta.recordings["r1"]
    assert rec.frame_rate == 2.0  # 0.5 s steps
    assert rec.lane_boundaries == (0.0, -3.5, -7.0, -10.5)
    # the internal-lane vehicle "c" is dropped; "a" appears first -> track 1
    assert sorted(df["track_id"].unique()) == [1, 2]
    a, b = df[df.track_id == 1], df[df.track_id == 2]
    np.testing.assert_allclose(a["x"], [22.5, 32.5, 42.5])  # front bumper - 5/2
    np.testing.assert_allclose(b["x"], [34.0, 41.5, 49.0])  # front bumper - 12/2
    np.testing.assert_allclose(b["y"], [-8.75, -8.25, -7.75])  # from y, not posLat
    np.testing.assert_allclose(b["vy"], [0.0, 1.0, 1.0])
    np.testing.assert_allclose(a["vx"], 20.0)
    np.testing.assert_allclose(a["ax"], 0.5)
    np.testing.assert_allclose(b["ay"], [0.0, 0.2, 0.0])
    assert a["lane_id"].tolist() == [1, 1, 1]  # SUMO index 2 of 3 = leftmost
    assert b["lane_id"].tolist() == [3, 3, 2]  # index 0 = rightmost, then index 1
    assert a["frame"].tolist() == [1, 2, 3] and a["t"].tolist() == [0.5, 1.0, 1.5]
    assert b["vehicle_class"].iloc[0] == "truck" and b["length"].iloc[0] == 12.0
    assert b["width"].iloc[0] == 2.5
    assert set(a["driver_type"]) == {"moderate"} and set(b["driver_type"]) == {"conservative"}


def test_vtypes_from_route_file_and_inferred_lanes(tmp_path: Path) -> None:
    routes = tmp_path / "r.rou.xml"
    routes.write_text("""<routes><vTypeDistribution id="d">
      <vType id="car" vClass="passenger" length="4.5" width="1.7" probability="0.5">
        <param key="driverType" value="aggressive"/></vType>
      <vType id="trk" vClass="truck" probability="0.5"/>
    </vTypeDistribution></routes>""")
    types = read_vtypes(routes)
    assert types["car"] == VehicleType(4.5, 1.7, "car", "aggressive")
    assert types["trk"] == VehicleType(7.1, 2.4, "truck", None)  # SUMO's truck defaults
    ds = read_sumo_fcd(_write(tmp_path, ROWS), vtypes=routes)
    df = ds.tracks
    assert df.loc[df.track_id == 1, "x"].iloc[0] == pytest.approx(25.0 - 2.25)
    # without a road: lanes 0..2 seen on edge main -> 3 lanes, centres -1.75, -5.25?, -8.75
    bounds = ds.meta.recordings["fcd"].lane_boundaries
    assert len(bounds) == 4 and bounds[0] > bounds[-1]
    assert set(df["driver_type"]) == {"aggressive", "unknown"}


def test_default_vehicle_type_without_vtypes(tmp_path: Path) -> None:
    df = read_sumo_fcd(_write(tmp_path, ROWS), road=ROAD).tracks
    assert set(df["length"]) == {5.0} and set(df["vehicle_class"]) == {"car"}
    assert "driver_type" not in df.columns


@pytest.mark.parametrize(
    ("rows", "header", "needle"),
    [
        (ROWS[:2] + ["1.00;a;abc;-1.75;90.00;car;20.00;main_2;0.5;0;0;0;x"], HEADER,
         "column 'vehicle_x', row 3: not a finite number: 'abc'"),
        (ROWS[:2] + ["1.00;a;35.00;-1.75;90.00;car;;main_2;0.5;0;0;0;x"], HEADER,
         "column 'vehicle_speed', row 3: missing value"),
        (ROWS[:2], HEADER.replace("vehicle_lane", "vehicle_lanez"),
         "column 'vehicle_lane': missing required column"),
        (ROWS[:2] + ["1.00;a;35.00;-1.75;90.00;car;20.00;main;0.5;0;0;0;x"], HEADER,
         "column 'vehicle_lane', row 3: not a SUMO lane id"),
        (ROWS[:2] + [ROWS[1]], HEADER, "row 3: vehicle 'a' appears twice"),
        (ROWS[:2] + ["1.00;a;35.00;-1.75;90.00;bus;20.00;main_2;0.5;0;0;0;x"], HEADER,
         "column 'vehicle_type', row 3: vehicle type 'bus' is not among"),
        (ROWS[:2] + ["1.00;a;35.00;-1.75;90.00;car;20.00;main_7;0.5;0;0;0;x"], HEADER,
         "row 3: lane index 7 beyond the road's 3 lanes"),
    ],
)
def test_bad_csv_names_file_column_row(tmp_path: Path, rows: list[str], header: str,
                                       needle: str) -> None:
    path = _write(tmp_path, rows, header)
    with pytest.raises(DataFormatError) as exc:
        read_sumo_fcd(path, road=ROAD, vtypes=VTYPES)
    assert str(path) in str(exc.value) and needle in str(exc.value)


def test_bad_xml_and_truncated_files(tmp_path: Path) -> None:
    p = _xml(tmp_path)
    p.write_text(p.read_text()[:600])  # cut mid-element
    with pytest.raises(DataFormatError, match="not valid XML"):
        read_sumo_fcd(p)
    q = tmp_path / "other.xml"
    q.write_text("<routes/>")
    with pytest.raises(DataFormatError, match="not <fcd-export>"):
        read_sumo_fcd(q)
    r = _write(tmp_path, [ROWS[1], "0.50;b;40.00"], name="short.csv")  # truncated last line
    with pytest.raises(DataFormatError, match=r"short\.csv"):
        read_sumo_fcd(r, road=ROAD)
    with pytest.raises(DataFormatError, match="no such file"):
        read_sumo_fcd(tmp_path / "missing.csv")


def test_road_not_along_x_is_refused(tmp_path: Path) -> None:
    rows = [r.replace(";90.00;", ";0.00;").replace(";93.81;", ";0.00;") for r in ROWS]
    with pytest.raises(DataFormatError, match=r"along \+x"):
        read_sumo_fcd(_write(tmp_path, rows), road=ROAD)


def test_ingest_cli_reads_sumo_fcd(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The readers registry imports this reader lazily for --format sumo-fcd."""
    path = _write(tmp_path, ROWS)
    out = tmp_path / "ds"
    assert main(["ingest", "--format", "sumo-fcd", str(path), "-o", str(out)]) == 0
    assert (out / "tracks.parquet").is_file()
    bad = _write(tmp_path, ROWS[:2] + ["1.00;a;abc;-1.75;90.00;car;20.00;main_2;0.5;0;0;0;x"],
                 name="bad.csv")
    out2 = tmp_path / "ds2"
    assert main(["ingest", "--format", "sumo-fcd", str(bad), "-o", str(out2)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "vehicle_x" in err[0] and not out2.exists()
