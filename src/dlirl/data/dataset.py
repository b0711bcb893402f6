"""The canonical dataset: the one data shape that flows through dlirl.

A folder with ``tracks.parquet`` (one row per vehicle per frame, SI units, x along the
direction of travel, y to the left) and ``meta.json`` (source format, culture label and, per
recording, frame rate, lane boundaries, road length and speed limit). Every reader produces
it, the simulator writes its rollouts in it, and the culture profile reads it.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from dlirl.errors import DataFormatError, short_repr
from dlirl.io import atomic_dir, read_json
from dlirl.names import check_name

if TYPE_CHECKING:  # pandas is imported where a frame is used: `dlirl ingest` never loads it
    import pandas as pd

FORMAT_VERSION = 1
TRACKS_FILE = "tracks.parquet"
META_FILE = "meta.json"

#: Required columns and their dtypes (units in docs/data.md: m, s, m/s, m/s²).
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

#: Bounds checked at load (docs/data.md, "Validation at load"): magnitudes no vehicle reaches,
#: so a value beyond them is a corrupt file (x = 1e308, vx = 1e300 would overflow downstream).
#: They leave room for measurement artefacts of real data: the 21-column NGSIM Peachtree export
#: smooths to 330 m/s and 1030 m/s² at its glitches. column -> (lowest, highest), SI units.
BOUNDS: dict[str, tuple[float, float]] = {
    "t": (-1e7, 1e7),  # s (116 days)
    "x": (-1e6, 1e6),  # m (1000 km)
    "y": (-1e6, 1e6),  # m
    "vx": (-1e3, 1e3),  # m/s (Mach 3)
    "vy": (-1e3, 1e3),  # m/s
    "ax": (-1e4, 1e4),  # m/s² (1000 g)
    "ay": (-1e4, 1e4),  # m/s²
    "length": (0.0, 100.0),  # m, > 0
    "width": (0.0, 20.0),  # m, > 0
    "frame": (-1e9, 1e9),
    "lane_id": (0, 1000),
}
MAX_FRAME_RATE = 1000.0  # Hz
MAX_SPEED_LIMIT = 150.0  # m/s
#: Rows of a canonical dataset read at a time, in whole recordings (Dataset.recording_groups), by
#: dlirl features and dlirl simulate: about 1.5 GB of memory at the peak.
PART_ROWS = 2_000_000
MAX_INT = 2**53  # ids and frames beyond it are not exact in float64 (parquet, JSON, numpy)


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
    def from_json(cls, d: Any, *, file: object = None, name: str = "?") -> RecordingMeta:
        """Read one ``recordings`` entry of meta.json; DataFormatError naming the key."""
        if not isinstance(d, dict):
            raise DataFormatError(f"recordings.{name} must be an object", file=file)
        for key in ("frame_rate", "lane_boundaries", "road_length"):
            if key not in d:
                raise DataFormatError(f"recordings.{name}: missing key {key!r}", file=file)
        bounds = d["lane_boundaries"]
        if not isinstance(bounds, list):
            raise DataFormatError(f"recordings.{name}.lane_boundaries must be a list of numbers, "
                                  f"got {short_repr(bounds)}", file=file)
        limit = d.get("speed_limit")
        rec = cls(
            frame_rate=_number(d["frame_rate"], f"recordings.{name}.frame_rate", file),
            lane_boundaries=tuple(_number(b, f"recordings.{name}.lane_boundaries", file)
                                  for b in bounds),
            road_length=_number(d["road_length"], f"recordings.{name}.road_length", file),
            speed_limit=None if limit is None else _number(limit, f"recordings.{name}.speed_limit",
                                                           file),
            x_start=_number(d.get("x_start", 0.0), f"recordings.{name}.x_start", file),
        )
        rec.check(name, file=file)
        return rec

    def check(self, name: str, *, file: object = None) -> None:
        """Refuse values no road has (docs/data.md, "Validation at load"): a frame rate outside
        (0, 1000] Hz, a single lane boundary or boundaries not strictly descending (left to
        right), extents beyond the position bound, a speed limit outside (0, 150] m/s. An empty
        ``lane_boundaries`` means no marked lanes (every row then has lane_id 0)."""
        key = f"recordings.{name}"
        if not (np.isfinite(self.frame_rate) and 0 < self.frame_rate <= MAX_FRAME_RATE):
            raise DataFormatError(f"{key}.frame_rate must be in (0, {MAX_FRAME_RATE:g}] Hz, got "
                                  f"{self.frame_rate!r}", file=file)
        lo, hi = BOUNDS["x"]
        b = np.asarray(self.lane_boundaries, dtype=np.float64)
        if b.size == 1:
            raise DataFormatError(f"{key}.lane_boundaries needs both road edges (at least 2 "
                                  f"values, or [] for no marked lanes), got {list(b)}", file=file)
        if not (np.isfinite(b).all() and (np.abs(b) <= hi).all()):
            raise DataFormatError(f"{key}.lane_boundaries must be finite and within ±{hi:g} m",
                                  file=file)
        if not (np.diff(b) < 0).all():
            k = int(np.flatnonzero(np.diff(b) >= 0)[0])
            raise DataFormatError(f"{key}.lane_boundaries must be strictly descending (y of each "
                                  f"marking from left to right), but value {k + 2} ({b[k + 1]:g}) "
                                  f"is not below value {k + 1} ({b[k]:g})", file=file)
        for what, v, low in (("road_length", self.road_length, 0.0), ("x_start", self.x_start, lo)):
            if not (np.isfinite(v) and low <= v <= hi):
                raise DataFormatError(f"{key}.{what} must be in [{low:g}, {hi:g}] m, got {v!r}",
                                      file=file)
        sl = self.speed_limit
        if sl is not None and not (np.isfinite(sl) and 0 < sl <= MAX_SPEED_LIMIT):
            raise DataFormatError(f"{key}.speed_limit must be null or in (0, {MAX_SPEED_LIMIT:g}] "
                                  f"m/s, got {sl!r}", file=file)


def _number(v: Any, key: str, file: object) -> float:
    """A JSON number (not a bool, string or null) as float; DataFormatError naming ``key``."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise DataFormatError(f"{key} must be a number, got {short_repr(v)}", file=file)
    out = float(v) if isinstance(v, float) or abs(v) < 2**1023 else float("inf")  # huge ints
    if not np.isfinite(out):
        raise DataFormatError(f"{key} must be finite, got {short_repr(v)}", file=file)
    return out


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
    def from_json(cls, d: Any, *, file: object = None) -> DatasetMeta:
        """Read meta.json: the format version, string labels and every recording entry."""
        if not isinstance(d, dict):
            raise DataFormatError("meta.json must hold a JSON object", file=file)
        version = d.get("format_version")
        if version != FORMAT_VERSION or isinstance(version, bool):
            raise DataFormatError(f"unsupported format_version {short_repr(version)} (this dlirl "
                                  f"reads version {FORMAT_VERSION})", file=file)
        for key in ("source_format", "culture", "recordings"):
            if key not in d:
                raise DataFormatError(f"missing key {key!r}", file=file)
        for key in ("source_format", "culture"):
            if not isinstance(d[key], str):
                raise DataFormatError(f"{key} must be a string, got {short_repr(d[key])}", file=file)
        recs, extra = d["recordings"], d.get("extra", {})
        if not isinstance(recs, dict):
            raise DataFormatError(f"recordings must be an object, got {short_repr(recs)}", file=file)
        if not isinstance(extra, dict):
            raise DataFormatError(f"extra must be an object, got {short_repr(extra)}", file=file)
        return cls(
            source_format=d["source_format"], culture=d["culture"],
            recordings={k: RecordingMeta.from_json(v, file=file, name=k) for k, v in recs.items()},
            extra=dict(extra),
        )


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
    def open(cls, path: str | Path, *, validate: bool = True,
             recordings: Sequence[str] | None = None,
             keep: Callable[[DatasetColumns], np.ndarray] | None = None) -> Dataset:
        """Read a canonical dataset folder (only the rows and meta entries of ``recordings``,
        where given: see ``recording_groups``). Raises DataFormatError naming the bad file.

        ``keep``: a function of all the rows read (as ``DatasetColumns``, validated first)
        that gives the mask of the rows to return, such as the decision frames of ``dlirl
        features``: only those become a pandas frame (the checks are those of ``validate``,
        on numpy columns; a file whose columns have other types than the canonical ones is
        validated as a frame, then masked).

        The numeric columns of ``tracks`` are read-only views of the file's Arrow buffers (no
        copy of every row): set values on a copy (``tracks.copy()``, or any derived frame),
        not on the opened frame in place."""
        path = Path(path)
        meta_path, tracks_path = path / META_FILE, path / TRACKS_FILE
        meta = cls.open_meta(path)
        odd = False  # a file with other column types than the canonical ones
        try:
            # strings as indices into their distinct values where only some rows are kept
            read_dictionary = (None if keep is None else [
                c for c in pq.read_schema(tracks_path).names if COLUMNS.get(c) == "string"
                or OPTIONAL_COLUMNS.get(c) == "string"])
            if recordings is None and keep is not None:  # a chunk per row group: no copies
                table = pq.ParquetFile(tracks_path, read_dictionary=read_dictionary).read()
            elif recordings is None:
                table = pq.read_table(tracks_path)
            else:
                table = pq.read_table(tracks_path, read_dictionary=read_dictionary, filters=[
                    ("recording_id", "in", list(recordings))])
                meta = replace(meta, recordings={r: meta.recordings[r] for r in recordings
                                                 if r in meta.recordings})
            if keep is not None:
                cols = DatasetColumns.from_arrow(table, meta)
                odd = cols is None  # then checked (and coerced) as a frame, as without keep
                if cols is not None:
                    if validate:
                        cols.validate(file=tracks_path, meta_file=meta_path)
                    table = table.filter(pa.array(keep(cols)))
                    validate = False
                del cols
                table = _decoded(table)
            # a block per column on the Arrow buffers: no copy of every row into pandas'
            # consolidated 2-D blocks (its page faults were most of dlirl features' sys time)
            tracks = table.to_pandas(split_blocks=True, self_destruct=True)
            del table
        except (pa.ArrowException, OSError) as exc:
            raise DataFormatError(f"not a readable Parquet file ({exc})", file=tracks_path) from None
        ds = cls(tracks=tracks, meta=meta)
        if validate:
            ds.validate(file=tracks_path, meta_file=meta_path)
        if odd and keep is not None:
            ds = cls(tracks=ds.tracks.loc[keep(ds.columns())].reset_index(drop=True), meta=meta)
        return ds

    @staticmethod
    def open_meta(path: str | Path) -> DatasetMeta:
        """The checked meta.json of a canonical dataset folder (its tracks file must exist)."""
        path = Path(path)
        meta_path, tracks_path = path / META_FILE, path / TRACKS_FILE
        if not path.is_dir():
            raise DataFormatError("not a canonical dataset folder (no such folder)", file=path)
        for p in (meta_path, tracks_path):
            if not p.is_file():
                raise DataFormatError("missing file", file=p)
        return DatasetMeta.from_json(read_json(meta_path, what="meta.json"), file=meta_path)

    def write(self, path: str | Path) -> Path:
        """Validate and write the dataset folder atomically (temporary folder, then rename)."""
        return write_parts(path, [self])

    @staticmethod
    def recording_groups(path: str | Path, max_rows: int) -> list[list[str]]:
        """The recordings of the dataset folder ``path`` in runs of consecutive recordings of
        at most ``max_rows`` rows together (a larger recording is a run of its own): what
        ``Dataset.open(path, recordings=run)`` reads one at a time with bounded memory. One
        run holding everything where the whole dataset has at most ``max_rows`` rows. Reads
        only the recording_id column."""
        tracks_path = Path(path) / TRACKS_FILE
        try:  # as indices into one dictionary of the ids: no string per row
            rid = pq.read_table(tracks_path, columns=["recording_id"],
                                read_dictionary=["recording_id"]).column("recording_id")
            codes = rid.unify_dictionaries().combine_chunks()
        except (pa.ArrowException, OSError, KeyError) as exc:
            raise DataFormatError(f"not a readable Parquet file ({exc})", file=tracks_path) from None
        if len(codes) <= max_rows:
            return [[str(r) for r in pc.unique(codes).to_pylist()]]
        idx = codes.indices.to_numpy(zero_copy_only=False)
        names = codes.dictionary.to_pylist()
        counts = np.bincount(idx, minlength=len(names))
        first = np.full(len(names), len(idx))
        np.minimum.at(first, idx, np.arange(len(idx)))
        groups: list[list[str]] = []
        rows = 0
        for k in np.argsort(first, kind="stable")[:int((counts > 0).sum())]:  # in file order
            if groups and rows + counts[k] <= max_rows:
                groups[-1].append(str(names[k]))
                rows += int(counts[k])
            else:
                groups.append([str(names[k])])
                rows = int(counts[k])
        return groups

    # ------------------------------------------------------------ validation
    def validate(self, *, file: object = None, meta_file: object = None) -> None:
        """Check columns, dtypes, value bounds, uniqueness and frame order, and the meta entries
        (RecordingMeta.check); coerce dtypes in place (docs/data.md, "Validation at load").

        Rows must be in the canonical order: each (recording_id, track_id) one contiguous
        block with strictly increasing frames (which also rules out duplicates). String columns
        may be pandas' ``str`` dtype or object arrays of str. Integer columns may be floats
        holding whole numbers. Rows in errors are 1-based.
        """
        import pandas as pd

        file = file if file is not None else "tracks"
        for name, rec in self.meta.recordings.items():
            rec.check(name, file=meta_file if meta_file is not None else file)
        df = self.tracks
        dup_cols = df.columns[df.columns.duplicated()]
        if len(dup_cols):
            raise DataFormatError("column appears twice", file=file, column=str(dup_cols[0]))
        for col in COLUMNS:
            if col not in df.columns:
                raise DataFormatError("missing required column", file=file, column=col)
        for col, dtype in {**COLUMNS, **OPTIONAL_COLUMNS}.items():
            if col in df.columns:
                _check_column(df, col, dtype, file)
        bad_class = ~df["vehicle_class"].isin(VEHICLE_CLASSES).to_numpy()
        if bad_class.any():
            row = int(np.flatnonzero(bad_class)[0])
            raise DataFormatError(f"unknown vehicle class {short_repr(df['vehicle_class'].iloc[row])} "
                                  f"(known: {', '.join(VEHICLE_CLASSES)})", file=file,
                                  column="vehicle_class", row=row + 1)
        rec_codes, rec_names = pd.factorize(df["recording_id"])
        _check_rows(self.meta, file, rec_codes, [str(r) for r in rec_names],
                    df["lane_id"].to_numpy(), df["track_id"].to_numpy(), df["frame"].to_numpy())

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
        import pandas as pd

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
        v = self._vehicle_spans()
        return v[["recording_id", "track_id", "n_frames", "vehicle_class"]].assign(
            duration=v["t1"] - v["t0"], distance=v["distance"])

    def _vehicle_spans(self) -> pd.DataFrame:
        """``vehicles()`` with each vehicle's first and last t (t0, t1) for its duration,
        sorted by recording_id, track_id (``vehicle_spans``)."""
        import pandas as pd

        df = self.tracks
        rec_codes, rec_names = pd.factorize(df["recording_id"])
        sp = vehicle_spans(rec_codes, [str(r) for r in rec_names], df["track_id"].to_numpy(),
                           df["t"].to_numpy(), df["x"].to_numpy())
        return pd.DataFrame({
            "recording_id": df["recording_id"].iloc[sp["first"]].reset_index(drop=True),
            "track_id": sp["track_id"], "n_frames": sp["n_frames"], "t0": sp["t0"],
            "t1": sp["t1"],
            "vehicle_class": df["vehicle_class"].iloc[sp["first"]].reset_index(drop=True),
            "distance": sp["distance"],
        })

    def summary(self) -> dict[str, Any]:
        """What ``dlirl data info`` prints: counts, duration, kilometres, lanes, culture."""
        return self.columns().summary()

    def columns(self) -> DatasetColumns:
        """The rows as ``DatasetColumns`` (the frame's arrays; the known string columns as
        codes into their distinct values). For a validated frame."""
        import pandas as pd

        strings: dict[str, tuple[np.ndarray, list[str]]] = {}
        numbers: dict[str, np.ndarray] = {}
        for col, dtype in {**COLUMNS, **OPTIONAL_COLUMNS}.items():
            if col not in self.tracks.columns:
                continue
            if dtype == "string":
                codes, values = pd.factorize(self.tracks[col])
                strings[col] = (codes, [str(v) for v in values])
            else:
                numbers[col] = self.tracks[col].to_numpy()
        return DatasetColumns(numbers=numbers, strings=strings, meta=self.meta)


