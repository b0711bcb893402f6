"""highD (and AD4CHE, which shares its layout) to the canonical dataset, and a highD writer.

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

import re
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.csv as pacsv

from dlirl.data._csv import check_integer, check_track_order, header_of, read_columns
from dlirl.data.dataset import (
    NEIGHBOUR_COLUMNS,
    Dataset,
    DatasetMeta,
    RecordingMeta,
    assign_lanes,
)
from dlirl.errors import DataFormatError
from dlirl.io import atomic_dir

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
_MAIN_LINE_MAX_LANE = 100  # AD4CHE: laneId >= 100 marks ramps and other non-mainline areas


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


def _read_levelx(prefix: str, tracks_p: Path, meta_p: Path, rec_p: Path, flavour: str,
                 ) -> tuple[pd.DataFrame, dict[str, RecordingMeta], dict[str, Any]]:
    rec_cols = header_of(rec_p)
    if flavour == "highd":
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
    if flavour == "ad4che":
        classes = np.char.strip(classes)
    known = np.isin(classes, ("car", "truck", "bus", "motorcycle"))
    if not known.all():
        r = int(np.flatnonzero(~known)[0]) + 1
        raise DataFormatError(f"unknown vehicle class {meta['class'][r - 1]!r}", file=meta_p,
                              column="class", row=r)

    header = set(header_of(tracks_p))
    have_nb = all(c in header for c in NEIGHBOUR_MAP)
    if not have_nb and any(c in header for c in NEIGHBOUR_MAP):  # all eight or none
        missing = next(c for c in NEIGHBOUR_MAP if c not in header)
        raise DataFormatError("missing column (the file has some of the eight neighbour-id "
                              "columns but not this one)", file=tracks_p, column=missing)
    tr = read_columns(tracks_p, numeric=_TRACK_NUMERIC,
                      optional_numeric=list(NEIGHBOUR_MAP) if have_nb else [])
    tid = check_integer(tracks_p, "id", tr["id"])
    frame = check_integer(tracks_p, "frame", tr["frame"])
    lane_raw = check_integer(tracks_p, "laneId", tr["laneId"])
    for c in ("width", "height"):
        if (tr[c] <= 0).any():
            r = int(np.flatnonzero(tr[c] <= 0)[0]) + 1
            raise DataFormatError(f"vehicle size must be positive, got {tr[c][r - 1]}",
                                  file=tracks_p, column=c, row=r)
    order = check_track_order(tracks_p, tid, frame, id_col="id", frame_col="frame")

    pos = np.searchsorted(smid, tid)
    pos_c = np.minimum(pos, len(smid) - 1)
    missing = smid[pos_c] != tid
    if missing.any():
        r = int(np.flatnonzero(missing)[0]) + 1
        raise DataFormatError(f"id {tid[r - 1]} has no row in {meta_p.name}", file=tracks_p,
                              column="id", row=r)
    mrow = morder[pos_c]
    direction = mdir[mrow]
    sign = np.where(direction == 1, -1.0, 1.0)
    length, width = tr["width"], tr["height"]
    x = sign * (tr["x"] + length / 2.0)
    y = -sign * (tr["y"] + width / 2.0)
    up_b = np.sort(up)[::-1]  # upper: canonical y = +image y
    low_b = np.sort(-low)[::-1]  # lower: canonical y = -image y
    on_main = lane_raw < _MAIN_LINE_MAX_LANE

    lane = np.zeros(len(tid), dtype=np.int64)
    bounds: dict[int, np.ndarray] = {}
    derived: list[str] = []
    for d, b in ((1, up_b), (2, low_b)):
        sel = direction == d
        if not sel.any():
            continue
        if flavour == "highd":
            n_up = len(up)
            cand = (n_up + 1 - lane_raw[sel]) if d == 1 else (lane_raw[sel] - (n_up + 1))
            n_lanes = max(len(b) - 1, 0)
            lane[sel] = np.where((cand >= 1) & (cand <= n_lanes), cand, 0)
            bounds[d] = b
        elif len(b) >= 2:  # AD4CHE with markings: lanes from the centre's position
            lane[sel] = np.where(on_main[sel], assign_lanes(y[sel], b), 0)
            bounds[d] = b
        else:  # AD4CHE without markings: lanes and boundaries from the laneIds' positions
            main = sel & on_main
            if main.any():
                bb, rank = _derived_boundaries(y[main], lane_raw[main])
                lane[main] = rank
                bounds[d] = bb
            else:
                bounds[d] = np.zeros(0)
            derived.append(_SIDE[d])

    rec_code = (direction == 1).astype(np.int32)  # "-lower" sorts before "-upper"
    sorted_already = _is_sorted(rec_code, tid, frame)
    if sorted_already:
        order = np.arange(len(tid))
    elif _is_sorted(np.zeros_like(rec_code), tid, frame):  # highD: by id, carriageways mixed
        order = np.argsort(rec_code, kind="stable")
    else:
        order = np.lexsort((frame, tid, rec_code))
    f0 = min(1, int(frame.min()))
    rec_str = pa.DictionaryArray.from_arrays(
        pa.array(rec_code[order]), pa.array([f"{prefix}-lower", f"{prefix}-upper"]),
    ).cast(pa.large_string())
    cols: dict[str, Any] = {
        "recording_id": None,
        "track_id": tid,
        "frame": frame,
        "t": (frame - f0) / rate,
        "x": x,
        "y": y,
        "vx": sign * tr["xVelocity"],
        "vy": -sign * tr["yVelocity"],
        "ax": sign * tr["xAcceleration"],
        "ay": -sign * tr["yAcceleration"],
        "length": length,
        "width": width,
        "lane_id": lane,
        "vehicle_class": classes.astype(object)[mrow],
    }
    if have_nb:
        for raw, canon in NEIGHBOUR_MAP.items():
            cols[canon] = check_integer(tracks_p, raw, tr[raw])
    if flavour == "ad4che":
        cols["on_main_line"] = on_main
    take = (lambda a: a) if sorted_already else (lambda a: a[order])
    df = pd.DataFrame({k: (pd.Series(rec_str, dtype="str") if v is None else take(np.asarray(v)))
                       for k, v in cols.items()}, copy=False)  # no block consolidation copy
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
    return df, recs, extra


def _read(path: str | Path, flavour: str, culture: str) -> Dataset:
    parts, recs = [], {}
    extra: dict[str, Any] = {
        "reader": flavour,
        "files": [],
        "conversion": "centre = upper-left corner + half size; direction 2: (x, -y), direction 1: "
                      "(-x, y); t = (frame - 1) / frameRate",
        "neighbours": "highD left/right are relative to each vehicle's direction of travel; kept "
                      "as is",
    }
    for prefix, tracks_p, meta_p, rec_p in find_recordings(path):
        df, r, e = _read_levelx(prefix, tracks_p, meta_p, rec_p, flavour)
        parts.append(df)
        recs.update(r)
        extra["files"].append(str(tracks_p))
        for k, v in e.items():
            if k == "t_origin_frame":
                extra.setdefault(k, v)
            else:
                extra[k] = v
    if flavour == "ad4che":
        extra["lanes"] = ("lane_id from the centre's y and the lane markings; laneId >= 100 -> "
                          "on_main_line False, lane_id 0; without markings, lanes ranked by the "
                          "median y of each laneId and boundaries midway between them")
    tracks = parts[0] if len(parts) == 1 else pd.concat(parts, ignore_index=True)
    ds = Dataset(tracks=tracks, meta=DatasetMeta(source_format=flavour, culture=culture,
                                                 recordings=recs, extra=extra))
    ds.validate(file=Path(path))
    return ds


def read_highd(path: str | Path, *, culture: str = "germany") -> Dataset:
    """Read highD recordings (a folder of ``XX_tracks.csv`` + metas, or one ``XX_tracks.csv``).

    Each carriageway becomes a recording ``"XX-upper"`` / ``"XX-lower"``. Raises
    DataFormatError naming file, column and 1-based data row on bad input.
    """
    return _read(path, "highd", culture)


def read_ad4che(path: str | Path, *, culture: str = "china") -> Dataset:
    """Read AD4CHE recordings (highD layout at 30 Hz; ``orientation``/``ego_offset`` ignored;
    classes case-insensitive; ``laneId >= 100`` -> ``on_main_line`` False and lane 0; missing
    lane markings tolerated). Searches folders recursively (``DJI_00NN/NN_tracks.csv``)."""
    return _read(path, "ad4che", culture)


# ----------------------------------------------------------------------------- writing
def _csv_bytes(df: pd.DataFrame, dest: Path, decimals: int | None = None) -> None:
    """Write ``df`` as CSV with the bare (unquoted) header line highD files have; float columns
    rounded to ``decimals`` places if given (real highD files have 2)."""
    if decimals is not None:
        df = df.assign(**{c: df[c].round(decimals) for c in df.columns
                          if df[c].dtype == np.float64})
    table = pa.Table.from_pandas(df, preserve_index=False)
    with open(dest, "wb") as fh:
        fh.write((",".join(df.columns) + "\n").encode())
        pacsv.write_csv(table, fh, write_options=pacsv.WriteOptions(
            include_header=False, quoting_style="none"))


def _group_recordings(ds: Dataset) -> list[tuple[str | None, str | None]]:
    """(upper recording, lower recording) per highD recording number to write."""
    names = sorted(ds.meta.recordings)
    pat = re.compile(r"^(.*)-(upper|lower)$")
    if names and all(pat.match(n) for n in names):
        prefixes = sorted({pat.match(n).group(1) for n in names})  # type: ignore[union-attr]
        return [(f"{p}-upper" if f"{p}-upper" in ds.meta.recordings else None,
                 f"{p}-lower" if f"{p}-lower" in ds.meta.recordings else None) for p in prefixes]
    return [(None, n) for n in names]


def _leader_values(g: pd.DataFrame) -> dict[str, np.ndarray]:
    """dhw (front to front), thw, ttc (bumper gap over closing speed), leader vx, by lookup of
    ``preceding_id`` at the same frame (sort + searchsorted); 0 where there is none."""
    n = len(g)
    out = {k: np.zeros(n) for k in ("dhw", "thw", "ttc", "lead_vx")}
    if "preceding_id" not in g.columns:
        return out
    tid, frame = g["track_id"].to_numpy(), g["frame"].to_numpy()
    span = int(frame.max()) - int(frame.min()) + 1
    key = tid * span + (frame - frame.min())
    order = np.argsort(key)
    skey = key[order]
    lead = g["preceding_id"].to_numpy()
    want = lead * span + (frame - frame.min())
    pos = np.minimum(np.searchsorted(skey, want), n - 1)
    ok = (lead > 0) & (skey[pos] == want)
    li = order[pos]
    x, L, vx = g["x"].to_numpy(), g["length"].to_numpy(), g["vx"].to_numpy()
    dhw = (x[li] + L[li] / 2) - (x + L / 2)
    gap = (x[li] - L[li] / 2) - (x + L / 2)
    closing = vx - vx[li]
    out["dhw"] = np.where(ok, dhw, 0.0)
    out["thw"] = np.where(ok & (vx > 0), dhw / np.where(vx > 0, vx, 1.0), 0.0)
    out["ttc"] = np.where(ok & (closing > 0), gap / np.where(closing > 0, closing, 1.0), 0.0)
    out["lead_vx"] = np.where(ok, vx[li], 0.0)
    return out


def write_highd(dataset: Dataset, out_dir: str | Path, recording_number: int = 1, *,
                decimals: int | None = None) -> Path:
    """Write ``dataset`` in the highD layout (``XX_tracks.csv``, ``XX_tracksMeta.csv``,
    ``XX_recordingMeta.csv``) into ``out_dir``, atomically.

    Recordings named ``"<p>-upper"``/``"<p>-lower"`` are written as the two carriageways of one
    highD recording per prefix; any other recording becomes the lower carriageway (direction 2)
    of its own recording number (``recording_number``, +1, ...). ``read_highd`` gives back the
    same canonical values (to floating-point rounding of corner = centre - half size) as long as
    t = (frame - 1) / frame_rate and track ids of the two carriageways do not clash (otherwise
    the lower carriageway's ids are shifted). ``decimals`` rounds the float columns of
    ``XX_tracks.csv`` as real highD files do (2); the round trip is then exact only to that
    precision. dhw/thw/ttc are derived from ``preceding_id``
    where present; front/back sight distances are to the observed road's ends; month, weekday
    and start time are placeholders.
    """
    dataset.validate()
    out_dir = Path(out_dir)
    with atomic_dir(out_dir) as tmp:
        for k, (up_name, low_name) in enumerate(_group_recordings(dataset)):
            _write_one(dataset, tmp, recording_number + k, up_name, low_name, decimals)
    return out_dir


def _write_one(ds: Dataset, tmp: Path, number: int, up_name: str | None,
               low_name: str | None, decimals: int | None) -> None:
    df_all = ds.tracks
    rid = df_all["recording_id"].to_numpy()
    parts, bounds_img, limits, rates = [], {}, [], set()
    shift = 0
    for d, name in ((1, up_name), (2, low_name)):
        if name is None:
            bounds_img[d] = np.zeros(0)
            continue
        rm = ds.meta.recordings[name]
        rates.add(rm.frame_rate)
        if rm.speed_limit is not None:
            limits.append(rm.speed_limit)
        g = df_all.loc[rid == name].reset_index(drop=True)
        b = np.asarray(rm.lane_boundaries, dtype=np.float64)
        bounds_img[d] = np.sort(b) if d == 1 else np.sort(-b)
        g = g.assign(_dir=d, _xs=rm.x_start, _xe=rm.x_start + rm.road_length)
        parts.append(g)
    if len(rates) > 1:
        raise DataFormatError(f"carriageways {up_name!r} and {low_name!r} have different frame "
                              "rates; highD holds one per recording")
    if len(parts) == 2:
        up_ids = set(parts[0]["track_id"].unique())
        if up_ids & set(parts[1]["track_id"].unique()):
            shift = int(max(up_ids))
            low = parts[1]
            low["track_id"] = low["track_id"] + shift
            for c in NEIGHBOUR_COLUMNS:
                if c in low.columns:
                    low[c] = np.where(low[c] > 0, low[c] + shift, 0)
    g = pd.concat(parts, ignore_index=True) if len(parts) > 1 else parts[0]
    rate = rates.pop()
    frame = g["frame"].to_numpy()
    if frame.min() < 1:  # highD frames start at 1
        frame = frame + (1 - frame.min())
    d = g["_dir"].to_numpy()
    sign = np.where(d == 1, -1.0, 1.0)
    x, y, L, W = (g[c].to_numpy() for c in ("x", "y", "length", "width"))
    n_up = len(bounds_img[1])
    lane = g["lane_id"].to_numpy()
    lane_id = np.where(d == 1, n_up + 1 - lane, lane + n_up + 1)
    lv = _leader_values(g)
    front = x + L / 2
    cols: dict[str, Any] = {
        "frame": frame,
        "id": g["track_id"].to_numpy(),
        "x": sign * x - L / 2,
        "y": -sign * y - W / 2,
        "width": L,
        "height": W,
        "xVelocity": sign * g["vx"].to_numpy(),
        "yVelocity": -sign * g["vy"].to_numpy(),
        "xAcceleration": sign * g["ax"].to_numpy(),
        "yAcceleration": -sign * g["ay"].to_numpy(),
        "frontSightDistance": np.maximum(g["_xe"].to_numpy() - front, 0.0),
        "backSightDistance": np.maximum(x - L / 2 - g["_xs"].to_numpy(), 0.0),
        "dhw": lv["dhw"],
        "thw": lv["thw"],
        "ttc": lv["ttc"],
        "precedingXVelocity": sign * lv["lead_vx"],
    }
    for raw, canon in NEIGHBOUR_MAP.items():
        cols[raw] = g[canon].to_numpy() if canon in g.columns else np.zeros(len(g), np.int64)
    cols["laneId"] = lane_id
    tracks = pd.DataFrame(cols)
    order = np.lexsort((tracks["frame"].to_numpy(), tracks["id"].to_numpy()))
    tracks = tracks.iloc[order].reset_index(drop=True)
    prefix = f"{number:02d}"
    _csv_bytes(tracks, tmp / f"{prefix}_tracks.csv", decimals)

    # tracksMeta: one row per vehicle (groupby over the sorted rows)
    tracks["_dir"] = d[order]
    tracks["_class"] = g["vehicle_class"].to_numpy()[order]
    tracks["_lc"] = np.r_[0, (np.diff(tracks["laneId"].to_numpy()) != 0)
                          & (np.diff(tracks["id"].to_numpy()) == 0)]
    for c in ("dhw", "thw", "ttc"):
        tracks[f"_{c}"] = np.where(tracks[c] > 0, tracks[c], np.nan)
    gb = tracks.groupby("id", sort=True)
    m = gb.agg(width=("width", "first"), height=("height", "first"),
               initialFrame=("frame", "min"), finalFrame=("frame", "max"),
               numFrames=("frame", "size"), cls=("_class", "first"),
               drivingDirection=("_dir", "first"), x0=("x", "first"), x1=("x", "last"),
               minXVelocity=("xVelocity", "min"), maxXVelocity=("xVelocity", "max"),
               meanXVelocity=("xVelocity", "mean"), minDHW=("_dhw", "min"),
               minTHW=("_thw", "min"), minTTC=("_ttc", "min"), numLaneChanges=("_lc", "sum"))
    meta = pd.DataFrame({
        "id": m.index.to_numpy(),
        "width": m["width"].to_numpy(), "height": m["height"].to_numpy(),
        "initialFrame": m["initialFrame"].to_numpy(), "finalFrame": m["finalFrame"].to_numpy(),
        "numFrames": m["numFrames"].to_numpy(),
        "class": [str(c).capitalize() for c in m["cls"]],
        "drivingDirection": m["drivingDirection"].to_numpy(),
        "traveledDistance": (m["x1"] - m["x0"]).abs().to_numpy(),
        "minXVelocity": m["minXVelocity"].to_numpy(), "maxXVelocity": m["maxXVelocity"].to_numpy(),
        "meanXVelocity": m["meanXVelocity"].to_numpy(),
        "minDHW": m["minDHW"].fillna(-1).to_numpy(), "minTHW": m["minTHW"].fillna(-1).to_numpy(),
        "minTTC": m["minTTC"].fillna(-1).to_numpy(),
        "numLaneChanges": m["numLaneChanges"].astype(np.int64).to_numpy(),
    })
    _csv_bytes(meta, tmp / f"{prefix}_tracksMeta.csv")

    classes = meta["class"].str.lower()
    rec = pd.DataFrame({
        "id": [number], "frameRate": [rate], "locationId": [0],
        "speedLimit": [limits[0] if limits else -1.0],
        "month": ["01.1970"], "weekDay": ["Thu"], "startTime": ["00:00"],
        "duration": [float(frame.max() - frame.min() + 1) / rate],
        "totalDrivenDistance": [float(meta["traveledDistance"].sum())],
        "totalDrivenTime": [float(meta["numFrames"].sum()) / rate],
        "numVehicles": [len(meta)], "numCars": [int((classes == "car").sum())],
        "numTrucks": [int((classes == "truck").sum())],
        "upperLaneMarkings": [";".join(repr(float(v) + 0.0) for v in bounds_img[1])],
        "lowerLaneMarkings": [";".join(repr(float(v) + 0.0) for v in bounds_img[2])],
    })
    _csv_bytes(rec, tmp / f"{prefix}_recordingMeta.csv")
