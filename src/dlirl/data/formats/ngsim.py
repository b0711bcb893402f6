"""NGSIM (FHWA) trajectories to the canonical dataset.

Layouts (detected from the first line, see docs/data.md, "NGSIM"):

* the original per-period files: 18 whitespace-separated columns, no header
  (``Vehicle_ID Frame_ID Total_Frames Global_Time Local_X Local_Y ... Time_Headway``);
* any comma-separated export with a header naming the columns (the 25-column
  data.transportation.gov CSV, the older 21-column export without ``Frame_ID``, the SODA
  all-lower-case names): columns are matched by name, case-insensitively.

Conversions:

* feet to metres (0.3048), once.
* ``Local_Y`` (longitudinal, front-centre) to the centre: x = s·Local_Y − length/2 with
  s = +1 where the recording's vehicles drive toward larger Local_Y (freeways) and −1 where they
  drive toward smaller (some arterial directions); the sign is the median track displacement.
  ``Local_X`` grows to the right from the left edge, so y (to the left) = −s·Local_X.
* recordings: one per location (``Location`` column, else the file name), period and, where a
  ``Direction`` is given, driving direction. Periods are identified by ``Global_Time − 100·
  Frame_ID`` (constant within one 15-min period, since frames restart in each) or, without
  ``Frame_ID``, by gaps of more than 60 s in ``Global_Time``. t is seconds since the first
  ``Global_Time`` of the recording (only differences are used, so a wrong magnitude, as in the
  Peachtree export, does no harm; it is reported in ``meta.extra``).
* a vehicle is (recording, ``Vehicle_ID``, length, width): some exports reuse an id for two
  vehicles at the same time; the extra ones get ``track_id = Vehicle_ID + 100000·k``, counted in
  ``meta.extra["reused_vehicle_ids"]``. Rows are sorted by (track, frame): NGSIM exports are not
  ordered. A duplicate (vehicle, frame) is an error.
* x, y, vx, vy, ax, ay from Savitzky-Golay smoothing of the positions of each contiguous run of
  frames (window 21 frames = 2.1 s, order 3, :mod:`dlirl.data.smoothing`): the recorded
  ``v_Vel``/``v_Acc`` are too noisy to use raw. One-frame runs use ``v_Vel``/``v_Acc``.
* ``v_Class`` 1/2/3 -> motorcycle/car/truck.
* ``Lane_ID`` kept as given (1 = leftmost) for the main lanes (I-80: 1-6, US-101: 1-5, other
  locations 1-9); anything else (0, on-ramps, shoulders, turn bays like 11, the 9999 quirk) is
  lane 0 with ``on_main_line`` False, counted per value in ``meta.extra["off_main_lane_ids"]``.
* lane boundaries per recording: the median y of each main lane's rows, lanes missing in
  between interpolated; boundaries midway between neighbouring lanes and half a median spacing
  outside the outer ones (12 ft = 3.66 m when there is one lane); where the medians are not
  ordered (sparse data), a uniform 3.66 m grid from lane 1's median.
* no neighbour-id columns are written (NGSIM has only preceding/following): the feature step
  finds neighbours from lanes and positions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from dlirl.data._csv import check_integer, header_of, read_columns, read_whitespace
from dlirl.data.dataset import Dataset, DatasetMeta, RecordingMeta
from dlirl.data.smoothing import savgol_tracks, segment_starts
from dlirl.errors import DataFormatError

FT = 0.3048  # m per ft
FRAME_RATE = 10.0  # Hz
SMOOTH_WINDOW = 21  # frames (2.1 s)
SMOOTH_ORDER = 3
LANE_WIDTH_FT = 12.0
PERIOD_GAP_MS = 60_000.0
#: Global_Time is ms since 1970 (the Peachtree export is ~1000x too small): anything outside
#: [0, 1e13] (year 2286) is a corrupt value, not a time.
MAX_GLOBAL_TIME_MS = 1e13
REUSED_ID_STRIDE = 100_000

ORIGINAL_COLUMNS = (
    "Vehicle_ID Frame_ID Total_Frames Global_Time Local_X Local_Y Global_X Global_Y v_Length "
    "v_Width v_Class v_Vel v_Acc Lane_ID Preceding Following Space_Headway Time_Headway"
).split()
REQUIRED = ("Vehicle_ID", "Global_Time", "Local_X", "Local_Y", "v_Length", "v_Width", "v_Class",
            "Lane_ID")
OPTIONAL = ("Frame_ID", "v_Vel", "v_Acc", "Direction")
CLASSES = {1: "motorcycle", 2: "car", 3: "truck"}
MAIN_LANES = {"i-80": 6, "us-101": 5}
DEFAULT_MAIN_LANES = 9


def _detect(path: Path) -> str:
    """'csv' (a header line naming Vehicle_ID) or 'original' (18 whitespace-separated fields)."""
    if not path.is_file():
        raise DataFormatError("missing file", file=path)
    try:
        with open(path, encoding="utf-8") as fh:
            first = fh.readline()
    except UnicodeDecodeError:
        raise DataFormatError("not a UTF-8 text file", file=path) from None
    if not first.strip():
        raise DataFormatError("empty file", file=path)
    if "," in first:
        if "vehicle_id" in first.lower():
            return "csv"
        raise DataFormatError("comma-separated file without a header naming Vehicle_ID, ...",
                              file=path, row=1)
    n = len(first.split())
    if n != len(ORIGINAL_COLUMNS):
        raise DataFormatError(f"expected the 18-column NGSIM layout, got {n} fields on line 1",
                              file=path, row=1)
    return "original"


def _load(path: Path) -> tuple[dict[str, np.ndarray], str]:
    layout = _detect(path)
    if layout == "original":
        return read_whitespace(path, ORIGINAL_COLUMNS), layout
    names = header_of(path)
    by_lower = {n.lower(): n for n in names}
    actual: dict[str, str] = {}
    for canon in (*REQUIRED, *OPTIONAL, "Location"):
        if canon.lower() in by_lower:
            actual[canon] = by_lower[canon.lower()]
    for canon in REQUIRED:
        if canon not in actual:
            raise DataFormatError("missing column", file=path, column=canon)
    raw = read_columns(
        path,
        numeric=[actual[c] for c in REQUIRED],
        optional_numeric=[actual[c] for c in OPTIONAL if c in actual],
        optional_strings=[actual["Location"]] if "Location" in actual else [],
        allow_missing=[actual[c] for c in ("Direction", "v_Vel", "v_Acc") if c in actual],
    )
    return {canon: raw[a] for canon, a in actual.items() if a in raw}, layout


def _group_codes(*keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Group rows by several integer keys: (code per row, sorted unique key rows [k, n_keys]).
    One mixed-radix int64 key and a hash factorisation (np.unique on rows if it would overflow)."""
    cols = [np.asarray(k, dtype=np.int64) for k in keys]
    mins = [int(c.min()) if c.size else 0 for c in cols]
    spans = [int(c.max()) - m + 1 if c.size else 1 for c, m in zip(cols, mins, strict=True)]
    if float(np.prod([float(sp) for sp in spans])) < 2.0**62:
        key = np.zeros(len(cols[0]), dtype=np.int64)
        for c, m, sp in zip(cols, mins, spans, strict=True):
            key = key * sp + (c - m)
        codes, uniq = pd.factorize(key, sort=True)
        rows = np.empty((len(uniq), len(cols)), dtype=np.int64)
        rest = np.asarray(uniq, dtype=np.int64)
        for j in range(len(cols) - 1, -1, -1):
            rows[:, j] = rest % spans[j] + mins[j]
            rest = rest // spans[j]
        return codes.astype(np.int64), rows
    rows, inv = np.unique(np.column_stack(cols), axis=0, return_inverse=True)
    return inv.reshape(-1).astype(np.int64), rows