def vehicle_spans(rec_codes: np.ndarray, rec_names: Sequence[str], tid: np.ndarray,
                  t: np.ndarray, x: np.ndarray) -> dict[str, np.ndarray]:
    """Per vehicle (recording, track), sorted by recording name then track id: its first and
    last row (``first``, ``last``: indices of the rows as given), ``track_id``, ``n_frames``,
    first and last t (``t0``, ``t1``: min and max) and ``distance`` |x_last - x_first|. From
    the blocks of rows of each vehicle: no hashing of a million keys; rows scattered over
    several blocks are first put together by a stable sort (their order kept)."""
    rec_codes = np.asarray(rec_codes, dtype=np.int64)
    name_rank = np.argsort(np.argsort(np.asarray(rec_names, dtype=str), kind="stable"))
    rank = name_rank[rec_codes] if len(rec_names) else rec_codes
    n = len(tid)
    in_order = n < 2 or bool(np.all((rank[1:] > rank[:-1]) | (
        (rank[1:] == rank[:-1]) & (tid[1:] >= tid[:-1]))))
    rows = np.arange(n) if in_order else np.lexsort((tid, rank))  # lexsort is stable
    r_rank, r_tid = rank[rows], tid[rows]
    new = np.ones(n, dtype=bool)
    new[1:] = (r_rank[1:] != r_rank[:-1]) | (r_tid[1:] != r_tid[:-1])
    starts = np.flatnonzero(new)
    ends = np.append(starts[1:], n) - 1
    t_sorted = t[rows]
    first, last = rows[starts], rows[ends]
    return {
        "first": first, "last": last, "track_id": tid[first], "n_frames": ends - starts + 1,
        "t0": np.minimum.reduceat(t_sorted, starts) if n else np.zeros(0),
        "t1": np.maximum.reduceat(t_sorted, starts) if n else np.zeros(0),
        "distance": np.abs(x[last] - x[first]),
    }


