"""Reader for SUMO floating-car-data (FCD) output, CSV or XML, into the canonical dataset.

SUMO writes FCD with ``--fcd-output FILE`` as XML (``<fcd-export><timestep time=..><vehicle
id= x= y= ...``) or, when FILE ends in ``.csv``, as semicolon-separated CSV with columns
``timestep_time;vehicle_id;vehicle_x;vehicle_y;vehicle_angle;vehicle_type;vehicle_speed;
vehicle_lane;...`` (SUMO 1.28; timesteps without vehicles are rows with empty vehicle fields).

Conventions (the road must run along +x, SUMO angle 90°; checked):

* SUMO's ``x, y`` is the centre of the **front bumper**. SUMO's sublane model treats a vehicle
  as a box aligned with its lane (the angle is only drawn), so the centre is ``x - length/2``
  and ``y`` unchanged. Lateral position comes from ``y``, never from ``posLat`` (which is
  relative to the current lane and jumps by a lane width when the lane changes).
* ``vx = speed`` (SUMO's speed is along the lane) and ``vy = speedLat`` (positive to the
  left, like y). Without ``speedLat`` the velocity is split by the angle instead.
  ``ax = acceleration``; ``ay = accelerationLat``; either one missing is the finite difference
  of the velocity within each track.
* ``lane`` is ``EDGE_INDEX`` with SUMO index 0 the **rightmost** lane; canonical
  ``lane_id = n_lanes - index`` (1 = leftmost). Rows on internal junction lanes (``:...``) and
  on edges outside ``road.edges`` are dropped.
* Vehicle sizes and classes come from the vehicle types, since FCD does not carry them: pass
  ``vtypes`` as a mapping ``{type_id: VehicleType}`` or as the path of the route/additional
  XML file holding the ``<vType>`` elements (a ``<param key="driverType" value=..>`` child
  becomes the optional ``driver_type`` column). Without ``vtypes`` every vehicle gets
  SUMO's default passenger type (5.0 m × 1.8 m, car).
* ``track_id`` numbers vehicles 1, 2, ... in order of first appearance (then by SUMO id);
  ``frame = round(t / dt)`` with ``dt`` the smallest time step in the file (1 s, SUMO's
  default, if there is only one timestep).

Bad input raises DataFormatError naming the file, the column and the row (for CSV the data
row counted from 1 after the header; for XML the line number).
"""

from __future__ import annotations

import xml.parsers.expat
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa

from dlirl.data.dataset import Dataset, DatasetMeta, RecordingMeta, sort_tracks
from dlirl.errors import DataFormatError

#: FCD attributes the reader needs (CSV columns carry the prefix ``vehicle_``).
REQUIRED = ("id", "x", "y", "speed", "lane", "type")
#: FCD attributes it uses where present.
OPTIONAL = ("angle", "speedLat", "acceleration", "accelerationLat")
NUMERIC = ("x", "y", "speed", "angle", "speedLat", "acceleration", "accelerationLat")

#: SUMO vClass -> canonical vehicle_class.
VCLASS_TO_CLASS: dict[str, str] = {
    "passenger": "car", "private": "car", "taxi": "car", "evehicle": "car", "vip": "car",
    "emergency": "car", "authority": "car", "army": "car", "hov": "car", "custom1": "car",
    "custom2": "car", "delivery": "truck", "truck": "truck", "trailer": "truck",
    "bus": "bus", "coach": "bus", "motorcycle": "motorcycle", "moped": "motorcycle",
}
#: SUMO's default length and width (m) per vClass, used where a vType omits them.
VCLASS_SIZE: dict[str, tuple[float, float]] = {
    "passenger": (5.0, 1.8), "delivery": (6.5, 2.16), "truck": (7.1, 2.4),
    "trailer": (16.5, 2.55), "bus": (12.0, 2.5), "coach": (14.0, 2.6),
    "motorcycle": (2.2, 0.9), "moped": (2.1, 0.8),
}


@dataclass(frozen=True)
class VehicleType:
    """Size and class of one SUMO vType (FCD output does not carry them)."""

    length: float = 5.0  # m
    width: float = 1.8  # m
    vehicle_class: str = "car"
    driver_type: str | None = None  # ground-truth driver style of synthetic cultures