def _periods(gt: np.ndarray, frame_id: np.ndarray | None) -> np.ndarray:
    """Period index per row (0, 1, ... in time order)."""
    key = gt - 100.0 * frame_id if frame_id is not None else gt
    gap = 1000.0 if frame_id is not None else PERIOD_GAP_MS
    uniq = np.unique(key)
    new = np.r_[0, np.cumsum(np.diff(uniq) > gap)]
    return new[np.searchsorted(uniq, key)]


def _refuse_lone_rows(path: Path, keys: dict[str, np.ndarray]) -> None:
    """A row whose Location or period no other row shares is a line cut short (a shorter
    Location) or a Global_Time out of place: it would be a phantom one-row recording. Refused,
    naming the row and the column (``keys``: column -> group code per row)."""
    for column, codes in keys.items():
        counts = np.bincount(codes)
        if counts.size > 1 and counts.min() == 1:
            i = int(np.flatnonzero(counts[codes] == 1)[0])
            raise DataFormatError("no other row has this value, so this row alone would form a "
                                  "recording: a truncated line or a value out of place",
                                  file=path, column=column, row=i + 1)


def _lane_boundaries(y: np.ndarray, lane: np.ndarray, main: np.ndarray) -> tuple[float, ...]:
    sel = main & (lane > 0)
    if not sel.any():
        return ()
    med = pd.Series(y[sel]).groupby(lane[sel]).median()
    ids = np.arange(1, int(med.index.max()) + 1)
    m = np.interp(ids, med.index.to_numpy(), med.to_numpy())
    w = LANE_WIDTH_FT * FT
    if len(m) > 1 and np.all(np.diff(m) < 0):
        spacing = float(np.median(-np.diff(m)))
        b = np.concatenate([[m[0] + spacing / 2], (m[:-1] + m[1:]) / 2, [m[-1] - spacing / 2]])
    else:
        b = m[0] + w / 2 - w * np.arange(len(m) + 1)
    return tuple(float(v) for v in b)