def summarize(meta: DatasetMeta, rec_codes: np.ndarray, rec_names: Sequence[str],
              tid: np.ndarray, frame: np.ndarray, t: np.ndarray, x: np.ndarray,
              class_codes: np.ndarray, class_names: Sequence[str]) -> dict[str, Any]:
    """``Dataset.summary`` of rows given as arrays, the string columns as codes into their
    distinct values (``rec_names``, ``class_names``), in the order the rows come."""
    rec_codes = np.asarray(rec_codes, dtype=np.int64)
    sp = vehicle_spans(rec_codes, rec_names, tid, t, x)
    v_rec = rec_codes[sp["first"]]
    # per recording (by name): the last t of its vehicles minus the first
    t0 = np.full(len(rec_names), np.inf)
    t1 = np.full(len(rec_names), -np.inf)
    np.minimum.at(t0, v_rec, sp["t0"])
    np.maximum.at(t1, v_rec, sp["t1"])
    present = np.zeros(len(rec_names), dtype=bool)
    present[v_rec] = True
    by_name = [k for k in np.argsort(np.asarray(rec_names, dtype=str), kind="stable")
               if present[k]]
    dur = (t1 - t0)[by_name]
    span = int(frame.max()) - int(frame.min()) + 1 if len(frame) else 1
    # vehicles per class, most first (ties: in order of first appearance)
    v_cls = np.asarray(class_codes, dtype=np.int64)[sp["first"]]
    counts = np.bincount(v_cls, minlength=len(class_names))
    seen = np.full(len(class_names), len(v_cls))
    np.minimum.at(seen, v_cls, np.arange(len(v_cls)))
    by_count = np.lexsort((seen, -counts))
    return {
        "culture": meta.culture,
        "source_format": meta.source_format,
        "recordings": len(meta.recordings),
        "vehicles": len(sp["first"]),
        "rows": len(tid),
        "frames": _distinct(rec_codes * span + (frame - frame.min())) if len(frame) else 0,
        "duration_s": float(dur.sum()),
        "km_driven": float(sp["distance"].sum() / 1000.0),
        "lanes": {k: r.n_lanes for k, r in meta.recordings.items()},
        "frame_rates_hz": sorted({r.frame_rate for r in meta.recordings.values()}),
        "vehicle_classes": {str(class_names[k]): int(counts[k]) for k in by_count
                            if counts[k] > 0},
    }


