"""The canonical dataset: write/open round trip, validation, filter, atomic writes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dlirl.data.dataset import (
    Dataset,
    DatasetColumns,
    DatasetMeta,
    RecordingMeta,
    assign_lanes,
    lane_centres,
    sort_tracks,
)
from dlirl.errors import DataFormatError


def _ds() -> Dataset:
    rows = []
    for rec, tid, n in (("a", 1, 5), ("a", 2, 3), ("b", 1, 4)):
        f = np.arange(n)
        rows.append(pd.DataFrame({
            "recording_id": rec, "track_id": tid, "frame": f, "t": f / 10.0, "x": 10.0 * f,
            "y": -1.75, "vx": 10.0, "vy": 0.0, "ax": 0.0, "ay": 0.0, "length": 4.5, "width": 1.8,
            "lane_id": 1, "vehicle_class": "car"}))
    recs = {k: RecordingMeta(10.0, (0.0, -3.5, -7.0), 100.0, None) for k in ("a", "b")}
    return Dataset(pd.concat(rows, ignore_index=True), DatasetMeta("test", "usa", recs))


def test_write_open_round_trip(tmp_path: Path) -> None:
    ds = _ds()
    ds.write(tmp_path / "d")
    back = Dataset.open(tmp_path / "d")
    pd.testing.assert_frame_equal(back.tracks, ds.tracks, check_dtype=False)
    assert back.meta == ds.meta
    assert json.loads((tmp_path / "d" / "meta.json").read_text())["culture"] == "usa"


def test_summary_counts_and_km() -> None:
    s = _ds().summary()
    assert (s["recordings"], s["vehicles"], s["rows"]) == (2, 3, 12)
    assert s["km_driven"] == pytest.approx((40 + 20 + 30) / 1000)
    assert s["lanes"] == {"a": 2, "b": 2}


def test_filter_by_recording_vehicle_and_time() -> None:
    ds = _ds()
    assert list(ds.filter(recordings=["b"]).meta.recordings) == ["b"]
    sub = ds.filter(tracks=[("a", 2)])
    assert len(sub.tracks) == 3 and set(sub.tracks["track_id"]) == {2}
    win = ds.filter(t_min=0.1, t_max=0.2)
    assert sorted(win.tracks["frame"].unique()) == [1, 2]


@pytest.mark.parametrize(("edit", "match"), [
    (lambda d: d.drop(columns=["vx"]), "'vx'.*missing required column"),
    (lambda d: d.assign(x=np.r_[np.nan, d["x"].to_numpy()[1:]]), "'x'.*row 1.*NaN"),
    (lambda d: d.iloc[[0, 0, 1]].reset_index(drop=True), "row 2.*duplicate"),
    (lambda d: d.iloc[[1, 0]].reset_index(drop=True), "row 2.*backwards"),
    (lambda d: d.iloc[[0, 5, 1]].reset_index(drop=True), "row 3.*not contiguous"),
    (lambda d: d.assign(recording_id="zz"), "'zz' has no entry"),
])
def test_validate_names_column_and_row(edit, match: str) -> None:  # type: ignore[no-untyped-def]
    ds = _ds()
    bad = Dataset(edit(ds.tracks.copy()), ds.meta)
    with pytest.raises(DataFormatError, match=match):
        bad.validate()
    with pytest.raises(DataFormatError, match=match):  # the same rows as numpy columns
        _as_columns(bad).validate()


def _as_columns(ds: Dataset) -> DatasetColumns:
    """``ds`` as the numpy columns ``dlirl ingest`` builds (strings as codes), whatever its
    column dtypes (``Dataset.columns`` is for a validated frame)."""
    strings = {}
    for c in ("recording_id", "vehicle_class"):
        codes, values = pd.factorize(ds.tracks[c])
        strings[c] = (codes, [str(v) for v in values])
    numbers = {c: ds.tracks[c].to_numpy() for c in ds.tracks.columns if c not in strings}
    return DatasetColumns(numbers=numbers, strings=strings, meta=ds.meta)


def test_columns_summarise_and_write_as_the_frame(tmp_path: Path) -> None:
    """The numpy columns of ``dlirl ingest`` give the Dataset's summary, table and frame;
    classes with as many vehicles come in order of first appearance (pandas' value_counts):
    by hand, a/1 truck, a/2 car, b/1 car, and with b/1 a truck too, 2 trucks then 1 car."""
    ds = _ds()
    ds.tracks["vehicle_class"] = np.where(ds.tracks["track_id"].to_numpy() == 1, "truck", "car")
    ds.tracks["vehicle_class"] = ds.tracks["vehicle_class"].astype("str")
    cols = _as_columns(ds)
    cols.validate()
    assert cols.summary() == ds.summary()
    assert list(ds.summary()["vehicle_classes"].items()) == [("truck", 2), ("car", 1)]
    tie = ds.filter(recordings=["a"])
    assert list(tie.summary()["vehicle_classes"].items()) == [("truck", 1), ("car", 1)]
    table = pa.Table.from_pandas(ds.tracks, preserve_index=False)
    assert cols.to_arrow().equals(table.replace_schema_metadata(None))
    pd.testing.assert_frame_equal(cols.to_dataset().tracks, ds.tracks)


def test_failed_write_leaves_nothing_and_keeps_old(tmp_path: Path) -> None:
    ds = _ds()
    ds.write(tmp_path / "d")
    before = (tmp_path / "d" / "tracks.parquet").read_bytes()
    bad = Dataset(ds.tracks.assign(x=np.nan), ds.meta)
    with pytest.raises(DataFormatError):
        bad.write(tmp_path / "d")
    with pytest.raises(DataFormatError):
        bad.write(tmp_path / "new")
    assert (tmp_path / "d" / "tracks.parquet").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]


def test_open_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(DataFormatError, match="no such folder"):
        Dataset.open(tmp_path / "nope")
    _ds().write(tmp_path / "d")
    (tmp_path / "d" / "meta.json").write_text("{")
    with pytest.raises(DataFormatError, match=r"meta.json.*not valid JSON"):
        Dataset.open(tmp_path / "d")
    (tmp_path / "d" / "tracks.parquet").write_bytes(b"junk")
    (tmp_path / "d" / "meta.json").write_text(json.dumps(_ds().meta.to_json()))
    with pytest.raises(DataFormatError, match=r"tracks.parquet.*Parquet"):
        Dataset.open(tmp_path / "d")


def test_assign_lanes_left_to_right() -> None:
    b = (0.0, -3.5, -7.0)
    np.testing.assert_array_equal(assign_lanes(np.array([-1.0, -5.0, 1.0, -8.0]), b), [1, 2, 0, 0])
    np.testing.assert_allclose(lane_centres(b), [-1.75, -5.25])


def test_sort_tracks_is_canonical_order() -> None:
    ds = _ds()
    shuffled = ds.tracks.sample(frac=1.0, random_state=0)
    pd.testing.assert_frame_equal(sort_tracks(shuffled), ds.tracks)


def test_vehicles_of_contiguous_and_scattered_rows() -> None:
    """One row per vehicle sorted by recording and track, whether each vehicle's rows are one
    block (the canonical order) or scattered (then grouped): by hand, vehicle a/1 has 5 rows
    at x = 0..40 m, t = 0..0.4 s."""
    ds = _ds()
    v = ds.vehicles()
    assert list(v.columns) == ["recording_id", "track_id", "n_frames", "vehicle_class",
                               "duration", "distance"]
    assert v[["recording_id", "track_id", "n_frames"]].values.tolist() == [
        ["a", 1, 5], ["a", 2, 3], ["b", 1, 4]]
    assert v["duration"].tolist() == pytest.approx([0.4, 0.2, 0.3])
    assert v["distance"].tolist() == pytest.approx([40.0, 20.0, 30.0])
    # b's rows first, then a/2 between two halves of a/1: a/1 is still one vehicle
    scattered = ds.tracks.iloc[[8, 9, 10, 11, 0, 1, 5, 6, 7, 2, 3, 4]].reset_index(drop=True)
    other = Dataset(scattered, ds.meta)
    pd.testing.assert_frame_equal(other.vehicles(), v)
    assert other.summary() == ds.summary()
    assert ds.summary()["frames"] == 5 + 4 and ds.summary()["duration_s"] == pytest.approx(0.7)


def test_recording_groups_in_file_order(tmp_path: Path) -> None:
    """Runs of whole recordings of at most max_rows rows: 'a' has 8 rows, 'b' 4."""
    _ds().write(tmp_path / "d")
    groups = Dataset.recording_groups
    assert groups(tmp_path / "d", 12) == groups(tmp_path / "d", 100) == [["a", "b"]]
    assert groups(tmp_path / "d", 11) == groups(tmp_path / "d", 8) == [["a"], ["b"]]
    assert groups(tmp_path / "d", 3) == [["a"], ["b"]]  # a larger recording: a run of its own


def test_opened_tracks_are_views_a_copy_takes_edits(tmp_path: Path) -> None:
    """Dataset.open hands out the Arrow buffers without a copy (read-only); a copy of the
    frame takes values in place and leaves the opened one as read."""
    _ds().write(tmp_path / "d")
    tracks = Dataset.open(tmp_path / "d").tracks
    with pytest.raises(ValueError, match="read-only"):
        tracks.loc[0, "x"] = 5.0
    edited = tracks.copy()
    edited.loc[0, "x"] = 5.0
    assert edited["x"].iloc[0] == 5.0 and tracks["x"].iloc[0] == 0.0


def test_open_keeping_some_rows_checks_them_all(tmp_path: Path) -> None:
    """``Dataset.open(keep=...)`` returns the rows of the mask, the frame of the file
    filtered, after checking every row: a NaN in a row it drops is refused all the same
    (row 2 of the file); a file with other column types (float track ids) is checked as a
    frame and gives the same rows."""
    ds = _ds()
    ds.write(tmp_path / "d")
    even = Dataset.open(tmp_path / "d", keep=lambda c: c.numbers["frame"] % 2 == 0)
    want = ds.tracks[ds.tracks["frame"] % 2 == 0].reset_index(drop=True)
    pd.testing.assert_frame_equal(even.tracks, want)
    assert even.meta == ds.meta
    bad = ds.tracks.copy()
    bad.loc[1, "x"] = np.nan
    odd_dir, nan_dir = tmp_path / "odd", tmp_path / "nan"
    for folder, frame in ((nan_dir, bad), (odd_dir, ds.tracks.astype({"track_id": float}))):
        folder.mkdir()
        pq.write_table(pa.Table.from_pandas(frame, preserve_index=False),
                       folder / "tracks.parquet")
        (folder / "meta.json").write_text((tmp_path / "d" / "meta.json").read_text())
    with pytest.raises(DataFormatError, match=r"'x'.*row 2.*NaN"):
        Dataset.open(nan_dir, keep=lambda c: c.numbers["frame"] % 2 == 0)
    odd = Dataset.open(odd_dir, keep=lambda c: c.numbers["frame"] % 2 == 0)
    pd.testing.assert_frame_equal(odd.tracks, want)
