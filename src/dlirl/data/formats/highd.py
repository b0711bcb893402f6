"""highD to the canonical dataset, and the highD writer (docs/data.md, "highD"). The layout
and its conversions are dlirl.data.formats.levelx; highD renumbers its laneIds."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from dlirl.data.dataset import NEIGHBOUR_COLUMNS, Dataset, DatasetColumns
from dlirl.data.formats.levelx import (
    NEIGHBOUR_MAP,
    RECORDING_META_HEADER,
    TRACKS_HEADER,
    TRACKS_META_HEADER,
    Layout,
    find_recordings,
    iter_levelx,
    read_levelx,
)
from dlirl.errors import DataFormatError
from dlirl.io import atomic_dir

if TYPE_CHECKING:  # only the writer uses pandas: reading highD (dlirl ingest) never loads it
    import pandas as pd

__all__ = ["HIGHD", "NEIGHBOUR_MAP", "RECORDING_META_HEADER", "TRACKS_HEADER",
           "TRACKS_META_HEADER", "find_recordings", "iter_highd", "read_highd", "write_highd"]

HIGHD = Layout("highd", markings_required=True, strip_classes=False, lanes_from_position=False)


def read_highd(path: str | Path, *, culture: str = "germany") -> Dataset:
    """Read highD recordings (a folder of ``XX_tracks.csv`` + metas, or one ``XX_tracks.csv``).

    Each carriageway becomes a recording ``"XX-upper"`` / ``"XX-lower"``. Raises
    DataFormatError naming file, column and 1-based data row on bad input.
    """
    return read_levelx(path, HIGHD, culture)


def iter_highd(path: str | Path, *, culture: str = "germany"
               ) -> tuple[Iterator[DatasetColumns], dict[str, Any]]:
    """``read_highd`` one recording file at a time (dlirl.data.formats.levelx.iter_levelx)."""
    return iter_levelx(path, HIGHD, culture)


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
    import pandas as pd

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