def _distinct(keys: np.ndarray) -> int:
    """How many distinct values the integers ``keys`` hold: counted in bins where they are
    non-negative and their range is at most a few times their number (no sort or hash)."""
    if int(keys.min()) >= 0 and int(keys.max()) < 4 * len(keys) + 1024:
        return int(np.count_nonzero(np.bincount(keys)))
    return int(np.unique(keys).size)


def _check_rows(meta: DatasetMeta, file: object, rec_codes: np.ndarray,
                rec_names: Sequence[str], lane: np.ndarray, tid: np.ndarray,
                frame: np.ndarray) -> None:
    """The checks of ``Dataset.validate`` across rows: at least one row, valid recording ids
    with meta entries, lanes that exist, and the canonical order (each track one block of
    strictly increasing frames). ``rec_codes`` index ``rec_names``, one per row."""
    if len(tid) == 0:
        raise DataFormatError("dataset has no rows", file=file)
    for rec in rec_names:  # ids become path parts and 'recording/track' keys
        check_name(rec, "recording id", partial(DataFormatError, file=file, column="recording_id"))
    unknown = set(rec_names) - set(meta.recordings)
    if unknown:
        raise DataFormatError(
            f"recording {sorted(unknown)[0]!r} has no entry in meta.json", file=file,
            column="recording_id",
        )
    n_lanes = np.array([meta.recordings[r].n_lanes for r in rec_names], dtype=np.int64)
    beyond = lane > n_lanes[rec_codes]
    if beyond.any():
        row = int(np.flatnonzero(beyond)[0])
        rid = rec_names[rec_codes[row]]
        raise DataFormatError(f"lane {lane[row]} does not exist: recording "
                              f"{rid!r} has {n_lanes[rec_codes[row]]} lanes in meta.json",
                              file=file, column="lane_id", row=row + 1)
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
    k_rec, k_tid = rec_codes[starts], tid[starts]
    order = np.lexsort((k_tid, k_rec))  # stable: a repeated key's later blocks come later
    again = (k_rec[order][1:] == k_rec[order][:-1]) & (k_tid[order][1:] == k_tid[order][:-1])
    if again.any():
        row = int(starts[order[1:][again].min()]) + 1
        raise DataFormatError("a track's rows are not contiguous (rows must be sorted by "
                              "recording_id, track_id, frame)", file=file, column="track_id",
                              row=row)


