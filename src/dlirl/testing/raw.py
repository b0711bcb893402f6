"""Raw-layout fixtures written by hand (highD/AD4CHE and NGSIM), with values known by hand."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dlirl.data.formats.levelx import RECORDING_META_HEADER, TRACKS_HEADER, TRACKS_META_HEADER
from dlirl.data.formats.ngsim import ORIGINAL_COLUMNS

UPPER_MARKINGS = "8.0;12.0;16.0"  # two upper lanes: laneIds 2 (8-12 m) and 3 (12-16 m)
LOWER_MARKINGS = "20.0;24.0;28.0"  # two lower lanes: laneIds 5 (20-24 m) and 6 (24-28 m)


def _csv(path: Path, header: Sequence[str], rows: list[dict[str, Any]]) -> None:
    lines = [",".join(header)]
    for r in rows:
        lines.append(",".join(str(r.get(c, 0)) for c in header))
    path.write_text("\n".join(lines) + "\n")


def highd_track_rows(vid: int, frames: Sequence[int], *, x0: float, y: float, vx_img: float,
                     vy_img: float = 0.0, length: float = 5.0, width: float = 2.0, lane: int,
                     rate: float = 25.0, **extra: Any) -> list[dict[str, Any]]:
    """Rows of one vehicle: upper-left corner x advancing by vx_img / rate per frame."""
    rows = []
    for k, f in enumerate(frames):
        rows.append({"frame": f, "id": vid, "x": x0 + vx_img * k / rate, "y": y + vy_img * k / rate,
                     "width": length, "height": width, "xVelocity": vx_img, "yVelocity": vy_img,
                     "xAcceleration": 0.0, "yAcceleration": 0.0, "laneId": lane, **extra})
    return rows


def write_highd_recording(folder: Path, prefix: str = "01", *, rate: float = 25.0,
                          tracks: list[dict[str, Any]] | None = None,
                          metas: list[dict[str, Any]] | None = None,
                          speed_limit: float = -1.0, upper: str = UPPER_MARKINGS,
                          lower: str = LOWER_MARKINGS,
                          track_header: Sequence[str] = TRACKS_HEADER,
                          rec_header: Sequence[str] = RECORDING_META_HEADER) -> Path:
    """A highD-layout recording; default: vehicle 1 on the upper carriageway (direction 1,
    driving toward smaller image x) in the lane next to the median, vehicle 2 on the lower."""
    folder.mkdir(parents=True, exist_ok=True)
    if tracks is None:
        tracks = (highd_track_rows(1, [1, 2, 3], x0=100.0, y=12.5, vx_img=-30.0, vy_img=0.5,
                                   lane=3, followingId=0, leftFollowingId=7)
                  + highd_track_rows(2, [2, 3, 4], x0=50.0, y=20.5, vx_img=20.0, vy_img=0.5,
                                     length=4.0, lane=5, precedingId=0))
    if metas is None:
        metas = [{"id": 1, "class": "Car", "drivingDirection": 1},
                 {"id": 2, "class": "Truck", "drivingDirection": 2}]
    _csv(folder / f"{prefix}_tracks.csv", track_header, tracks)
    _csv(folder / f"{prefix}_tracksMeta.csv", TRACKS_META_HEADER, metas)
    _csv(folder / f"{prefix}_recordingMeta.csv", rec_header, [{
        "id": 1, "frameRate": rate, "locationId": 2, "speedLimit": speed_limit,
        "month": "09.2017", "weekDay": "Tue", "startTime": "08:38", "duration": "9.015600e+02",
        "upperLaneMarkings": upper, "lowerLaneMarkings": lower}])
    return folder


def ngsim_rows(vid: int, frames: Sequence[int], *, y0_ft: float, v_ftps: float, x_ft: float,
               lane: int, length_ft: float = 15.0, width_ft: float = 6.0, cls: int = 2,
               base_ms: int = 1113433136100 - 100 * 100) -> list[dict[str, Any]]:
    """NGSIM rows of one vehicle at constant speed (Local_Y = front-centre, ft)."""
    rows = []
    for k, f in enumerate(frames):
        rows.append({"Vehicle_ID": vid, "Frame_ID": f, "Total_Frames": len(frames),
                     "Global_Time": base_ms + 100 * f, "Local_X": x_ft,
                     "Local_Y": y0_ft + v_ftps * k / 10.0, "Global_X": 6042000.0,
                     "Global_Y": 2133000.0, "v_Length": length_ft, "v_Width": width_ft,
                     "v_Class": cls, "v_Vel": v_ftps, "v_Acc": 0.0, "Lane_ID": lane,
                     "Preceding": 0, "Following": 0, "Space_Headway": 0.0,
                     "Time_Headway": 0.0})
    return rows


def default_ngsim_rows() -> list[dict[str, Any]]:
    """Vehicle 1 at 50 ft/s in lane 1 (Local_X 6 ft), vehicle 2 at 30 ft/s in lane 2 (18 ft)."""
    return (ngsim_rows(1, range(100, 140), y0_ft=100.0, v_ftps=50.0, x_ft=6.0, lane=1)
            + ngsim_rows(2, range(100, 140), y0_ft=40.0, v_ftps=30.0, x_ft=18.0, lane=2,
                         cls=3, length_ft=40.0, width_ft=8.5))


def write_ngsim_original(path: Path, rows: list[dict[str, Any]] | None = None) -> Path:
    rows = default_ngsim_rows() if rows is None else rows
    path.write_text("\n".join("   ".join(str(r[c]) for c in ORIGINAL_COLUMNS) for r in rows) + "\n")
    return path


DTG_HEADER = ("Vehicle_ID,Frame_ID,Total_Frames,Global_Time,Local_X,Local_Y,Global_X,Global_Y,"
              "v_length,v_Width,v_Class,v_Vel,v_Acc,Lane_ID,O_Zone,D_Zone,Int_ID,Section_ID,"
              "Direction,Movement,Preceding,Following,Space_Headway,Time_Headway,Location"
              ).split(",")


def write_ngsim_dtg(path: Path, rows: list[dict[str, Any]] | None = None,
                    location: str = "us-101") -> Path:
    """The 25-column data.transportation.gov layout (empty O_Zone ... Movement, as freeways)."""
    rows = default_ngsim_rows() if rows is None else rows
    lines = [",".join(DTG_HEADER)]
    for r in rows:
        vals = {**r, "v_length": r["v_Length"], "Location": location}
        lines.append(",".join("" if c in ("O_Zone", "D_Zone", "Int_ID", "Section_ID",
                                          "Direction", "Movement") else str(vals[c])
                              for c in DTG_HEADER))
    path.write_text("\n".join(lines) + "\n")
    return path
