"""The highD layout shared by highD and AD4CHE (docs/data.md, "highD" and "AD4CHE"): files
``XX_tracks.csv``, ``XX_tracksMeta.csv``, ``XX_recordingMeta.csv`` per recording, read into
the canonical dataset in named steps (recording meta, vehicle meta, tracks, lanes, rows). What
differs between the datasets is data, a ``Layout``, not branches.

Conversions (see docs/data.md, "highD"):

* x, y in the files are the **upper-left corner** of the bounding box in image axes (x right,
  y down); ``width`` is the vehicle length, ``height`` its width. The centre is the corner plus
  half the size.
* Each carriageway becomes its own recording (``"01-upper"`` for drivingDirection 1, which
  drives toward smaller image x, ``"01-lower"`` for drivingDirection 2). x points along the
  direction of travel and y to the driver's left: direction 2 maps (x, y) -> (x, -y), direction
  1 (a half turn) maps (x, y) -> (-x, y). Velocities and accelerations turn the same way, so
  every vehicle drives with vx > 0.
* Lane markings (image y) become ``lane_boundaries`` sorted left to right in the direction of
  travel. highD's laneId counts the marked areas of the whole image from the top, so with n
  upper markings the upper lanes are ids 2..n and the lower lanes n+2..n+m; they are renumbered
  1 = leftmost lane in the direction of travel (the lane next to the median), 0 = none.
* Neighbour ids are kept unchanged as the canonical ``*_id`` columns (0 = none): highD defines
  left/right relative to each vehicle's own direction of travel, which is the canonical frame.
* ``t = (frame - 1) / frameRate`` (highD frames start at 1; a file with frame 0 starts t at 0).
* ``road_length``/``x_start`` come from the observed extent of the vehicles' boxes along x;
  ``speedLimit`` -1 becomes ``None``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from dlirl.data._csv import (
    check_integer,
    check_track_order,
    gather,
    header_of,
    in_chunks,
    read_column_chunks,
    read_columns,
)
from dlirl.data.dataset import (
    NEIGHBOUR_COLUMNS,
    Dataset,
    DatasetColumns,
    DatasetMeta,
    RecordingMeta,
    assign_lanes,
)
from dlirl.errors import DataFormatError

#: The literal highD ``XX_tracks.csv`` header (docs/data.md, "highD").
TRACKS_HEADER = (
    "frame,id,x,y,width,height,xVelocity,yVelocity,xAcceleration,yAcceleration,"
    "frontSightDistance,backSightDistance,dhw,thw,ttc,precedingXVelocity,precedingId,"
    "followingId,leftPrecedingId,leftAlongsideId,leftFollowingId,rightPrecedingId,"
    "rightAlongsideId,rightFollowingId,laneId"
).split(",")
TRACKS_META_HEADER = (
    "id,width,height,initialFrame,finalFrame,numFrames,class,drivingDirection,"
    "traveledDistance,minXVelocity,maxXVelocity,meanXVelocity,minDHW,minTHW,minTTC,"
    "numLaneChanges"
).split(",")
RECORDING_META_HEADER = (
    "id,frameRate,locationId,speedLimit,month,weekDay,startTime,duration,totalDrivenDistance,"
    "totalDrivenTime,numVehicles,numCars,numTrucks,upperLaneMarkings,lowerLaneMarkings"
).split(",")

#: highD neighbour column -> canonical neighbour column.
NEIGHBOUR_MAP: dict[str, str] = dict(zip(
    ("precedingId", "followingId", "leftPrecedingId", "leftAlongsideId", "leftFollowingId",
     "rightPrecedingId", "rightAlongsideId", "rightFollowingId"),
    NEIGHBOUR_COLUMNS, strict=True))

_TRACK_NUMERIC = ("frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity",
                  "xAcceleration", "yAcceleration", "laneId")
_SIDE = {1: "upper", 2: "lower"}
CLASSES = ("car", "truck", "bus", "motorcycle")


@dataclass(frozen=True)
class Layout:
    """How one dataset fills the highD layout."""

    name: str  # the format's name: the dataset's source_format and meta "reader"
    markings_required: bool  # recordingMeta must have upperLaneMarkings / lowerLaneMarkings
    strip_classes: bool  # vehicle classes may carry surrounding spaces
    lanes_from_position: bool  # lane_id from the centre's y (else: renumbered laneId)
    main_line_max_lane: int | None = None  # laneId >= this: off the main line (lane 0)
    lanes_note: str | None = None  # how lanes were found, recorded in the dataset's meta


# ----------------------------------------------------------------------------- finding files
def find_recordings(path: str | Path) -> list[tuple[str, Path, Path, Path]]:
    """(prefix, tracks, tracksMeta, recordingMeta) for every ``XX_tracks.csv`` under ``path``
    (a folder, searched recursively, or one ``XX_tracks.csv``), sorted by prefix."""
    path = Path(path)
    if path.is_file():
        if not path.name.endswith("_tracks.csv"):
            raise DataFormatError("expected an XX_tracks.csv file or a folder of recordings",
                                  file=path)
        files = [path]
    elif path.is_dir():
        files = sorted(path.rglob("*_tracks.csv"))
        if not files:
            raise DataFormatError("no XX_tracks.csv file in this folder", file=path)
    else:
        raise DataFormatError("no such file or folder", file=path)
    out = []
    seen: set[str] = set()
    for f in files:
        prefix = f.name[: -len("_tracks.csv")]
        if prefix in seen:
            raise DataFormatError(f"recording {prefix!r} appears twice", file=f)
        seen.add(prefix)
        meta = f.with_name(f"{prefix}_tracksMeta.csv")
        rec = f.with_name(f"{prefix}_recordingMeta.csv")
        for p in (meta, rec):
            if not p.is_file():
                raise DataFormatError("missing file", file=p)
        out.append((prefix, f, meta, rec))
    return sorted(out, key=lambda r: r[0])


# ----------------------------------------------------------------------------- reading
def _markings(path: Path, column: str, value: Any) -> np.ndarray:
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return np.zeros(0)
    text = str(value).strip()
    if not text:
        return np.zeros(0)
    try:
        out = np.array([float(v) for v in text.split(";") if v.strip()], dtype=np.float64)
    except ValueError:
        raise DataFormatError(f"lane markings must be ';'-separated numbers, got {text[:40]!r}",
                              file=path, column=column, row=1) from None
    if not np.isfinite(out).all():
        raise DataFormatError("lane marking is not finite", file=path, column=column, row=1)
    if np.unique(out).size != out.size:  # two markings at one y: a lane of zero width
        raise DataFormatError(f"lane markings repeat a value: {text[:40]!r}", file=path,
                              column=column, row=1)
    return np.sort(out)


def _derived_boundaries(y: np.ndarray, lane_raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boundaries (descending) and lane ids from lateral positions when no markings are given:
    the median y of each raw lane id, ordered left to right; boundaries midway between
    neighbouring lanes, outer edges half a median lane spacing (3.5 m for one lane) outside."""
    import pandas as pd

    _, inv = np.unique(lane_raw, return_inverse=True)
    med = pd.Series(y).groupby(inv).median().to_numpy()
    order = np.argsort(-med)  # leftmost (largest y) first
    rank = np.empty_like(order)
    rank[order] = np.arange(1, len(order) + 1)
    m = med[order]
    spacing = float(np.median(-np.diff(m))) if len(m) > 1 else 3.5
    inner = (m[:-1] + m[1:]) / 2.0
    bounds = np.concatenate([[m[0] + spacing / 2], inner, [m[-1] - spacing / 2]])
    return bounds, rank[inv].astype(np.int64)


