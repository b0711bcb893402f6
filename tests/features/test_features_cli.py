"""``dlirl features``: shards, manifest, summary; errors give one line, exit 2, no output."""

from __future__ import annotations

import json

import numpy as np

from dlirl.cli import main
from dlirl.features.samples import Samples
from dlirl.features.splits import Split
from dlirl.testing.features import constant_accel_track, make_dataset


def _write(tmp_path, tracks):
    return str(make_dataset(tracks).write(tmp_path / "ds"))


def test_features_writes_shards_manifest_and_summary(tmp_path, capsys) -> None:
    tracks = {i: constant_accel_track(60, x0=40.0 * i, lane=1 + i % 3) for i in range(1, 11)}
    tracks[99] = constant_accel_track(15, x0=900.0)  # 3 decision steps: skipped
    ds = _write(tmp_path, tracks)
    out = tmp_path / "feat"
    assert main(["features", ds, "-o", str(out), "--seed", "5", "--no-lane-state", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["tracks"] == 11 and res["tracks_skipped"] == 1
    assert res["vehicles_per_split"] == {"train": 7, "val": 1, "test": 2}
    manifest = json.loads((out / "manifest.json").read_text())
    split = Split.load(out / "manifest.json")
    assert split.seed == 5 and manifest["schema"]["columns"][-1] == "ttc_right_back"
    train = Samples.load(out / manifest["shards"]["train"][0])
    assert train.states.shape[1:] == (4, 12)
    assert set(np.unique(train.vehicle_keys())) == set(split.train)
    assert manifest["shards"] == {"train": ["train"], "val": ["val"], "test": ["test"]}
    assert (out / "train" / "samples.json").is_file() and (out / "train" / "states.npy").is_file()
    total = sum(len(Samples.load(out / s)) for s in ("train", "val", "test"))
    assert total == res["samples"] == 10 * 8
    assert json.loads((out / "summary.json").read_text())["samples"] == total


def test_empty_result_is_exit_2_and_writes_nothing(tmp_path, capsys) -> None:
    ds = _write(tmp_path, {1: constant_accel_track(10), 2: constant_accel_track(12, x0=50.0)})
    out = tmp_path / "feat"
    assert main(["features", ds, "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no samples" in err[0] and "2 tracks" in err[0]
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]  # no temporary folder left behind


def test_bad_rate_is_exit_2(tmp_path, capsys) -> None:
    ds = _write(tmp_path, {1: constant_accel_track(60)})
    assert main(["features", ds, "-o", str(tmp_path / "f"), "--rate", "3"]) == 2
    assert "not an integer multiple" in capsys.readouterr().err
    assert not (tmp_path / "f").exists()
