"""The canonical dataset: the one data shape that flows through dlirl.

A folder with ``tracks.parquet`` (one row per vehicle per frame, SI units, x along the
direction of travel, y to the left) and ``meta.json`` (source format, culture label and, per
recording, frame rate, lane boundaries, road length and speed limit). Every reader produces
it, the simulator writes its rollouts in it, and the culture profile reads it.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from dlirl.errors import DataFormatError
from dlirl.io import atomic_dir, read_json

FORMAT_VERSION = 1
TRACKS_FILE = "tracks.parquet"
META_FILE = "meta.json"

#: Required columns and their dtypes (units in DESIGN.md: m, s, m/s, m/s²).
COLUMNS: dict[str, str] = {
    "recording_id": "string",
    "track_id": "int64",
    "frame": "int64",
    "t": "float64",  # s
    "x": "float64",  # m, centre, along the direction of travel
    "y": "float64",  # m, centre, to the left
    "vx": "float64",  # m/s
    "vy": "float64",  # m/s
    "ax": "float64",  # m/s²
    "ay": "float64",  # m/s²
    "length": "float64",  # m
    "width": "float64",  # m
    "lane_id": "int64",  # 1 = leftmost lane in the direction of travel, 0 = off the lanes
    "vehicle_class": "string",  # car, truck, bus, motorcycle
}

#: Optional neighbour-id columns (0 = none), as highD/AD4CHE provide them.
NEIGHBOUR_COLUMNS: tuple[str, ...] = (
    "preceding_id",
    "following_id",
    "left_preceding_id",
    "left_alongside_id",
    "left_following_id",
    "right_preceding_id",
    "right_alongside_id",
    "right_following_id",
)

#: Other optional columns a reader may add.
OPTIONAL_COLUMNS: dict[str, str] = {
    **{c: "int64" for c in NEIGHBOUR_COLUMNS},
    "on_main_line": "bool",  # False for AD4CHE laneId >= 100 (ramps, non-mainline areas)
    "driver_type": "string",  # ground-truth driver type of synthetic cultures
}

VEHICLE_CLASSES = ("car", "truck", "bus", "motorcycle")
FLOAT_COLUMNS = tuple(c for c, d in COLUMNS.items() if d == "float64")


@dataclass(frozen=True)
class RecordingMeta:
    """Per-recording facts that the rows cannot carry.

    ``lane_boundaries`` are the lateral positions y (m) of every lane marking, **sorted from
    left to right** (descending y, since y points left): lane k lies between
    ``lane_boundaries[k-1]`` and ``lane_boundaries[k]``; the first and last are the road edges.
    """

    frame_rate: float  # Hz
    lane_boundaries: tuple[float, ...]  # m, left to right (descending)
    road_length: float  # m, extent of the observed road along x
    speed_limit: float | None = None  # m/s, None where there is none
    x_start: float = 0.0  # m, start of the observed road along x

    @property
    def n_lanes(self) -> int:
        return max(len(self.lane_boundaries) - 1, 0)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["lane_boundaries"] = list(self.lane_boundaries)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any], *, file: object = None) -> RecordingMeta:
        try:
            bounds = tuple(float(b) for b in d["lane_boundaries"])
            limit = d.get("speed_limit")
            return cls(
                frame_rate=float(d["frame_rate"]),
                lane_boundaries=bounds,
                road_length=float(d["road_length"]),
                speed_limit=None if limit is None else float(limit),
                x_start=float(d.get("x_start", 0.0)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise DataFormatError(f"bad recording entry ({exc})", file=file) from None


@dataclass(frozen=True)
class DatasetMeta:
    source_format: str  # highd, ad4che, ngsim, sumo-fcd, ngsim-i80-lane1, rollout, ...
    culture: str  # culture label, e.g. germany, china, usa
    recordings: dict[str, RecordingMeta]
    extra: dict[str, Any] = field(default_factory=dict)  # provenance, reader settings, notes

    def to_json(self) -> dict[str, Any]:
        return {
            "format_version": FORMAT_VERSION,
            "source_format": self.source_format,
            "culture": self.culture,
            "recordings": {k: v.to_json() for k, v in self.recordings.items()},
            "extra": self.extra,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any], *, file: object = None) -> DatasetMeta:
        try:
            recs = d["recordings"]
            return cls(
                source_format=str(d["source_format"]),
                culture=str(d["culture"]),
                recordings={
                    str(k): RecordingMeta.from_json(v, file=file) for k, v in recs.items()
                },
                extra=dict(d.get("extra", {})),
            )
        except KeyError as exc:
            raise DataFormatError(f"meta.json lacks the key {exc.args[0]!r}", file=file) from None
        except (TypeError, AttributeError) as exc:
            raise DataFormatError(f"bad meta.json ({exc})", file=file) from None


def assign_lanes(y: np.ndarray, lane_boundaries: Sequence[float] | np.ndarray) -> np.ndarray:
    """Lane id (1 = leftmost) of lateral positions ``y``; 0 where y is off the marked lanes."""
    b = np.asarray(lane_boundaries, dtype=np.float64)
    if b.size < 2:
        return np.zeros(np.shape(y), dtype=np.int64)
    # boundaries descend; searchsorted needs ascending: lane counted from the left edge.
    asc = b[::-1]
    idx = np.searchsorted(asc, y, side="right")  # 0 .. n, n+1 bins over ascending edges
    lane = b.size - idx  # idx == b.size -> beyond left edge (0); idx == 0 -> beyond right
    lane = np.where((idx == 0) | (idx == b.size), 0, lane)
    return lane.astype(np.int64)


def lane_centres(lane_boundaries: Sequence[float] | np.ndarray) -> np.ndarray:
    """Lateral centre (m) of each lane, lane 1 first."""
    b = np.asarray(lane_boundaries, dtype=np.float64)
    return (b[:-1] + b[1:]) / 2.0


@dataclass
class Dataset:
    """A canonical dataset in memory: ``tracks`` rows plus ``meta``."""

    tracks: pd.DataFrame
    meta: DatasetMeta

    # ------------------------------------------------------------------ I/O
    @classmethod
    def open(cls, path: str | Path, *, validate: bool = True) -> Dataset:
        """Read a canonical dataset folder. Raises DataFormatError naming the bad file."""
        path = Path(path)
        meta_path, tracks_path = path / META_FILE, path / TRACKS_FILE
        if not path.is_dir():
            raise DataFormatError("not a canonical dataset folder (no such folder)", file=path)
        for p in (meta_path, tracks_path):
            if not p.is_file():
                raise DataFormatError("missing file", file=p)
        meta = DatasetMeta.from_json(read_json(meta_path, what="meta.json"), file=meta_path)
        try:
            tracks = pq.read_table(tracks_path).to_pandas()
        except (pa.ArrowInvalid, OSError) as exc:
            raise DataFormatError(f"not a readable Parquet file ({exc})", file=tracks_path) from None
        ds = cls(tracks=tracks, meta=meta)
        if validate:
            ds.validate(file=tracks_path)
        return ds

    def write(self, path: str | Path) -> Path:
        """Validate and write the dataset folder atomically (temporary folder, then rename)."""
        self.validate()
        path = Path(path)
        with atomic_dir(path) as tmp:
            table = pa.Table.from_pandas(self.tracks, preserve_index=False)
            pq.write_table(table, tmp / TRACKS_FILE, compression="zstd")
            (tmp / META_FILE).write_text(json.dumps(self.meta.to_json(), indent=2) + "\n")
        return path

    # ------------------------------------------------------------ validation
    def validate(self, *, file: object = None) -> None:
        """Check columns, dtypes, finiteness, uniqueness and frame order; coerce dtypes in place.

        Rows must be in the canonical order: each (recording_id, track_id) one contiguous
        block with strictly increasing frames (which also rules out duplicates). String columns
        may be pandas' ``str`` dtype or object arrays of str. Rows in errors are 1-based.
        """
        file = file if file is not None else "tracks"
        df = self.tracks
        for col in COLUMNS:
            if col not in df.columns:
                raise DataFormatError("missing required column", file=file, column=col)
        for col, dtype in {**COLUMNS, **OPTIONAL_COLUMNS}.items():
            if col not in df.columns:
                continue
            if dtype == "string":
                if df[col].isna().any():
                    row = int(np.flatnonzero(df[col].isna().to_numpy())[0]) + 1
                    raise DataFormatError("missing value", file=file, column=col, row=row)
                if not isinstance(df[col].dtype, pd.StringDtype) and not (
                        df[col].dtype == object
                        and pd.api.types.infer_dtype(df[col], skipna=False) == "string"):
                    df[col] = df[col].astype(str)
                continue
            values = df[col].to_numpy()
            if dtype == "bool":
                if values.dtype != bool:
                    df[col] = values.astype(bool)
                continue
            if not np.issubdtype(values.dtype, np.number) and values.dtype != bool:
                raise DataFormatError(f"non-numeric dtype {values.dtype}", file=file, column=col)
            if dtype == "float64" or not np.issubdtype(values.dtype, np.integer):
                bad = ~np.isfinite(values)
                if bad.any():
                    row = int(np.flatnonzero(bad)[0]) + 1
                    raise DataFormatError("NaN or infinite value", file=file, column=col, row=row)
            if dtype == "int64" and values.dtype != np.int64:
                df[col] = values.astype(np.int64)
            elif dtype == "float64" and values.dtype != np.float64:
                df[col] = values.astype(np.float64)
        if len(df) == 0:
            raise DataFormatError("dataset has no rows", file=file)
        rec_codes, rec_names = pd.factorize(df["recording_id"])
        unknown = set(rec_names) - set(self.meta.recordings)
        if unknown:
            raise DataFormatError(
                f"recording {sorted(unknown)[0]!r} has no entry in meta.json", file=file,
                column="recording_id",
            )
        tid = df["track_id"].to_numpy()
        frame = df["frame"].to_numpy()
        same_track = (rec_codes[1:] == rec_codes[:-1]) & (tid[1:] == tid[:-1])
        step = np.diff(frame)
        dup = same_track & (step == 0)
        if dup.any():
            row = int(np.flatnonzero(dup)[0]) + 2
            raise DataFormatError("duplicate (recording_id, track_id, frame)", file=file,
                                  column="frame", row=row)
        back = same_track & (step < 0)
        if back.any():
            row = int(np.flatnonzero(back)[0]) + 2
            raise DataFormatError("frames go backwards within a track (rows must be sorted by "
                                  "recording_id, track_id, frame)", file=file, column="frame", row=row)
        # each track one block: the (recording, track) keys at block starts must be unique
        starts = np.r_[0, np.flatnonzero(~same_track) + 1]
        keys = pd.MultiIndex.from_arrays([rec_codes[starts], tid[starts]])
        split = keys.duplicated()
        if split.any():
            row = int(starts[np.flatnonzero(split)[0]]) + 1
            raise DataFormatError("a track's rows are not contiguous (rows must be sorted by "
                                  "recording_id, track_id, frame)", file=file, column="track_id",
                                  row=row)

    # --------------------------------------------------------------- queries
    def filter(
        self,
        *,
        recordings: Iterable[str] | None = None,
        tracks: Iterable[tuple[str, int]] | Iterable[int] | None = None,
        t_min: float | None = None,
        t_max: float | None = None,
    ) -> Dataset:
        """Rows of the given recordings, vehicles ((recording, track) pairs or track ids) and
        time window [t_min, t_max]; meta keeps only the recordings that remain."""
        df = self.tracks
        mask = np.ones(len(df), dtype=bool)
        if recordings is not None:
            mask &= df["recording_id"].isin(list(recordings)).to_numpy()
        if tracks is not None:
            items = list(tracks)
            if items and isinstance(items[0], tuple):
                keys = pd.MultiIndex.from_tuples(items)  # type: ignore[arg-type]
                idx = pd.MultiIndex.from_arrays([df["recording_id"], df["track_id"]])
                mask &= idx.isin(keys)
            else:
                mask &= df["track_id"].isin(items).to_numpy()
        if t_min is not None:
            mask &= df["t"].to_numpy() >= t_min
        if t_max is not None:
            mask &= df["t"].to_numpy() <= t_max
        sub = df.loc[mask].reset_index(drop=True)
        recs = {k: v for k, v in self.meta.recordings.items() if k in set(sub["recording_id"])}
        return Dataset(tracks=sub, meta=replace(self.meta, recordings=recs))

    def vehicles(self) -> pd.DataFrame:
        """One row per vehicle: recording_id, track_id, n_frames, duration (s), distance (m)."""
        g = self.tracks.groupby(["recording_id", "track_id"], sort=True)
        out = g.agg(n_frames=("frame", "size"), t0=("t", "min"), t1=("t", "max"),
                    x0=("x", "first"), x1=("x", "last"), vehicle_class=("vehicle_class", "first"))
        out["duration"] = out.pop("t1") - out.pop("t0")
        out["distance"] = (out.pop("x1") - out.pop("x0")).abs()
        return out.reset_index()

    def summary(self) -> dict[str, Any]:
        """What ``dlirl data info`` prints: counts, duration, kilometres, lanes, culture."""
        v = self.vehicles()
        dur = self.tracks.groupby("recording_id")["t"].agg(lambda s: float(s.max() - s.min()))
        return {
            "culture": self.meta.culture,
            "source_format": self.meta.source_format,
            "recordings": len(self.meta.recordings),
            "vehicles": len(v),
            "rows": len(self.tracks),
            "frames": int(self.tracks.groupby("recording_id")["frame"].nunique().sum()),
            "duration_s": float(dur.sum()),
            "km_driven": float(v["distance"].sum() / 1000.0),
            "lanes": {k: r.n_lanes for k, r in self.meta.recordings.items()},
            "frame_rates_hz": sorted({r.frame_rate for r in self.meta.recordings.values()}),
            "vehicle_classes": {str(k): int(c) for k, c in v["vehicle_class"].value_counts().items()},
        }


def sort_tracks(df: pd.DataFrame) -> pd.DataFrame:
    """Rows in the canonical order: recording_id, track_id, frame."""
    return df.sort_values(["recording_id", "track_id", "frame"], kind="stable").reset_index(drop=True)