def _check_column(df: pd.DataFrame, col: str, dtype: str, file: object) -> None:
    """One column of ``df``: its dtype (coerced in place where lossless), finiteness, whole
    numbers in integer columns and the physical BOUNDS."""
    import pandas as pd

    if dtype == "string":
        if df[col].isna().any():
            row = int(np.flatnonzero(df[col].isna().to_numpy())[0]) + 1
            raise DataFormatError("missing value", file=file, column=col, row=row)
        if not isinstance(df[col].dtype, pd.StringDtype) and not (
                df[col].dtype == object
                and pd.api.types.infer_dtype(df[col], skipna=False) == "string"):
            df[col] = df[col].astype(str)
        return
    coerced = _check_values(df[col].to_numpy(), col, dtype, file)
    if coerced is not None:
        df[col] = coerced


def _check_values(values: np.ndarray, col: str, dtype: str, file: object) -> np.ndarray | None:
    """The checks of one numeric or bool column ``col`` (``_check_column``); the values
    coerced to ``dtype`` where they must be stored so (None: keep them as they are)."""
    if values.dtype == bool:
        if dtype == "bool":
            return None
        values = values.astype(np.int64)  # then checked like any number (a length of 0 is bad)
    if not np.issubdtype(values.dtype, np.number):
        raise DataFormatError(f"non-numeric dtype {values.dtype}", file=file, column=col)
    if np.issubdtype(values.dtype, np.complexfloating):
        raise DataFormatError(f"complex dtype {values.dtype}", file=file, column=col)
    if not np.issubdtype(values.dtype, np.integer):
        bad = ~np.isfinite(values)
        if bad.any():
            row = int(np.flatnonzero(bad)[0]) + 1
            raise DataFormatError("NaN or infinite value", file=file, column=col, row=row)
    if dtype == "bool":
        bad = (values != 0) & (values != 1)
        if bad.any():
            row = int(np.flatnonzero(bad)[0]) + 1
            raise DataFormatError(f"expected true/false (or 0/1), got {values[row - 1].item()!r}",
                                  file=file, column=col, row=row)
        return values.astype(bool)
    if dtype == "int64" and not np.issubdtype(values.dtype, np.integer):
        bad = (values != np.round(values)) | (np.abs(values) > MAX_INT)
        if bad.any():
            row = int(np.flatnonzero(bad)[0]) + 1
            raise DataFormatError(f"not a whole number: {values[row - 1].item()!r}", file=file,
                                  column=col, row=row)
    elif dtype == "int64" and values.dtype == np.uint64 and (values > MAX_INT).any():
        row = int(np.flatnonzero(values > MAX_INT)[0]) + 1
        raise DataFormatError(f"value out of range: {values[row - 1].item()!r}", file=file,
                              column=col, row=row)
    if col in BOUNDS:
        lo, hi = BOUNDS[col]
        positive = col in ("length", "width")
        bad = (values <= lo) if positive else (values < lo)
        bad |= values > hi
        if bad.any():
            row = int(np.flatnonzero(bad)[0]) + 1
            span = f"in ({lo:g}, {hi:g}]" if positive else f"in [{lo:g}, {hi:g}]"
            raise DataFormatError(f"value {values[row - 1].item()!r} is physically impossible "
                                  f"(must be {span}, SI units)", file=file, column=col, row=row)
    if values.dtype != np.dtype(dtype):
        return values.astype(dtype)
    return None


