"""Training data from shard folders: memory-mapped into the trainers, the same numbers as the
samples in memory, and the target's fraction drawn the same way."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dlirl.features.samples import Samples
from dlirl.features.splits import make_split
from dlirl.io import write_json
from dlirl.models import transform
from dlirl.testing.train import idm_samples
from dlirl.train.data import load_split_samples
from dlirl.train.dlirl import recalibrate, train_archetype


def _features(tmp_path: Path, s: Samples) -> Path:
    """A features folder as ``dlirl features`` writes it, of the samples ``s``."""
    out = tmp_path / "feats"
    split = make_split(s, "vehicle", test=0.2, val=0.2, seed=0)
    shards = {}
    for name in ("train", "val", "test"):
        split.samples(s, name).save(out / name)
        shards[name] = [name]
    write_json(out / "manifest.json", {"split": split.to_json(), "shards": shards,
                                       "schema": s.schema.to_json(), "culture": "toy"})
    return out


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Samples]:
    s = idm_samples(30.0, 10, 30, seed=4)
    return _features(tmp_path_factory.mktemp("shards"), s), s


def test_a_features_folder_is_memory_mapped_not_copied(folder: tuple[Path, Samples]) -> None:
    path, s = folder
    data = load_split_samples(path)
    assert data.culture == "toy"
    assert isinstance(data.train.states.base, np.memmap)  # one shard: no concatenation copy
    assert len(data.train) + len(data.val) + len(data.test) == len(s)
    split = make_split(s, "vehicle", test=0.2, val=0.2, seed=0)
    np.testing.assert_array_equal(data.train.states, split.samples(s, "train").states)
    # the fraction of a target is read by index from the map into memory (a small sample)
    tr, _, n_vehicles = data.fraction(0.5, seed=1, what="recalibration", min_samples=1)
    assert n_vehicles == 3 and not isinstance(tr.states.base, np.memmap)
    assert set(np.unique(tr.vehicle_keys())) <= set(split.train)


def test_training_on_the_map_gives_the_numbers_of_memory(folder: tuple[Path, Samples]) -> None:
    path, _ = folder
    data = load_split_samples(path)
    in_memory = [d.select(np.arange(len(d))) for d in (data.train, data.val)]
    assert not isinstance(in_memory[0].states.base, np.memmap)
    models = [train_archetype(tr, va, epochs=1, batch_size=64, seed=3, progress=False)
              for tr, va in ((data.train, data.val), in_memory)]
    a, b = (m.state_dict() for m in models)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)  # same seed, same batches, same weights
    assert models[0].meta["samples_sha256"] == models[1].meta["samples_sha256"]
    w = [recalibrate(models[0], d.select(np.arange(len(d))) if i else d, seed=0, max_steps=50
                     ).lon.w.detach() for i, d in enumerate((data.train,) * 2)]
    assert torch.equal(w[0], w[1])


def test_input_statistics_in_chunks_equal_one_pass(monkeypatch) -> None:
    s = idm_samples(30.0, 12, 40, seed=2)
    whole = transform.input_statistics(s.states, s.schema)
    monkeypatch.setattr(transform, "STATS_CHUNK", 37)  # 14 chunks, the last one short
    chunked = transform.input_statistics(s.states, s.schema)
    for x, y in zip(whole, chunked, strict=True):
        np.testing.assert_array_equal(x, y)  # bit for bit: the same order of additions
    # by hand: the mean of vx over every frame of every window
    vx = s.states[..., s.schema.index("vx")].astype(np.float64)
    cols = transform.plain_columns(s.schema)
    assert chunked[0][cols.index(s.schema.index("vx"))] == pytest.approx(vx.mean(), rel=1e-6)


def test_old_npz_features_folders_still_load(tmp_path: Path) -> None:
    s = idm_samples(30.0, 6, 20, seed=5)
    path = _features(tmp_path, s)
    man = json.loads((path / "manifest.json").read_text())
    for name in ("train", "val", "test"):  # the layout dlirl features wrote before shard folders
        Samples.load(path / name).save(path / f"{name}.npz")
        man["shards"][name] = [f"{name}.npz"]
    write_json(path / "manifest.json", man)
    data = load_split_samples(path)
    assert not isinstance(data.train.states.base, np.memmap)
    assert len(data.train) + len(data.val) + len(data.test) == len(s)