def _is_sorted(rec_code: np.ndarray, tid: np.ndarray, frame: np.ndarray) -> bool:
    """Whether rows are already in (carriageway, id, frame) order (then no sort is needed)."""
    if len(tid) < 2:
        return True
    d_rec, d_id, d_fr = np.diff(rec_code), np.diff(tid), np.diff(frame)
    return bool(np.all((d_rec > 0) | ((d_rec == 0) & ((d_id > 0) | ((d_id == 0) & (d_fr > 0))))))


def _recording_meta(rec_p: Path, layout: Layout
                    ) -> tuple[float, float | None, np.ndarray, np.ndarray]:
    """Frame rate (Hz), speed limit (m/s or None) and the upper and lower lane markings."""
    rec_cols = header_of(rec_p)
    if layout.markings_required:
        for c in ("upperLaneMarkings", "lowerLaneMarkings"):
            if c not in rec_cols:
                raise DataFormatError("missing column", file=rec_p, column=c)
    rec = read_columns(rec_p, numeric=["frameRate"], optional_numeric=["speedLimit"],
                       optional_strings=["upperLaneMarkings", "lowerLaneMarkings"],
                       allow_missing=["speedLimit"])
    rate = float(rec["frameRate"][0])
    if rate <= 0:
        raise DataFormatError(f"frameRate must be positive, got {rate}", file=rec_p,
                              column="frameRate", row=1)
    limit_raw = float(rec["speedLimit"][0]) if "speedLimit" in rec else -1.0
    limit = None if not np.isfinite(limit_raw) or limit_raw <= 0 else limit_raw
    up = _markings(rec_p, "upperLaneMarkings", rec.get("upperLaneMarkings", [None])[0])
    low = _markings(rec_p, "lowerLaneMarkings", rec.get("lowerLaneMarkings", [None])[0])
    return rate, limit, up, low