@dataclass
class DatasetColumns:
    """A canonical dataset (or a part of one) as numpy columns, without pandas: what
    ``dlirl ingest`` reads, checks, summarises and writes. The string columns are codes into
    their distinct values (``strings[col] = (codes, values)``), every other column of
    COLUMNS/OPTIONAL_COLUMNS a numpy array in ``numbers``; rows in canonical order.
    ``Dataset.tracks`` of the same rows is ``to_dataset().tracks``."""

    numbers: dict[str, np.ndarray]
    strings: dict[str, tuple[np.ndarray, list[str]]]
    meta: DatasetMeta

    @classmethod
    def from_arrow(cls, table: pa.Table, meta: DatasetMeta) -> DatasetColumns | None:
        """The columns of a table read from a canonical file, its string columns dictionary
        encoded, as numpy arrays (numbers without a copy); None unless every column of
        COLUMNS is there and every known column has its canonical type and no null (a file
        that ``Dataset.validate`` must check, or coerce, as a frame)."""
        if len(set(table.column_names)) != table.num_columns or any(
                c not in table.column_names for c in COLUMNS):
            return None
        types = {"int64": pa.int64(), "float64": pa.float64(), "bool": pa.bool_()}
        numbers: dict[str, np.ndarray] = {}
        strings: dict[str, tuple[np.ndarray, list[str]]] = {}
        for col, dtype in {**COLUMNS, **OPTIONAL_COLUMNS}.items():
            if col not in table.column_names:
                continue
            column = table.column(col)
            if column.null_count:
                return None
            if dtype != "string":
                if column.type != types[dtype]:
                    return None
                numbers[col] = column.to_numpy()
                continue
            if not (pa.types.is_dictionary(column.type) and (
                    pa.types.is_string(column.type.value_type)
                    or pa.types.is_large_string(column.type.value_type))):
                return None
            arr = column.unify_dictionaries().combine_chunks()
            codes = arr.indices.to_numpy(zero_copy_only=False).astype(np.int64)
            values = arr.dictionary.to_pylist()
            used = np.flatnonzero(np.bincount(codes, minlength=len(values)))
            if len(used) < len(values):  # only the values of the rows read
                remap = np.zeros(len(values), dtype=np.int64)
                remap[used] = np.arange(len(used))
                codes, values = remap[codes], [values[k] for k in used]
            if len(set(values)) != len(values):
                return None
            strings[col] = (codes, [str(v) for v in values])
        return cls(numbers=numbers, strings=strings, meta=meta)

    def validate(self, *, file: object = None, meta_file: object = None) -> None:
        """``Dataset.validate`` of these rows (the same checks and messages)."""
        file = file if file is not None else "tracks"
        for name, rec in self.meta.recordings.items():
            rec.check(name, file=meta_file if meta_file is not None else file)
        for col in COLUMNS:
            if col not in self.numbers and col not in self.strings:
                raise DataFormatError("missing required column", file=file, column=col)
        for col, dtype in {**COLUMNS, **OPTIONAL_COLUMNS}.items():
            if col in self.numbers:
                coerced = _check_values(self.numbers[col], col, dtype, file)
                if coerced is not None:
                    self.numbers[col] = coerced
        codes, classes = self.strings["vehicle_class"]
        unknown = ~np.isin(np.asarray(classes, dtype=str), VEHICLE_CLASSES)
        if unknown.any():
            row = int(np.flatnonzero(unknown[codes])[0])
            raise DataFormatError(f"unknown vehicle class {short_repr(classes[codes[row]])} "
                                  f"(known: {', '.join(VEHICLE_CLASSES)})", file=file,
                                  column="vehicle_class", row=row + 1)
        rec_codes, rec_names = self.strings["recording_id"]
        _check_rows(self.meta, file, rec_codes, rec_names, self.numbers["lane_id"],
                    self.numbers["track_id"], self.numbers["frame"])

    def summary(self) -> dict[str, Any]:
        """``Dataset.summary`` of these rows."""
        n = self.numbers
        return summarize(self.meta, *self.strings["recording_id"], n["track_id"], n["frame"],
                         n["t"], n["x"], *self.strings["vehicle_class"])

    def to_arrow(self) -> pa.Table:
        """The rows as the table ``write_parts`` writes (strings as large_string, the column
        order of COLUMNS then OPTIONAL_COLUMNS): the same table as a ``Dataset``'s."""
        cols: dict[str, pa.Array] = {}
        for col in (*COLUMNS, *OPTIONAL_COLUMNS):
            if col in self.strings:
                codes, values = self.strings[col]
                cols[col] = pa.DictionaryArray.from_arrays(
                    _arrow_array(np.asarray(codes, dtype=np.int64)),
                    _arrow_strings(values)).cast(pa.large_string())
            elif col in self.numbers:
                cols[col] = _arrow_array(self.numbers[col])
        return pa.Table.from_arrays(list(cols.values()), names=list(cols))

    def to_dataset(self) -> Dataset:
        """The same rows as a ``Dataset`` (a pandas frame on the same arrays)."""
        import pandas as pd

        cols: dict[str, Any] = {}
        for col in (*COLUMNS, *OPTIONAL_COLUMNS):
            if col in self.strings:
                codes, values = self.strings[col]
                cols[col] = pd.Series(np.asarray(values, dtype=object)[codes], dtype="str")
            elif col in self.numbers:
                cols[col] = self.numbers[col]
        return Dataset(tracks=pd.DataFrame(cols, copy=False), meta=self.meta)


