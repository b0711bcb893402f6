"""Shard folders of samples: memory-mapped, written part by part, checked once at open, and
``dlirl features`` a run of recordings at a time with the same samples as all at once."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dlirl.errors import DataFormatError
from dlirl.features import samples as samples_mod
from dlirl.features.commands import write_features
from dlirl.features.samples import SHARD_MANIFEST, Samples, write_shard
from dlirl.features.schema import FeatureSchema
from dlirl.testing.features import constant_accel_track, make_dataset

SCHEMA = FeatureSchema.make()  # 15 columns, window 4


def _samples(n: int, rec: str = "r", start: int = 0) -> Samples:
    w, f = SCHEMA.window, SCHEMA.n_features
    states = (start + np.arange(n * w * f, dtype=np.float32)).reshape(n, w, f)
    gaps = np.full((n, 8), np.nan, np.float32)
    gaps[:, 0] = 25.0
    return Samples(schema=SCHEMA, states=states, actions=np.full((n, 2), 0.5, np.float32),
                   next_states=states + 1, next_actions=np.zeros((n, 2), np.float32),
                   has_next=np.arange(n) % 3 != 2, gaps=gaps, closing_speeds=gaps.copy(),
                   recording_id=np.array([rec] * n), track_id=start + np.arange(n, dtype=np.int64),
                   frame=np.arange(n, dtype=np.int64) * 5, t=np.arange(n) * 0.2)


def _same(a: Samples, b: Samples) -> None:
    assert a.schema == b.schema and len(a) == len(b)
    for k in Samples._ARRAYS:
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)


def test_shard_folder_round_trip_is_memory_mapped(tmp_path: Path) -> None:
    s = _samples(7)
    s.save(tmp_path / "train")
    man = json.loads((tmp_path / "train" / SHARD_MANIFEST).read_text())
    assert man["samples"] == 7 and man["arrays"]["states"] == {"dtype": "<f4",
                                                              "shape": [7, 4, 15]}
    assert man["arrays"]["recording_id"]["dtype"] == "<U1"
    back = Samples.load(tmp_path / "train")
    _same(back, s)
    assert isinstance(back.states.base, np.memmap)  # rows are read from the file when indexed
    assert np.isnan(back.gaps[:, 1:]).all()


def test_parts_written_in_turn_equal_one_save(tmp_path: Path) -> None:
    a, b = _samples(4, rec="r1"), _samples(3, rec="recording-22", start=100)
    write_shard(tmp_path / "parts", SCHEMA, 7, [a, b], id_width=len("recording-22"))
    whole = Samples.concat([a, b])
    whole.save(tmp_path / "whole")
    _same(Samples.load(tmp_path / "parts"), whole)
    man = [json.loads((tmp_path / d / SHARD_MANIFEST).read_text()) for d in ("parts", "whole")]
    assert man[0]["sha256"] == man[1]["sha256"]  # the hash is of the contents, not the writes
    assert Samples.load(tmp_path / "parts").recording_id[-1] == "recording-22"


def test_wrong_lengths_and_long_ids_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="parts hold 4 samples, not the 5 announced"):
        write_shard(tmp_path / "a", SCHEMA, 5, [_samples(4)])
    with pytest.raises(ValueError, match="longer than id_width"):
        write_shard(tmp_path / "b", SCHEMA, 6, [_samples(3, rec="r"), _samples(3, rec="r22")])
    assert list(tmp_path.iterdir()) == []  # nothing half-written


def test_changed_array_file_fails_the_hash(tmp_path: Path) -> None:
    _samples(5).save(tmp_path / "train")
    f = tmp_path / "train" / "actions.npy"
    raw = bytearray(f.read_bytes())
    raw[-4:] = np.float32(0.25).tobytes()  # still finite, still the right shape
    f.write_bytes(bytes(raw))
    with pytest.raises(DataFormatError, match=r"train: contents do not match the sha256"):
        Samples.load(tmp_path / "train")


def test_non_finite_value_found_in_a_later_chunk(tmp_path: Path, monkeypatch) -> None:
    s = _samples(10)
    s.save(tmp_path / "train")
    a = np.load(tmp_path / "train" / "states.npy", mmap_mode="r+")
    a[8, 1, 2] = np.nan  # the hash would fail too; the finiteness check comes first
    a.flush()
    del a
    monkeypatch.setattr(samples_mod, "CHUNK_ROWS", 3)  # rows 0-2, 3-5, 6-8, 9
    with pytest.raises(DataFormatError, match=r"array 'states': non-finite value in sample 8"):
        Samples.load(tmp_path / "train")


@pytest.mark.parametrize(("edit", "match"), [
    (lambda d: (d / "frame.npy").unlink(), r"frame\.npy: missing array file of 'frame'"),
    (lambda d: (d / "t.npy").write_bytes(b"\x93NUMPY garbage"), r"t\.npy: not a readable"),
    (lambda d: (d / SHARD_MANIFEST).unlink(), r"not a dlirl samples shard \(no samples\.json\)"),
    (lambda d: np.save(d / "track_id.npy", np.arange(3, dtype=np.int32)),
     r"array 'track_id' has dtype <i4 and shape \[3\], samples\.json says"),
])
def test_broken_shard_folder_names_the_file(tmp_path: Path, edit, match: str) -> None:
    _samples(3).save(tmp_path / "train")
    edit(tmp_path / "train")
    with pytest.raises(DataFormatError, match=match):
        Samples.load(tmp_path / "train")


def test_npz_shards_are_still_read(tmp_path: Path) -> None:
    s = _samples(3)
    s.save(tmp_path / "train.npz")
    assert (tmp_path / "train.npz").is_file()
    _same(Samples.load(tmp_path / "train.npz"), s)


def _three_recordings(tmp_path: Path) -> str:
    tracks = {i: {**constant_accel_track(60, x0=40.0 * (i % 5), lane=1 + i % 3),
                  "recording": ("r1", "rec-2", "a-long-recording-3")[i % 3]}
              for i in range(1, 16)}
    tracks[99] = {**constant_accel_track(15, x0=900.0), "recording": "rec-2"}  # skipped
    return str(make_dataset(tracks).write(tmp_path / "ds"))


def test_features_in_runs_of_recordings_equal_all_at_once(tmp_path: Path) -> None:
    ds = _three_recordings(tmp_path)
    one = write_features(ds, tmp_path / "one", lane_state=False, seed=3, progress=False)
    # 60 rows a track, 5 or 6 tracks a recording: every recording is a run of its own
    runs = write_features(ds, tmp_path / "runs", lane_state=False, seed=3, progress=False,
                          part_rows=100)
    assert runs == {**one, "dataset": one["dataset"]}
    assert one["tracks"] == 16 and one["tracks_skipped"] == 1 and one["samples"] == 15 * 8
    for s in ("train", "val", "test"):
        _same(Samples.load(tmp_path / "runs" / s), Samples.load(tmp_path / "one" / s))
    assert (json.loads((tmp_path / "runs" / "manifest.json").read_text())
            == json.loads((tmp_path / "one" / "manifest.json").read_text()))
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == [
        "manifest.json", "summary.json", "test", "train", "val"]  # the parked runs are gone
    ids = Samples.load(tmp_path / "runs" / "train").recording_id
    assert "a-long-recording-3" in set(ids.tolist())  # the widest id, though not the first


def test_features_in_runs_without_samples_writes_nothing(tmp_path: Path) -> None:
    tracks = {1: {**constant_accel_track(10), "recording": "r1"},
              2: {**constant_accel_track(12, x0=50.0), "recording": "r2"}}
    ds = str(make_dataset(tracks).write(tmp_path / "ds"))
    with pytest.raises(DataFormatError, match="no samples: all 2 tracks are shorter"):
        write_features(ds, tmp_path / "out", lane_state=False, progress=False, part_rows=5)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_split_shards_copied_a_few_rows_at_a_time_are_the_same(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch,
                                                                ) -> None:
    """The split's samples are copied SELECT_ROWS rows of a part at a time: 7 rows (8
    samples a track, so chunks end inside tracks and some hold no sample of a split) give
    the same shard files, byte for byte, as one copy of everything."""
    from dlirl.features import commands

    ds = _three_recordings(tmp_path)
    write_features(ds, tmp_path / "whole", lane_state=False, seed=3, progress=False)
    monkeypatch.setattr(commands, "SELECT_ROWS", 7)
    write_features(ds, tmp_path / "chunks", lane_state=False, seed=3, progress=False)
    for s in ("train", "val", "test"):
        files = sorted(p.name for p in (tmp_path / "whole" / s).iterdir())
        assert len(files) == 12
        for name in files:
            assert ((tmp_path / "chunks" / s / name).read_bytes()
                    == (tmp_path / "whole" / s / name).read_bytes()), (s, name)