@dataclass(frozen=True)
class SumoRoad:
    """What the reader cannot see in FCD: which edges form the observed road and its geometry.

    ``lane_boundaries`` are lateral positions (m) of the markings, left to right (descending
    y), as in RecordingMeta. ``edges`` are the SUMO edge ids to keep (all non-internal edges
    when None); ``n_lanes`` is then the lane count used to renumber SUMO's lane index.
    """

    lane_boundaries: tuple[float, ...]
    road_length: float  # m
    x_start: float = 0.0  # m
    speed_limit: float | None = None  # m/s
    edges: tuple[str, ...] | None = None
    recording_id: str | None = None

    @property
    def n_lanes(self) -> int:
        return max(len(self.lane_boundaries) - 1, 0)


def read_vtypes(path: str | Path) -> dict[str, VehicleType]:
    """The ``<vType>`` elements of a SUMO route or additional XML file, by id."""
    path = Path(path)
    types: dict[str, VehicleType] = {}
    current: dict[str, str] = {}
    params: dict[str, str] = {}

    def start(name: str, attrs: dict[str, str]) -> None:
        nonlocal current, params
        if name == "vType":
            current, params = dict(attrs), {}
        elif name == "param" and current:
            params[attrs.get("key", "")] = attrs.get("value", "")

    def end(name: str) -> None:
        nonlocal current
        if name != "vType" or not current:
            return
        vclass = current.get("vClass", "passenger")
        dl, dw = VCLASS_SIZE.get(vclass, VCLASS_SIZE["passenger"])
        try:
            length = float(current.get("length", dl))
            width = float(current.get("width", dw))
        except ValueError:
            raise DataFormatError(f"vType {current.get('id')!r} has a non-numeric length or "
                                  "width", file=path) from None
        types[current.get("id", "")] = VehicleType(
            length=length, width=width, vehicle_class=VCLASS_TO_CLASS.get(vclass, "car"),
            driver_type=params.get("driverType"))
        current = {}

    parser = xml.parsers.expat.ParserCreate()
    parser.StartElementHandler = start
    parser.EndElementHandler = end
    try:
        with open(path, "rb") as fh:
            parser.ParseFile(fh)
    except OSError as exc:
        raise DataFormatError(f"cannot read vehicle types ({exc.strerror})", file=path) from None
    except xml.parsers.expat.ExpatError as exc:
        raise DataFormatError(f"not valid XML ({exc})", file=path) from None
    return types