def read_ngsim(path: str | Path, *, culture: str = "usa") -> Dataset:
    """Read one NGSIM file (original 18-column or a CSV export with a header) or every
    ``*.txt``/``*.csv`` file of a folder into a canonical Dataset (SI units, 10 Hz)."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in (".txt", ".csv"))
        if not files:
            raise DataFormatError("no .txt or .csv file in this folder", file=path)
    else:
        files = [path]
    frames: list[pd.DataFrame] = []
    recs: dict[str, RecordingMeta] = {}
    extra: dict[str, Any] = {
        "reader": "ngsim", "files": [str(f) for f in files],
        "smoothing": {"method": "savgol", "window_frames": SMOOTH_WINDOW,
                      "window_s": SMOOTH_WINDOW / FRAME_RATE, "polyorder": SMOOTH_ORDER,
                      "applied_to": "positions; x, y, vx, vy, ax, ay are the smoothed values"},
        "off_main_lane_ids": {}, "reused_vehicle_ids": 0, "global_time_wrong_magnitude": False,
        "layouts": [],
    }
    for f in files:
        df, r = _read_file(f, extra)
        frames.append(df)
        dupes = set(r) & set(recs)
        if dupes:
            raise DataFormatError(f"recording {sorted(dupes)[0]!r} also comes from another file",
                                  file=f)
        recs.update(r)
    tracks = pd.concat(frames, ignore_index=True) if len(frames) > 1 else frames[0]
    tracks = tracks.sort_values(["recording_id", "track_id", "frame"], kind="stable",
                                ignore_index=True)
    ds = Dataset(tracks=tracks, meta=DatasetMeta(source_format="ngsim", culture=culture,
                                                 recordings=recs, extra=extra))
    ds.validate(file=path)
    return ds


def _read_file(path: Path, extra: dict[str, Any]) -> tuple[pd.DataFrame, dict[str, RecordingMeta]]:
    raw, layout = _load(path)
    extra["layouts"].append(layout)
    n = len(raw["Vehicle_ID"])
    vid = check_integer(path, "Vehicle_ID", raw["Vehicle_ID"])
    cls_num = check_integer(path, "v_Class", raw["v_Class"])
    lane_raw = check_integer(path, "Lane_ID", raw["Lane_ID"])
    gt = raw["Global_Time"]
    frame_id = check_integer(path, "Frame_ID", raw["Frame_ID"]) if "Frame_ID" in raw else None
    bad_cls = ~np.isin(cls_num, list(CLASSES))
    if bad_cls.any():
        r = int(np.flatnonzero(bad_cls)[0]) + 1
        raise DataFormatError(f"v_Class must be 1, 2 or 3, got {cls_num[r - 1]}", file=path,
                              column="v_Class", row=r)
    for c in ("v_Length", "v_Width"):
        if (raw[c] <= 0).any():
            r = int(np.flatnonzero(raw[c] <= 0)[0]) + 1
            raise DataFormatError(f"vehicle size must be positive, got {raw[c][r - 1]}",
                                  file=path, column=c, row=r)
    bad_gt = (gt < 0) | (gt > MAX_GLOBAL_TIME_MS)
    if bad_gt.any():
        r = int(np.flatnonzero(bad_gt)[0]) + 1
        raise DataFormatError(f"Global_Time must be in [0, {MAX_GLOBAL_TIME_MS:g}] ms since 1970, "
                              f"got {gt[r - 1]!r}", file=path, column="Global_Time", row=r)
    if np.nanmedian(gt) < 1e11:  # ms since 1970 is ~1.1e12 for 2005
        extra["global_time_wrong_magnitude"] = True

    loc = (np.char.lower(np.asarray(raw["Location"]).astype(str)) if "Location" in raw
           else np.full(n, path.stem, dtype=object))
    if "Location" in raw and pd.isna(raw["Location"]).any():
        loc = np.where(pd.isna(raw["Location"]), path.stem, loc)
    loc = np.asarray(loc).astype(object)
    direction = raw.get("Direction", np.full(n, np.nan))
    has_dir = bool(np.isfinite(direction).any())
    dcode = np.where(np.isfinite(direction), direction, 0).astype(np.int64)

    # recordings: location x period x direction
    loc_codes, loc_inv = np.unique(loc.astype(str), return_inverse=True)
    period = np.zeros(n, dtype=np.int64)
    for li in range(len(loc_codes)):  # a handful of locations, not a loop over rows
        sel = loc_inv == li
        period[sel] = _periods(gt[sel], None if frame_id is None else frame_id[sel].astype(float))
    rec_codes, rec_uniques = _group_codes(loc_inv, period, dcode)
    _refuse_lone_rows(path, {"Location": loc_inv,
                             "Global_Time": _group_codes(loc_inv, period)[0]})
    names = []
    for li, p, dd in rec_uniques.tolist():
        name = f"{loc_codes[li]}-{p + 1}" + (f"-dir{dd}" if has_dir else "")
        names.append(name)
    rec_name = np.array(names, dtype=object)[rec_codes]

    # vehicles: (recording, Vehicle_ID, length, width); reused ids get new track ids
    vcodes, vuniq = _group_codes(rec_codes, vid, pd.factorize(raw["v_Length"])[0],
                                 pd.factorize(raw["v_Width"])[0])
    # uniques are sorted, so variants of one (recording, Vehicle_ID) are adjacent
    same = np.r_[False, (vuniq[1:, 0] == vuniq[:-1, 0]) & (vuniq[1:, 1] == vuniq[:-1, 1])]
    run_start = np.maximum.accumulate(np.where(~same, np.arange(len(same)), 0))
    variant = np.arange(len(same)) - run_start
    extra["reused_vehicle_ids"] += int((variant > 0).sum())
    track_id = (vid + REUSED_ID_STRIDE * variant[vcodes]).astype(np.int64)

    # frames and time per recording
    rec_t0 = pd.Series(gt).groupby(rec_codes).transform("min").to_numpy()
    t = np.round(gt - rec_t0) / 1000.0
    frame = frame_id if frame_id is not None else np.round((gt - rec_t0) / 100.0).astype(np.int64)
    order = np.lexsort((frame, track_id, rec_codes))
    sk = (rec_codes[order], track_id[order], frame[order])
    dup = (sk[0][1:] == sk[0][:-1]) & (sk[1][1:] == sk[1][:-1]) & (sk[2][1:] == sk[2][:-1])
    if dup.any():
        r = int(order[np.flatnonzero(dup)[0] + 1]) + 1
        raise DataFormatError(f"duplicate (Vehicle_ID, frame): Vehicle_ID={vid[r - 1]}",
                              file=path, column="Frame_ID" if frame_id is not None else
                              "Global_Time", row=r)

    length, width = raw["v_Length"] * FT, raw["v_Width"] * FT
    ly, lx = raw["Local_Y"] * FT, raw["Local_X"] * FT
    # travel sign per recording: median displacement of its vehicles along Local_Y
    o_ly = ly[order]
    seg_track = vcodes[order]
    first = np.r_[True, seg_track[1:] != seg_track[:-1]]
    last = np.r_[seg_track[1:] != seg_track[:-1], True]
    disp = o_ly[last] - o_ly[first]
    rec_of_track = rec_codes[order][first]
    med = pd.Series(disp).groupby(rec_of_track).median()
    sign_rec = np.where(med.reindex(range(len(rec_uniques))).fillna(1.0).to_numpy() < 0, -1.0, 1.0)
    s = sign_rec[rec_codes]
    xs = (s * ly - length / 2)[order]
    ys = (-s * lx)[order]
    starts = segment_starts(seg_track, frame[order])
    pos, vel, acc = savgol_tracks(np.column_stack([xs, ys]), starts, window=SMOOTH_WINDOW,
                                  polyorder=SMOOTH_ORDER, dt=1.0 / FRAME_RATE)
    lone = np.isnan(vel[:, 0])
    if lone.any():  # one-frame runs: recorded speed/acceleration along travel
        v_rec = raw["v_Vel"][order] * FT if "v_Vel" in raw else np.zeros(n)
        a_rec = raw["v_Acc"][order] * FT if "v_Acc" in raw else np.zeros(n)
        vel[lone] = np.column_stack([np.nan_to_num(v_rec[lone]), np.zeros(lone.sum())])
        acc[lone] = np.column_stack([np.nan_to_num(a_rec[lone]), np.zeros(lone.sum())])

    loc_o = loc_codes[loc_inv[order]]
    max_lane = np.array([MAIN_LANES.get(str(lc), DEFAULT_MAIN_LANES) for lc in loc_codes])
    lane_o = lane_raw[order]
    main = (lane_o >= 1) & (lane_o <= max_lane[loc_inv[order]])
    off_vals, off_counts = np.unique(lane_o[~main], return_counts=True)
    for v, c in zip(off_vals, off_counts, strict=True):
        key = str(int(v))
        extra["off_main_lane_ids"][key] = extra["off_main_lane_ids"].get(key, 0) + int(c)
    df = pd.DataFrame({
        "recording_id": rec_name[order],
        "track_id": track_id[order],
        "frame": frame[order],
        "t": t[order],
        "x": pos[:, 0], "y": pos[:, 1],
        "vx": vel[:, 0], "vy": vel[:, 1],
        "ax": acc[:, 0], "ay": acc[:, 1],
        "length": length[order], "width": width[order],
        "lane_id": np.where(main, lane_o, 0).astype(np.int64),
        "vehicle_class": np.array([CLASSES[k] for k in CLASSES], dtype=object)[
            np.searchsorted(np.array(list(CLASSES)), cls_num[order])],
        "on_main_line": main,
    }, copy=False)
    del loc_o
    recs: dict[str, RecordingMeta] = {}
    rc_o = rec_codes[order]
    for code, name in enumerate(names):  # one entry per recording (few), rows vectorised
        sel = rc_o == code
        xlo = float(np.min(pos[sel, 0] - length[order][sel] / 2))
        xhi = float(np.max(pos[sel, 0] + length[order][sel] / 2))
        recs[name] = RecordingMeta(
            frame_rate=FRAME_RATE,
            lane_boundaries=_lane_boundaries(pos[sel, 1], lane_o[sel], main[sel]),
            road_length=xhi - xlo, speed_limit=None, x_start=xlo)
    return df, recs
