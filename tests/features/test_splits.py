"""Splits never share a vehicle; fractions are seeded and nested; manifests round-trip."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dlirl.errors import ConfigError, DataFormatError
from dlirl.features.extract import extract_samples
from dlirl.features.splits import Split, make_split, select_fraction, select_vehicles
from dlirl.testing.features import constant_accel_track, make_dataset

KEYS = [f"r{i % 3}/{i}" for i in range(200)]


def _dataset(n_rec: int = 4, per_rec: int = 5):
    tracks = {}
    for r in range(n_rec):
        for j in range(per_rec):
            tracks[r * 100 + j] = {**constant_accel_track(30, x0=30.0 * j, lane=1 + j % 3),
                                   "recording": f"rec{r}"}
    return make_dataset(tracks)


def test_vehicle_split_never_shares_a_vehicle_and_covers_all() -> None:
    ds = _dataset()
    s = make_split(ds, "vehicle", test=0.2, val=0.1, seed=3)
    parts = [set(s.train), set(s.val), set(s.test)]
    assert sum(len(p) for p in parts) == 20 and len(set.union(*parts)) == 20
    assert (len(s.test), len(s.val)) == (4, 2)
    assert make_split(ds, "vehicle", seed=3) == s
    assert make_split(ds, "vehicle", seed=4) != s


def test_recording_split_keeps_recordings_whole() -> None:
    s = make_split(_dataset(), "recording", test=0.25, val=0.25, seed=0)
    recs = {name: {k.split("/")[0] for k in s.keys(name)} for name in ("train", "val", "test")}
    assert all(len(v) == 1 for k, v in recs.items() if k != "train")
    assert not (recs["train"] & recs["test"]) and not (recs["val"] & recs["test"])
    assert s.recordings["test"] == sorted(recs["test"])


def test_split_of_samples_matches_the_split_of_their_dataset() -> None:
    ds = _dataset()
    samples = extract_samples(ds)
    s = make_split(samples, seed=1)
    assert s == make_split(ds, seed=1)
    train = s.samples(samples, "train")
    assert set(np.unique(train.vehicle_keys())) <= set(s.train)
    assert len(train) + len(s.samples(samples, "val")) + len(s.samples(samples, "test")) == len(
        samples)


def test_fractions_are_seeded_nested_and_order_free() -> None:
    one = select_fraction(KEYS, 0.01, seed=7)
    two = select_fraction(KEYS, 0.02, seed=7)
    assert (len(one), len(two)) == (2, 4)
    assert set(one) <= set(two)
    assert select_fraction(list(reversed(KEYS)), 0.02, seed=7) == two
    assert select_fraction(KEYS, 0.02, seed=8) != two
    assert select_vehicles(KEYS, 4, seed=7) == two
    assert select_fraction(KEYS, 1.0, seed=0) == sorted(KEYS)
    assert len(select_fraction(KEYS, 0.0001, seed=0)) == 1  # never an empty draw


@pytest.mark.parametrize("bad", [0.0, -0.1, 1.5])
def test_fraction_outside_zero_one_is_a_config_error(bad: float) -> None:
    with pytest.raises(ConfigError, match=r"\(0, 1\]"):
        select_fraction(KEYS, bad, seed=0)


def test_bad_split_settings_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="nothing to train"):
        make_split(_dataset(), test=0.6, val=0.5)
    with pytest.raises(ConfigError, match="too few"):
        make_split(_dataset(n_rec=2), "recording", test=0.3, val=0.3)
    with pytest.raises(ConfigError, match="unknown split method"):
        make_split(_dataset(), "window")
    with pytest.raises(ConfigError, match=r"\[1, 200\]"):
        select_vehicles(KEYS, 201, seed=0)


def test_manifest_round_trip_and_bad_manifest(tmp_path) -> None:
    s = make_split(_dataset(), seed=2)
    s.save(tmp_path / "m.json")
    assert Split.load(tmp_path / "m.json") == s
    d = json.loads((tmp_path / "m.json").read_text())
    assert d["method"] == "vehicle" and d["seed"] == 2 and d["counts"]["test"] == 4
    (tmp_path / "bad.json").write_text('{"method": "vehicle"}')
    with pytest.raises(DataFormatError, match=r"bad\.json"):
        Split.load(tmp_path / "bad.json")
    sub = s.dataset(_dataset(), "test")
    assert len(sub.vehicles()) == 4