def _decoded(table: pa.Table) -> pa.Table:
    """``table`` with its dictionary-encoded columns as plain (large) strings again."""
    for k, f in enumerate(table.schema):
        if pa.types.is_dictionary(f.type):
            table = table.set_column(k, f.name, table.column(k).cast(pa.large_string()))
    return table


def _arrow_array(values: np.ndarray) -> pa.Array:
    """A numeric or bool numpy array as an Arrow array (numbers without a copy), built from
    its buffer: ``pa.array`` would import pandas to ask whether it is a pandas object."""
    values = np.ascontiguousarray(values)
    if values.dtype == bool:
        bits = np.packbits(values, bitorder="little")
        return pa.Array.from_buffers(pa.bool_(), len(values), [None, pa.py_buffer(bits)])
    return pa.Array.from_buffers(pa.from_numpy_dtype(values.dtype), len(values),
                                 [None, pa.py_buffer(values)])


def _arrow_strings(values: Sequence[str]) -> pa.Array:
    """A few str values as an Arrow large_string array (from its buffers, as _arrow_array)."""
    data = [v.encode() for v in values]
    offsets = np.zeros(len(data) + 1, dtype=np.int64)
    np.cumsum([len(d) for d in data], out=offsets[1:])
    return pa.Array.from_buffers(pa.large_string(), len(data),
                                 [None, pa.py_buffer(offsets), pa.py_buffer(b"".join(data))])


