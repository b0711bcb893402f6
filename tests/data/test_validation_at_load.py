"""Validation at load of canonical datasets: bad meta.json values and impossible rows are one
line naming the file and key/column/row with exit 2 through the CLI, DataFormatError in-process."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dlirl.cli import main
from dlirl.data.dataset import Dataset, DatasetMeta, RecordingMeta
from dlirl.errors import DataFormatError, SchemaError
from dlirl.features.extract import extract
from dlirl.features.schema import FeatureSchema


def _tracks(n_vehicles: int = 3, n_frames: int = 60) -> pd.DataFrame:
    rows = []
    for tid in range(1, n_vehicles + 1):
        f = np.arange(n_frames)
        rows.append(pd.DataFrame({
            "recording_id": "r", "track_id": tid, "frame": f, "t": f / 10.0,
            "x": 30.0 * tid + 20.0 * f / 10.0, "y": -1.75, "vx": 20.0, "vy": 0.0, "ax": 0.0,
            "ay": 0.0, "length": 4.5, "width": 1.8, "lane_id": 1, "vehicle_class": "car"}))
    return pd.concat(rows, ignore_index=True)


def _write(path: Path, tracks: pd.DataFrame | None = None,
           meta_edit: Callable[[dict[str, Any]], None] | None = None) -> Path:
    """A canonical folder written without validation, so it can hold what a probe put there."""
    tracks = _tracks() if tracks is None else tracks
    meta = DatasetMeta("test", "usa", {"r": RecordingMeta(10.0, (0.0, -3.5, -7.0), 300.0)})
    doc = meta.to_json()
    if meta_edit is not None:
        meta_edit(doc)
    path.mkdir(parents=True)
    pq.write_table(pa.Table.from_pandas(tracks, preserve_index=False), path / "tracks.parquet")
    (path / "meta.json").write_text(json.dumps(doc))  # json writes NaN as NaN (a probe did)
    return path


def _refused(capsys: pytest.CaptureFixture[str], argv: list[str], out: Path | None = None) -> str:
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith("dlirl: error: "), err
    if out is not None:
        assert not out.exists()
        assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}")]
    return err


def _rec(key: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def edit(doc: dict[str, Any]) -> None:
        doc["recordings"]["r"][key] = value
    return edit


@pytest.mark.parametrize(("edit", "match"), [
    (_rec("lane_boundaries", [-7.0, -3.5, 0.0]), r"lane_boundaries must be strictly descending.*"
                                                 r"value 2 \(-3.5\) is not below value 1 \(-7\)"),
    (_rec("lane_boundaries", [0.0, -3.5, -3.5]), r"value 3 \(-3.5\) is not below value 2"),
    (_rec("lane_boundaries", [0.0]), r"lane_boundaries needs both road edges"),
    (_rec("lane_boundaries", "0;-3.5"), r"lane_boundaries must be a list of numbers"),
    (_rec("lane_boundaries", [0.0, "a"]), r"lane_boundaries must be a number, got 'a'"),
    (_rec("frame_rate", float("nan")), r"recordings\.r\.frame_rate must be finite, got nan"),
    (_rec("frame_rate", 0), r"recordings\.r\.frame_rate must be in \(0, 1000\] Hz, got 0"),
    (_rec("frame_rate", True), r"frame_rate must be a number, got True"),
    (_rec("road_length", 1e308), r"road_length must be in \[0, 1e\+06\] m"),
    (_rec("speed_limit", -3.0), r"speed_limit must be null or in \(0, 150\]"),
    (lambda d: d.update(format_version=2), r"unsupported format_version 2 \(this dlirl reads "
                                           r"version 1\)"),
    (lambda d: d.pop("format_version"), r"unsupported format_version None"),
    (lambda d: d.update(culture=["usa"]), r"culture must be a string"),
    (lambda d: d.update(recordings=[1]), r"recordings must be an object"),
    (lambda d: d["recordings"]["r"].pop("frame_rate"), r"recordings\.r: missing key 'frame_rate'"),
])
def test_bad_meta_values_name_meta_json_and_key(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                edit: Callable[[dict[str, Any]], None],
                                                match: str) -> None:
    ds = _write(tmp_path / "d", meta_edit=edit)
    with pytest.raises(DataFormatError, match=match) as exc:
        Dataset.open(ds)
    assert exc.value.file == str(ds / "meta.json")
    err = _refused(capsys, ["data", "info", str(ds)])
    assert "meta.json" in err


def _set(col: str, row: int, value: Any) -> pd.DataFrame:
    t = _tracks()
    if col in ("frame", "track_id", "lane_id") and isinstance(value, float):
        t[col] = t[col].astype(np.float64)
    t.loc[row - 1, col] = value
    return t


@pytest.mark.parametrize(("tracks", "column", "row", "match"), [
    (_set("length", 7, -4.5), "length", 7, r"-4\.5 is physically impossible \(must be in "
                                           r"\(0, 100\]"),
    (_set("width", 3, 0.0), "width", 3, r"must be in \(0, 20\]"),
    (_set("vehicle_class", 5, "tank"), "vehicle_class", 5,
     r"unknown vehicle class 'tank' \(known: car, truck, bus, motorcycle\)"),
    (_set("frame", 4, 3.5), "frame", 4, r"not a whole number: 3\.5"),
    (_set("x", 9, 1e308), "x", 9, r"1e\+308 is physically impossible \(must be in "
                                  r"\[-1e\+06, 1e\+06\]"),
    (_set("vx", 2, 1e300), "vx", 2, r"must be in \[-1000, 1000\]"),
    (_set("ax", 2, -2e4), "ax", 2, r"must be in \[-10000, 10000\]"),
    (_set("lane_id", 6, 3), "lane_id", 6, r"lane 3 does not exist: recording 'r' has 2 lanes"),
    (_set("lane_id", 6, -1), "lane_id", 6, r"-1 is physically impossible"),
])
def test_impossible_rows_name_column_and_row(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                             tracks: pd.DataFrame, column: str, row: int,
                                             match: str) -> None:
    ds = _write(tmp_path / "d", tracks)
    with pytest.raises(DataFormatError, match=match) as exc:
        Dataset.open(ds)
    assert (exc.value.column, exc.value.row, exc.value.file) == (column, row,
                                                                  str(ds / "tracks.parquet"))
    err = _refused(capsys, ["data", "info", str(ds)])
    assert f"column {column!r}" in err and f"row {row}" in err
    out = tmp_path / "feats"
    _refused(capsys, ["features", str(ds), "-o", str(out)], out)


def test_whole_float_frames_and_bool_flags_are_accepted(tmp_path: Path) -> None:
    t = _tracks()
    t["frame"] = t["frame"].astype(np.float64)
    t["on_main_line"] = np.where(t["track_id"] == 2, 0.0, 1.0)
    ds = Dataset.open(_write(tmp_path / "d", t))
    assert ds.tracks["frame"].dtype == np.int64 and ds.tracks["frame"].iloc[5] == 5
    assert ds.tracks["on_main_line"].dtype == bool
    assert int(ds.tracks["on_main_line"].sum()) == 120


def test_writing_validates_the_meta_too(tmp_path: Path) -> None:
    meta = DatasetMeta("test", "usa", {"r": RecordingMeta(10.0, (-7.0, -3.5, 0.0), 300.0)})
    with pytest.raises(DataFormatError, match="strictly descending"):
        Dataset(_tracks(), meta).write(tmp_path / "d")
    assert not (tmp_path / "d").exists()


def test_no_marked_lanes_needs_the_paper_state(tmp_path: Path) -> None:
    t = _tracks().assign(lane_id=0)
    ds = Dataset.open(_write(tmp_path / "d", t, _rec("lane_boundaries", [])))
    assert ds.meta.recordings["r"].n_lanes == 0
    with pytest.raises(SchemaError, match=r"recording 'r' has none.*--no-lane-state"):
        extract(ds, progress=False)
    samples, _ = extract(ds, FeatureSchema.make(lane_state=False), progress=False)
    assert len(samples) > 0 and np.isfinite(samples.states).all()


def test_a_column_twice_is_refused() -> None:
    t = _tracks()
    t = pd.concat([t, t[["x"]]], axis=1)
    meta = DatasetMeta("test", "usa", {"r": RecordingMeta(10.0, (0.0, -3.5, -7.0), 300.0)})
    with pytest.raises(DataFormatError, match=r"column 'x': column appears twice"):
        Dataset(t, meta).validate()
