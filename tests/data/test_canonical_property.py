"""Property: canonical datasets with wrong types, non-finite and huge values, in tracks.parquet
or meta.json, raise only DlirlError subclasses when opened and turned into features, and
nothing is written outside the output folder."""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from dlirl.data.dataset import COLUMNS, Dataset, DatasetMeta, RecordingMeta
from dlirl.errors import DlirlError
from dlirl.features.commands import write_features
from dlirl.features.samples import Samples


def _base() -> tuple[pd.DataFrame, dict[str, Any]]:
    rows = []
    for tid in (1, 2, 3):
        f = np.arange(30)
        rows.append(pd.DataFrame({
            "recording_id": "r", "track_id": tid, "frame": f, "t": f / 10.0,
            "x": 30.0 * tid + 2.0 * f, "y": -5.25 if tid == 3 else -1.75, "vx": 20.0, "vy": 0.0,
            "ax": 0.0, "ay": 0.0, "length": 4.5, "width": 1.8, "lane_id": 2 if tid == 3 else 1,
            "vehicle_class": "car"}))
    meta = DatasetMeta("test", "usa", {"r": RecordingMeta(10.0, (0.0, -3.5, -7.0), 300.0)})
    return pd.concat(rows, ignore_index=True), meta.to_json()


ODD_NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([1e308, -1e308, 1e300, 5e-324, 0.0, -0.0, 2.0**63, 3.5, -1.0]),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
)
JSON_VALUES = st.one_of(
    ODD_NUMBERS, st.integers(min_value=-(10**400), max_value=10**400), st.text(max_size=5),
    st.booleans(), st.none(), st.lists(ODD_NUMBERS, max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
    st.lists(st.text(max_size=2), max_size=3),
)
TRACK_COLUMNS = [*COLUMNS, "preceding_id", "on_main_line", "driver_type"]


@st.composite
def _track_edit(draw: st.DrawFn) -> tuple[str, ...] | tuple[str, str, int, Any]:
    kind = draw(st.sampled_from(["cell", "cell", "cell", "column", "drop", "rows"]))
    col = draw(st.sampled_from(TRACK_COLUMNS))
    row = draw(st.integers(0, 89))
    if kind == "cell":
        return ("cell", col, row, draw(st.one_of(ODD_NUMBERS, st.text(max_size=4))))
    if kind == "column":
        return ("column", col, row, draw(st.sampled_from(["str", "bool", "float", "int8",
                                                          "nan", "huge"])))
    if kind == "drop":
        return ("drop", col)
    return ("rows", draw(st.sampled_from(["reverse", "duplicate", "shuffle", "empty"])))


def _numeric(s: pd.Series) -> bool:
    return pd.api.types.is_numeric_dtype(s) and not pd.api.types.is_bool_dtype(s)


def _apply_track_edit(t: pd.DataFrame, edit: tuple[Any, ...], seed: int) -> pd.DataFrame:
    if edit[0] == "drop":
        return t.drop(columns=[edit[1]], errors="ignore")
    if edit[0] == "rows":
        how = edit[1]
        if how == "reverse":
            return t.iloc[::-1].reset_index(drop=True)
        if how == "duplicate":
            return pd.concat([t, t.iloc[[seed % len(t)]]], ignore_index=True) if len(t) else t
        if how == "shuffle":
            return t.sample(frac=1.0, random_state=seed).reset_index(drop=True)
        return t.iloc[:0]
    _, col, row, value = edit
    if col not in t.columns:
        t[col] = 0
    if edit[0] == "column":
        conv = {"str": lambda s: s.astype(str), "bool": lambda s: s.astype(bool),
                "float": lambda s: s.astype(np.float64) if _numeric(s) else s,
                # only values int8 holds: casting NaN or 1e300 fails in pandas, not in dlirl
                "int8": lambda s: (s.astype(np.int8) if _numeric(s) and np.isfinite(s).all()
                                   and (s.abs() < 128).all() else s),
                "nan": lambda s: pd.Series(np.nan, index=s.index),
                "huge": lambda s: pd.Series(1e300, index=s.index)}[value]
        t[col] = conv(t[col])
        return t
    if len(t) == 0:
        return t
    row = row % len(t)
    if isinstance(value, str) or not _numeric(t[col]):
        t[col] = t[col].astype(str).astype(object)  # a string column (parquet has no mixed)
        value = str(value)
    elif isinstance(value, float) or abs(value) >= 2**53:
        t[col] = t[col].astype(np.float64)
        value = float(value)
    t.loc[row, col] = value
    return t


@st.composite
def _meta_edit(draw: st.DrawFn) -> tuple[str, str | None, Any]:
    where = draw(st.sampled_from(["rec", "rec", "rec", "top", "delete"]))
    if where == "rec":
        key = draw(st.sampled_from(["frame_rate", "lane_boundaries", "road_length",
                                    "speed_limit", "x_start", "lane_boundaries"]))
        return ("rec", key, draw(JSON_VALUES))
    if where == "top":
        key = draw(st.sampled_from(["format_version", "source_format", "culture",
                                    "recordings", "extra"]))
        return ("top", key, draw(JSON_VALUES))
    return ("delete", draw(st.sampled_from(["format_version", "culture", "recordings",
                                            "frame_rate", "lane_boundaries"])), None)


def _apply_meta_edit(doc: dict[str, Any], edit: tuple[str, str | None, Any]) -> None:
    where, key, value = edit
    assert key is not None
    if where == "rec":
        doc["recordings"]["r"][key] = value
    elif where == "top":
        doc[key] = value
    elif key in doc:
        del doc[key]
    else:
        doc["recordings"]["r"].pop(key, None)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _check_pipeline(work: Path) -> None:
    """Open, summarise and turn into features: only DlirlErrors, nothing written but ``out``."""
    data = work / "data"
    before = _snapshot(data)
    out = work / "out"
    try:
        ds = Dataset.open(data)
        json.dumps(ds.summary(), allow_nan=False)  # what `data info --json` prints
        write_features(data, out, progress=False)
    except DlirlError as exc:
        event(f"refused: {type(exc).__name__}")
        assert not out.exists()
    else:
        event("features written")
        shards = [m.parent for m in out.glob("*/samples.json")]
        assert shards  # train at least
        for shard in shards:
            s = Samples.load(shard)  # validated: finite, consistent lengths
            assert np.isfinite(s.states).all() and np.isfinite(s.actions).all()
    assert _snapshot(data) == before
    assert {p.name for p in work.iterdir()} <= {"data", "out"}


def _write(work: Path, tracks: pd.DataFrame, doc: dict[str, Any]) -> bool:
    data = work / "data"
    data.mkdir()
    try:
        pq.write_table(pa.Table.from_pandas(tracks, preserve_index=False),
                       data / "tracks.parquet")
        (data / "meta.json").write_text(json.dumps(doc))
    except (pa.ArrowException, ValueError, TypeError, OverflowError):
        event("not expressible as a Parquet file")
        return False  # nothing to probe
    return True


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(edits=st.lists(_track_edit(), min_size=1, max_size=3), seed=st.integers(0, 1000))
def test_odd_tracks_raise_only_dlirl_errors(edits: list[tuple[Any, ...]], seed: int) -> None:
    tracks, doc = _base()
    for e in edits:
        tracks = _apply_track_edit(tracks, e, seed)
    with tempfile.TemporaryDirectory() as tmp:
        if _write(Path(tmp), tracks, doc):
            _check_pipeline(Path(tmp))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(edits=st.lists(_meta_edit(), min_size=1, max_size=3))
def test_odd_meta_raise_only_dlirl_errors(edits: list[tuple[str, str | None, Any]]) -> None:
    tracks, doc = _base()
    for e in edits:
        if isinstance(doc.get("recordings"), dict) and isinstance(doc["recordings"].get("r"),
                                                                  dict):
            _apply_meta_edit(doc, e)
    with tempfile.TemporaryDirectory() as tmp:
        if _write(Path(tmp), tracks, doc):
            _check_pipeline(Path(tmp))


def test_the_bounds_leave_finite_features() -> None:
    """At the edge of every bound the features are still finite (float32 holds v², jerk²)."""
    assert math.isfinite(np.float32(1e3) ** 2) and math.isfinite(np.float32(1e4 * 5.0) ** 2)