def write_parts(path: str | Path, parts: Iterable[Dataset | DatasetColumns], *,
                validate: bool = True,
                extra: dict[str, Any] | None = None) -> Path:
    """Write the dataset folder ``path`` from ``parts`` (datasets of different recordings,
    in turn: one part in memory at a time; each validated unless its reader did) atomically,
    their meta merged: the first part's labels, every part's recordings, and ``extra`` (read
    once the parts are exhausted; default the first part's)."""
    path = Path(path)
    with atomic_dir(path) as tmp:
        writer: pq.ParquetWriter | None = None
        meta: DatasetMeta | None = None
        try:
            for part in parts:
                if validate:
                    part.validate()
                if meta is not None and set(part.meta.recordings) & set(meta.recordings):
                    rec = sorted(set(part.meta.recordings) & set(meta.recordings))[0]
                    raise DataFormatError(f"recording {rec!r} appears twice", file=path)
                meta = part.meta if meta is None else replace(
                    meta, recordings={**meta.recordings, **part.meta.recordings})
                table = (part.to_arrow() if isinstance(part, DatasetColumns)
                         else pa.Table.from_pandas(part.tracks, preserve_index=False))
                if writer is None:
                    writer = pq.ParquetWriter(tmp / TRACKS_FILE, table.schema, compression="zstd")
                try:
                    writer.write_table(table.cast(writer.schema))
                except (pa.ArrowInvalid, ValueError):
                    raise DataFormatError(
                        f"recording {next(iter(part.meta.recordings), '?')!r} has other columns "
                        f"or dtypes than the first ({', '.join(writer.schema.names)})",
                        file=path) from None
                del table
        finally:
            if writer is not None:
                writer.close()
        if meta is None:
            raise DataFormatError("dataset has no rows", file=path)
        if extra is not None:
            meta = replace(meta, extra=dict(extra))
        (tmp / META_FILE).write_text(json.dumps(meta.to_json(), indent=2) + "\n")
    return path


def merge_summaries(parts: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The ``Dataset.summary`` of datasets of different recordings taken together."""
    out = dict(parts[0])
    for p in parts[1:]:
        for k in ("recordings", "vehicles", "rows", "frames", "duration_s", "km_driven"):
            out[k] = out[k] + p[k]
        out["lanes"] = {**out["lanes"], **p["lanes"]}
        out["frame_rates_hz"] = sorted({*out["frame_rates_hz"], *p["frame_rates_hz"]})
        classes = dict(out["vehicle_classes"])
        for c, n in p["vehicle_classes"].items():
            classes[c] = classes.get(c, 0) + n
        out["vehicle_classes"] = dict(sorted(classes.items(), key=lambda kv: -kv[1]))
    return out


def sort_tracks(df: pd.DataFrame) -> pd.DataFrame:
    """Rows in the canonical order: recording_id, track_id, frame."""
    return df.sort_values(["recording_id", "track_id", "frame"], kind="stable").reset_index(drop=True)
