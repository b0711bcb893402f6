"""[train] groups: one culture vector per driver type of the source (dlirl.experiments.runner.
sample_groups, the archetype's cache key)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dlirl.data.dataset import Dataset
from dlirl.errors import ConfigError
from dlirl.experiments.config import default
from dlirl.experiments.runner import archetype_train_key, sample_groups
from dlirl.testing.train import idm_samples, toy_dataset


def _typed(tmp_path: Path, types: list[str] | None) -> Path:
    """toy_dataset's 4 vehicles (tracks 1-4 of recording r1), with a driver_type per track."""
    ds = toy_dataset(4, 4.0, seed=0)
    tracks = ds.tracks.copy()
    if types is not None:
        tracks["driver_type"] = np.array(types, dtype=object)[tracks["track_id"].to_numpy() - 1]
    return Dataset(tracks=tracks, meta=ds.meta).write(tmp_path / "ds")


def test_each_sample_gets_the_index_of_its_vehicles_driver_type(tmp_path: Path) -> None:
    path = _typed(tmp_path, ["slow", "fast", "slow", "medium"])
    s = idm_samples(30.0, 4, 10, seed=0, recording="r1")  # tracks 1-4, 10 samples each
    s = s.select(np.random.default_rng(0).permutation(len(s)))  # any order of the rows
    ids, names = sample_groups(path, s, "driver_type")
    assert names == ["fast", "medium", "slow"]  # sorted: the group index is its position
    by_track = {1: 2, 2: 0, 3: 2, 4: 1}
    assert ids.tolist() == [by_track[int(t)] for t in s.track_id]


def test_a_dataset_without_the_column_is_a_one_line_error_naming_it(tmp_path: Path) -> None:
    path = _typed(tmp_path, None)
    s = idm_samples(30.0, 4, 10, seed=0, recording="r1")
    with pytest.raises(ConfigError, match="no 'driver_type' column") as e:
        sample_groups(path, s, "driver_type")
    assert "\n" not in str(e.value)


def test_the_default_leaves_the_archetype_cache_key_as_before() -> None:
    """groups = "none" is left out of the key (caches made before the key existed stay
    valid); any other value is in it."""
    assert default("train.groups") == "none"
    base = {"archetype_epochs": 4, "lane_changes": "expected"}
    assert archetype_train_key({**base, "groups": "none"}) == {"archetype_epochs": 4}
    assert archetype_train_key({**base, "groups": "driver_type"}) == {
        "archetype_epochs": 4, "groups": "driver_type"}


def _experiment(tmp_path: Path, types: list[str] | None) -> tuple[object, Path]:
    """A one-epoch experiment on a toy source of 12 vehicles (driver types by track, where
    given), grouped by driver_type."""
    from dlirl.experiments.config import parse_config

    ds = toy_dataset(12, 20.0, seed=0)
    tracks = ds.tracks.copy()
    if types is not None:
        tracks["driver_type"] = np.array(types, dtype=object)[tracks["track_id"].to_numpy() - 1]
    Dataset(tracks=tracks, meta=ds.meta).write(tmp_path / "src")
    toy_dataset(10, 20.0, seed=1).write(tmp_path / "tgt")
    cfg = parse_config({
        "name": "g", "seeds": [0], "source": {"dataset": "src"},
        "targets": [{"dataset": "tgt", "name": "tgt"}],
        "schemes": {"cross_cultural": [], "localized": [1.0], "idm": [], "ablations": [],
                    "cumulants": ["learned"]},
        "train": {"archetype_epochs": 1, "groups": "driver_type", "selection": "loss"},
        "sim": {"egos": 2}, "metrics": {"realism_rollouts": 0}}, base_dir=tmp_path)
    return cfg, tmp_path / "out"


def test_a_grouped_experiment_trains_one_w_per_driver_type(tmp_path: Path) -> None:
    from dlirl.experiments.runner import prepare
    from dlirl.models.checkpoint import load_model

    cfg, out = _experiment(tmp_path, ["calm", "brisk"] * 6)
    ctx = prepare(cfg, out, progress=False)  # type: ignore[arg-type]
    model = load_model(ctx.archetypes["learned"], kind="dlirl")
    assert model.config.n_groups == 2 and model.lon.w.shape == (2, 12)
    assert model.meta["groups"] == {"column": "driver_type", "names": ["brisk", "calm"]}
    assert not np.array_equal(model.lon.w[0].detach().numpy(), model.lon.w[1].detach().numpy())


def test_a_grouped_experiment_on_a_source_without_types_fails_before_training(
        tmp_path: Path) -> None:
    from dlirl.experiments.runner import prepare

    cfg, out = _experiment(tmp_path, None)
    with pytest.raises(ConfigError) as e:
        prepare(cfg, out, progress=False)  # type: ignore[arg-type]
    assert str(e.value) == (f"source 'src' ({tmp_path / 'src'}): [train] groups = "
                            "'driver_type', but the dataset has no 'driver_type' column")
    assert not any((out / "cache" / "archetypes").glob("*/model.json"))