# ----------------------------------------------------------------------------- parsing
def _read_csv(path: Path) -> tuple[pd.DataFrame, np.ndarray]:
    """Columns by attribute name (prefix ``vehicle_`` removed) and each row's number."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        header = fh.readline().strip().split(";")
    if "timestep_time" not in header:
        raise DataFormatError("missing required column (is this SUMO FCD CSV output?)",
                              file=path, column="timestep_time")
    text_cols = {c: str for c in header if c.removeprefix("vehicle_") in ("id", "lane", "type")}
    try:
        # numbers parse as float64 in one pass; a malformed value leaves its column as text
        df = pd.read_csv(path, sep=";", dtype=text_cols, engine="pyarrow")
    except (pa.ArrowInvalid, ValueError, pd.errors.ParserError) as exc:
        raise DataFormatError(f"not a readable SUMO FCD CSV ({str(exc).strip()})", file=path) from None
    rows = np.arange(1, len(df) + 1, dtype=np.int64)
    rename = {c: c.removeprefix("vehicle_") for c in df.columns if c.startswith("vehicle_")}
    rename["timestep_time"] = "time"
    df = df.rename(columns=rename)
    for name in REQUIRED:
        if name not in df.columns:
            raise DataFormatError("missing required column", file=path, column=f"vehicle_{name}")
    for name in ("id", "lane", "type"):
        df[name] = df[name].fillna("").astype(str)
    return df, rows


def _read_xml(path: Path) -> tuple[pd.DataFrame, np.ndarray]:
    """The ``<vehicle>`` elements as string columns, with their line numbers."""
    wanted = ("time", *REQUIRED, *OPTIONAL)
    cols: dict[str, list[str]] = {k: [] for k in wanted}
    lines: list[int] = []
    state = {"time": "", "root": ""}
    parser = xml.parsers.expat.ParserCreate()

    def start(name: str, attrs: dict[str, str]) -> None:
        if not state["root"]:
            state["root"] = name
        if name == "timestep":
            state["time"] = attrs.get("time", "")
        elif name == "vehicle":
            cols["time"].append(state["time"])
            for k in wanted[1:]:
                cols[k].append(attrs.get(k, "\0"))  # \0: attribute absent
            lines.append(parser.CurrentLineNumber)

    parser.StartElementHandler = start
    try:
        with open(path, "rb") as fh:
            parser.ParseFile(fh)
    except xml.parsers.expat.ExpatError as exc:
        raise DataFormatError(f"not valid XML ({xml.parsers.expat.errors.messages[exc.code]})",
                              file=path, row=exc.lineno) from None
    if state["root"] != "fcd-export":
        raise DataFormatError(f"root element is <{state['root']}>, not <fcd-export>", file=path)
    df = pd.DataFrame(cols)
    present = [k for k in wanted if not (df[k] == "\0").all()] if len(df) else list(wanted)
    for name in REQUIRED:
        if name not in present:
            raise DataFormatError("missing required attribute", file=path, column=name)
    df = df[present]
    return df, np.asarray(lines, dtype=np.int64)


def _numeric(df: pd.DataFrame, name: str, rows: np.ndarray, path: Path, label: str) -> np.ndarray:
    raw = df[name]
    if pd.api.types.is_numeric_dtype(raw.dtype):
        values = raw.to_numpy(dtype=np.float64)
    else:
        values = pd.to_numeric(raw, errors="coerce").to_numpy(dtype=np.float64)
    bad = ~np.isfinite(values)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        text = str(raw.iloc[i])
        what = ("missing value" if text in ("", "\0", "nan")
                else f"not a finite number: {text!r}")
        raise DataFormatError(what, file=path, column=label, row=int(rows[i]))
    return values


def _diff_within_tracks(values: np.ndarray, t: np.ndarray, new_track: np.ndarray) -> np.ndarray:
    """Backward difference d(values)/dt inside each track (rows sorted by track, time);
    the first row of a track repeats the next one's value."""
    out = np.zeros_like(values)
    if len(values) < 2:
        return out
    d = np.diff(values) / np.maximum(np.diff(t), 1e-9)
    out[1:] = np.where(new_track[1:], 0.0, d)
    first = np.flatnonzero(new_track)
    nxt = first + 1
    ok = nxt < len(values)
    ok[ok] &= ~new_track[nxt[ok]]
    out[first[ok]] = out[nxt[ok]]
    return out