def _vehicle_meta(meta_p: Path, layout: Layout
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per vehicle of tracksMeta: the ids sorted, their order, directions and classes."""
    meta = read_columns(meta_p, numeric=["id", "drivingDirection"], strings=["class"])
    mid = check_integer(meta_p, "id", meta["id"])
    mdir = check_integer(meta_p, "drivingDirection", meta["drivingDirection"])
    bad = ~np.isin(mdir, (1, 2))
    if bad.any():
        r = int(np.flatnonzero(bad)[0]) + 1
        raise DataFormatError(f"drivingDirection must be 1 or 2, got {mdir[r - 1]}", file=meta_p,
                              column="drivingDirection", row=r)
    morder = np.argsort(mid, kind="stable")
    smid = mid[morder]
    dup = np.flatnonzero(smid[1:] == smid[:-1])
    if dup.size:
        raise DataFormatError(f"duplicate id {smid[dup[0]]}", file=meta_p, column="id",
                              row=int(morder[dup[0] + 1]) + 1)
    classes = np.char.lower(meta["class"].astype(str))
    if layout.strip_classes:
        classes = np.char.strip(classes)
    known = np.isin(classes, CLASSES)
    if not known.all():
        r = int(np.flatnonzero(~known)[0]) + 1
        raise DataFormatError(f"unknown vehicle class {meta['class'][r - 1]!r}", file=meta_p,
                              column="class", row=r)
    return smid, morder, mdir, classes


def _tracks(tracks_p: Path) -> tuple[dict[str, np.ndarray], dict[str, list[np.ndarray]], bool]:
    """The numeric columns of XX_tracks.csv, checked: the id, frame and laneId columns
    whole, the others as the parser's chunks (``read_column_chunks``), and whether the file
    has the neighbour ids."""
    header = set(header_of(tracks_p))
    have_nb = all(c in header for c in NEIGHBOUR_MAP)
    if not have_nb and any(c in header for c in NEIGHBOUR_MAP):  # all eight or none
        missing = next(c for c in NEIGHBOUR_MAP if c not in header)
        raise DataFormatError("missing column (the file has some of the eight neighbour-id "
                              "columns but not this one)", file=tracks_p, column=missing)
    tr = read_column_chunks(tracks_p, numeric=_TRACK_NUMERIC,
                            optional_numeric=list(NEIGHBOUR_MAP) if have_nb else [],
                            integers=("frame", "id", "laneId", *NEIGHBOUR_MAP))
    whole = {c: check_integer(tracks_p, c, gather(tr.pop(c))) for c in ("id", "frame", "laneId")}
    for c in ("width", "height"):
        in_chunks(tracks_p, c, tr[c], _positive)
    check_track_order(tracks_p, whole["id"], whole["frame"], id_col="id", frame_col="frame")
    if have_nb:
        for c in NEIGHBOUR_MAP:
            tr[c] = in_chunks(tracks_p, c, tr[c], check_integer)
    return whole, tr, have_nb


def _positive(path: Path, name: str, size: np.ndarray) -> np.ndarray:
    if (size <= 0).any():
        r = int(np.flatnonzero(size <= 0)[0]) + 1
        raise DataFormatError(f"vehicle size must be positive, got {size[r - 1]}",
                              file=path, column=name, row=r)
    return size


def _lanes(layout: Layout, direction: np.ndarray, y: np.ndarray, lane_raw: np.ndarray,
           on_main: np.ndarray, up: np.ndarray, low: np.ndarray
           ) -> tuple[np.ndarray, dict[int, np.ndarray], list[str]]:
    """Canonical lane ids, boundaries per direction (descending y) and the carriageways whose
    lanes were derived from positions (no markings)."""
    up_b = np.sort(up)[::-1]  # upper: canonical y = +image y
    low_b = np.sort(-low)[::-1]  # lower: canonical y = -image y
    lane = np.zeros(len(y), dtype=np.int64)
    bounds: dict[int, np.ndarray] = {}
    derived: list[str] = []
    for d, b in ((1, up_b), (2, low_b)):
        sel = direction == d
        if not sel.any():
            continue
        if not layout.lanes_from_position:  # laneId counts the image's marked areas from the top
            n_up = len(up)
            cand = (n_up + 1 - lane_raw[sel]) if d == 1 else (lane_raw[sel] - (n_up + 1))
            n_lanes = max(len(b) - 1, 0)
            lane[sel] = np.where((cand >= 1) & (cand <= n_lanes), cand, 0)
            bounds[d] = b
        elif len(b) >= 2:  # with markings: lanes from the centre's position
            lane[sel] = np.where(on_main[sel], assign_lanes(y[sel], b), 0)
            bounds[d] = b
        else:  # without markings: lanes and boundaries from the laneIds' positions
            main = sel & on_main
            if main.any():
                bb, rank = _derived_boundaries(y[main], lane_raw[main])
                lane[main] = rank
                bounds[d] = bb
            else:
                bounds[d] = np.zeros(0)
            derived.append(_SIDE[d])
    return lane, bounds, derived


def _read_levelx(prefix: str, tracks_p: Path, meta_p: Path, rec_p: Path, layout: Layout,
                 culture: str) -> tuple[DatasetColumns, dict[str, Any]]:
    rate, limit, up, low = _recording_meta(rec_p, layout)
    smid, morder, mdir, classes = _vehicle_meta(meta_p, layout)
    whole, tr, have_nb = _tracks(tracks_p)
    tid, frame, lane_raw = whole["id"], whole["frame"], whole["laneId"]

    pos = np.searchsorted(smid, tid)
    pos_c = np.minimum(pos, len(smid) - 1)
    missing = smid[pos_c] != tid
    if missing.any():
        r = int(np.flatnonzero(missing)[0]) + 1
        raise DataFormatError(f"id {tid[r - 1]} has no row in {meta_p.name}", file=tracks_p,
                              column="id", row=r)
    mrow = morder[pos_c]
    direction = mdir[mrow]

    # the rows in canonical order, (carriageway, id, frame), "-lower" before "-upper": the
    # whole columns taken by ``order``, the chunked ones put there with one copy (``dest``)
    rec_code = (direction == 1).astype(np.int32)
    if _is_sorted(rec_code, tid, frame):
        order: np.ndarray | None = None
    elif _is_sorted(np.zeros_like(rec_code), tid, frame):  # highD: by id, carriageways mixed
        order = np.argsort(rec_code, kind="stable")
    else:
        order = np.lexsort((frame, tid, rec_code))
    dest = None
    if order is not None:
        dest = np.empty_like(order)
        dest[order] = np.arange(len(order))

    def take(a: np.ndarray) -> np.ndarray:
        return a if order is None else a[order]

    def ordered(chunks: list[np.ndarray]) -> np.ndarray:
        return gather(chunks, dest)

    tid, frame, lane_raw, direction, mrow = map(take, (tid, frame, lane_raw, direction, mrow))
    rec_code = take(rec_code)
    sign = np.where(direction == 1, -1.0, 1.0)
    length, width = ordered(tr["width"]), ordered(tr["height"])
    x = sign * (ordered(tr["x"]) + length / 2.0)
    y = -sign * (ordered(tr["y"]) + width / 2.0)
    on_main = (np.ones(len(tid), dtype=bool) if layout.main_line_max_lane is None
               else lane_raw < layout.main_line_max_lane)
    lane, bounds, derived = _lanes(layout, direction, y, lane_raw, on_main, up, low)

    f0 = min(1, int(frame.min()))
    cls_names, cls_codes = np.unique(classes, return_inverse=True)
    numbers: dict[str, np.ndarray] = {
        "track_id": tid,
        "frame": frame,
        "t": (frame - f0) / rate,
        "x": x,
        "y": y,
        "vx": sign * ordered(tr["xVelocity"]),
        "vy": -sign * ordered(tr["yVelocity"]),
        "ax": sign * ordered(tr["xAcceleration"]),
        "ay": -sign * ordered(tr["yAcceleration"]),
        "length": length,
        "width": width,
        "lane_id": lane,
    }
    if have_nb:
        for raw, canon in NEIGHBOUR_MAP.items():
            numbers[canon] = ordered(tr[raw])
    if layout.main_line_max_lane is not None:
        numbers["on_main_line"] = on_main
    sides = [d for d in (2, 1) if (direction == d).any()]  # "-lower" sorts before "-upper"
    rec_names = [f"{prefix}-{_SIDE[d]}" for d in sides]
    rec_of_row = (rec_code if len(sides) == 2 else np.zeros(len(tid), dtype=np.int32))
    strings = {"recording_id": (rec_of_row, rec_names),
               "vehicle_class": (cls_codes[mrow], [str(c) for c in cls_names])}
    recs: dict[str, RecordingMeta] = {}
    for d in (2, 1):
        sel = direction == d
        if not sel.any():
            continue
        lo = float(np.min(x[sel] - length[sel] / 2))
        hi = float(np.max(x[sel] + length[sel] / 2))
        recs[f"{prefix}-{_SIDE[d]}"] = RecordingMeta(
            frame_rate=rate, lane_boundaries=tuple(float(v) for v in bounds[d]),
            road_length=hi - lo, speed_limit=limit, x_start=lo)
    extra: dict[str, Any] = {"t_origin_frame": f0}
    if derived:
        extra[f"derived_lanes_{prefix}"] = derived
    meta = DatasetMeta(source_format=layout.name, culture=culture, recordings=recs, extra={})
    return DatasetColumns(numbers=numbers, strings=strings, meta=meta), extra


def read_levelx(path: str | Path, layout: Layout, culture: str) -> Dataset:
    """Every recording under ``path`` in the highD layout, read as ``layout`` says, as one
    validated canonical dataset."""
    import pandas as pd

    parts, extra = iter_levelx(path, layout, culture, validate=False)
    got = [p.to_dataset() for p in parts]
    tracks = got[0].tracks if len(got) == 1 else pd.concat([d.tracks for d in got],
                                                           ignore_index=True)
    recs = {k: v for d in got for k, v in d.meta.recordings.items()}
    ds = Dataset(tracks=tracks, meta=DatasetMeta(source_format=layout.name, culture=culture,
                                                 recordings=recs, extra=extra))
    ds.validate(file=Path(path))
    return ds


def iter_levelx(path: str | Path, layout: Layout, culture: str, *, validate: bool = True
                ) -> tuple[Iterator[DatasetColumns], dict[str, Any]]:
    """The recordings under ``path`` one file at a time, as numpy columns (no pandas; each
    validated, naming its ``XX_tracks.csv``, unless not ``validate``), for a writer that
    keeps one in memory at a time; and the meta ``extra`` of them all, complete once the
    iterator is exhausted."""
    found = find_recordings(path)
    extra: dict[str, Any] = {
        "reader": layout.name,
        "files": [],
        "conversion": "centre = upper-left corner + half size; direction 2: (x, -y), direction 1: "
                      "(-x, y); t = (frame - 1) / frameRate",
        "neighbours": "highD left/right are relative to each vehicle's direction of travel; kept "
                      "as is",
    }
    if layout.lanes_note is not None:
        extra["lanes"] = layout.lanes_note

    def parts() -> Iterator[DatasetColumns]:
        for prefix, tracks_p, meta_p, rec_p in found:
            part, e = _read_levelx(prefix, tracks_p, meta_p, rec_p, layout, culture)
            extra["files"].append(str(tracks_p))
            for k, v in e.items():
                if k == "t_origin_frame":
                    extra.setdefault(k, v)
                else:
                    extra[k] = v
            part.meta = replace(part.meta, extra=extra)
            if validate:
                part.validate(file=tracks_p)
            yield part

    return parts(), extra