# ------------------------------------------------------------------------------ reader
def read_sumo_fcd(
    path: str | Path,
    *,
    culture: str = "unknown",
    road: SumoRoad | None = None,
    vtypes: Mapping[str, VehicleType] | str | Path | None = None,
) -> Dataset:
    """Read SUMO FCD output (``.csv`` or ``.xml``) into a canonical Dataset.

    ``road`` names the observed edges and the lane markings (inferred from the data when
    None: lane centres at the median y of each lane, markings halfway between); ``vtypes``
    gives vehicle sizes, classes and driver types (see the module docstring).
    """
    path = Path(path)
    if not path.is_file():
        raise DataFormatError("no such file", file=path)
    with open(path, "rb") as fh:
        head = fh.read(512).lstrip()
    is_xml = head.startswith(b"<")
    df, rows = _read_xml(path) if is_xml else _read_csv(path)
    label = (lambda n: n) if is_xml else (lambda n: "timestep_time" if n == "time" else f"vehicle_{n}")

    keep = df["id"].to_numpy() != ""  # CSV rows of timesteps without vehicles
    df, rows = df.loc[keep].reset_index(drop=True), rows[keep]
    for name in ("id", "lane", "type"):
        text = df[name].to_numpy(dtype=object)
        absent = (text == "") | (text == "\0")
        if absent.any():
            i = int(np.flatnonzero(absent)[0])
            raise DataFormatError("missing value", file=path, column=label(name), row=int(rows[i]))
    # split the few distinct lane ids once, not every row
    lane = df["lane"].to_numpy(dtype=object)
    lane_u, lane_inv = np.unique(lane.astype(str), return_inverse=True)
    split = [u.rsplit("_", 1) if "_" in u else [u, ""] for u in lane_u]
    internal = np.array([u.startswith(":") for u in lane_u], dtype=bool)[lane_inv]
    edge = np.array([p[0] for p in split], dtype=object)[lane_inv]
    index_txt = pd.Series(np.array([p[1] for p in split], dtype=object)[lane_inv])
    on_road = ~internal
    if road is not None and road.edges is not None:
        on_road &= np.isin(edge.astype(str), list(road.edges))
    lane_index = pd.to_numeric(index_txt, errors="coerce").to_numpy(dtype=np.float64)
    bad_lane = on_road & ~np.isfinite(lane_index)
    if bad_lane.any():
        i = int(np.flatnonzero(bad_lane)[0])
        raise DataFormatError(f"not a SUMO lane id EDGE_INDEX: {lane[i]!r}", file=path,
                              column=label("lane"), row=int(rows[i]))
    df, rows = df.loc[on_road].reset_index(drop=True), rows[on_road]
    edge, lane_index = edge[on_road].astype(str), lane_index[on_road].astype(np.int64)
    if len(df) == 0:
        raise DataFormatError("no vehicle rows on the observed road", file=path)

    num = {k: _numeric(df, k, rows, path, label(k)) for k in ("time", *NUMERIC) if k in df.columns}
    angle = num.get("angle")
    if angle is not None:
        med = float(np.median(angle))
        if abs(med - 90.0) > 10.0:
            raise DataFormatError(f"the road must run along +x (SUMO angle 90), median angle "
                                  f"is {med:.1f}", file=path, column=label("angle"))

    # --- vehicle types -> sizes, classes, driver types
    types: Mapping[str, VehicleType]
    if vtypes is None:
        types = {}
    elif isinstance(vtypes, str | Path):
        types = read_vtypes(vtypes)
    else:
        types = vtypes
    type_ids = df["type"].astype(str).to_numpy()
    uniq, inv = np.unique(type_ids, return_inverse=True)
    if types:
        missing = [k for k, u in enumerate(uniq) if u not in types]
        if missing:
            i = int(np.flatnonzero(inv == missing[0])[0])
            raise DataFormatError(f"vehicle type {uniq[missing[0]]!r} is not among the given vTypes "
                                  f"({', '.join(sorted(types))})", file=path,
                                  column=label("type"), row=int(rows[i]))
    default = VehicleType()
    info = [types.get(u, default) if types else default for u in uniq]
    length = np.array([v.length for v in info])[inv]
    width = np.array([v.width for v in info])[inv]
    vclass = np.array([v.vehicle_class for v in info], dtype=object)[inv]
    drivers = [v.driver_type for v in info]

    # --- time base and track ids (first appearance, then SUMO id)
    t = num["time"]
    steps = np.diff(np.unique(t))
    dt = float(steps.min()) if steps.size else 1.0
    frame_rate = round(1.0 / dt, 6)
    frame = np.rint(t / dt).astype(np.int64)
    vid = df["id"].astype(str).to_numpy()
    first = pd.DataFrame({"t": t, "id": vid}).groupby("id", sort=False)["t"].min().reset_index()
    first = first.sort_values(["t", "id"], kind="stable")
    track_of = pd.Series(np.arange(1, len(first) + 1, dtype=np.int64), index=first["id"])
    track_id = track_of.reindex(vid).to_numpy()

    # --- kinematics
    x_front, y = num["x"], num["y"]
    speed = num["speed"]
    phi = np.radians(90.0 - angle) if angle is not None else np.zeros_like(speed)
    if "speedLat" in num:
        vx, vy = speed, num["speedLat"]
    else:
        vx, vy = speed * np.cos(phi), speed * np.sin(phi)
    out = pd.DataFrame({
        "track_id": track_id, "frame": frame, "t": t, "x": x_front - length / 2.0, "y": y,
        "vx": vx, "vy": vy, "length": length, "width": width,
        "vehicle_class": vclass, "_edge": edge, "_index": lane_index, "_type": inv,
        "_row": rows,
    })
    dup = out.duplicated(["track_id", "frame"]).to_numpy()
    if dup.any():
        i = int(np.flatnonzero(dup)[0])
        raise DataFormatError(f"vehicle {vid[i]!r} appears twice at time {t[i]}", file=path,
                              column=label("id"), row=int(rows[i]))
    order_idx = np.lexsort((out["frame"].to_numpy(), out["track_id"].to_numpy()))
    out = out.iloc[order_idx].reset_index(drop=True)
    acc = {k: num[k][order_idx] for k in ("acceleration", "accelerationLat") if k in num}
    tid = out["track_id"].to_numpy()
    new_track = np.r_[True, tid[1:] != tid[:-1]]
    ts = out["t"].to_numpy()
    out["ax"] = acc["acceleration"] if "acceleration" in acc else _diff_within_tracks(
        out["vx"].to_numpy(), ts, new_track)
    out["ay"] = acc["accelerationLat"] if "accelerationLat" in acc else _diff_within_tracks(
        out["vy"].to_numpy(), ts, new_track)

    # --- lanes: SUMO index 0 is the rightmost lane
    if road is not None:
        n_lanes = np.full(len(out), road.n_lanes, dtype=np.int64)
    else:
        n_lanes = out.groupby("_edge")["_index"].transform("max").to_numpy() + 1
    out["lane_id"] = (n_lanes - out["_index"].to_numpy()).astype(np.int64)
    if road is not None:
        bad = (out["lane_id"].to_numpy() < 1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DataFormatError(f"lane index {int(out['_index'].iloc[i])} beyond the road's "
                                  f"{road.n_lanes} lanes", file=path, column=label("lane"),
                                  row=int(out["_row"].iloc[i]))
        bounds, length_m = road.lane_boundaries, road.road_length
        x0, limit = road.x_start, road.speed_limit
        rec = road.recording_id or path.stem
    else:
        bounds = _infer_boundaries(out["lane_id"].to_numpy(), out["y"].to_numpy())
        xs = out["x"].to_numpy()
        x0, length_m, limit, rec = float(xs.min()), float(np.ptp(xs)), None, path.stem
    if any(d is not None for d in drivers):
        out["driver_type"] = np.array([d or "unknown" for d in drivers], dtype=object)[
            out["_type"].to_numpy()]
    out.insert(0, "recording_id", rec)
    out = out.drop(columns=["_edge", "_index", "_type", "_row"])
    cols = ["recording_id", "track_id", "frame", "t", "x", "y", "vx", "vy", "ax", "ay",
            "length", "width", "lane_id", "vehicle_class"]
    out = sort_tracks(out[cols + [c for c in out.columns if c not in cols]])
    meta = DatasetMeta(
        source_format="sumo-fcd", culture=culture,
        recordings={rec: RecordingMeta(frame_rate=frame_rate, lane_boundaries=tuple(bounds),
                                       road_length=length_m, speed_limit=limit, x_start=x0)},
        extra={"source_file": path.name},
    )
    ds = Dataset(tracks=out, meta=meta)
    ds.validate(file=path)
    return ds


def _infer_boundaries(lane_id: np.ndarray, y: np.ndarray) -> tuple[float, ...]:
    """Markings halfway between the median y of neighbouring lanes (lane 1 leftmost);
    SUMO's default lane width 3.2 m where a lane has no neighbour to measure against."""
    lanes = np.unique(lane_id)
    centres = pd.Series(y).groupby(lane_id).median().reindex(np.arange(1, lanes.max() + 1))
    c = centres.interpolate(limit_direction="both").to_numpy()
    half = np.abs(np.diff(c)).mean() / 2.0 if c.size > 1 else 1.6
    mids = (c[:-1] + c[1:]) / 2.0
    bounds = np.r_[c[0] + half, mids, c[-1] - half]
    return tuple(float(b) for b in bounds)
