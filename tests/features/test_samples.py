"""Samples shards: the round trip and the one validation point at load (and before a save)."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dlirl.errors import DataFormatError
from dlirl.features.samples import Samples
from dlirl.features.schema import FeatureSchema

SCHEMA = FeatureSchema.make()  # 15 columns, window 4


def _samples(n: int = 3) -> Samples:
    w, f = SCHEMA.window, SCHEMA.n_features
    states = np.arange(n * w * f, dtype=np.float32).reshape(n, w, f)
    gaps = np.full((n, 8), np.nan, np.float32)
    gaps[:, 0] = 25.0
    return Samples(schema=SCHEMA, states=states, actions=np.full((n, 2), 0.5, np.float32),
                   next_states=states + 1, next_actions=np.zeros((n, 2), np.float32),
                   has_next=np.array([True] * (n - 1) + [False]), gaps=gaps,
                   closing_speeds=gaps.copy(), recording_id=np.array(["r"] * n),
                   track_id=np.arange(1, n + 1, dtype=np.int64),
                   frame=np.arange(n, dtype=np.int64) * 5, t=np.arange(n) * 0.2)


def _arrays(s: Samples) -> dict[str, Any]:
    out: dict[str, Any] = {k: getattr(s, k) for k in Samples._ARRAYS}
    out["schema_json"] = np.array(json.dumps(s.schema.to_json()))
    return out


def _write(path: Path, arrays: dict[str, Any]) -> Path:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path.write_bytes(buf.getvalue())
    return path


def test_round_trip_keeps_every_array(tmp_path: Path) -> None:
    s = _samples()
    s.save(tmp_path / "a.npz")
    back = Samples.load(tmp_path / "a.npz")
    assert back.schema == SCHEMA and len(back) == 3
    for k in Samples._ARRAYS:
        np.testing.assert_array_equal(getattr(back, k), getattr(s, k))
    assert np.isnan(back.gaps[:, 1:]).all() and (back.gaps[:, 0] == 25.0).all()


def test_truncated_shard(tmp_path: Path) -> None:
    _samples().save(tmp_path / "train.npz")
    p = tmp_path / "train.npz"
    p.write_bytes(p.read_bytes()[:500])
    with pytest.raises(DataFormatError, match=r"train\.npz: not a dlirl samples shard"):
        Samples.load(p)


@pytest.mark.parametrize(("edit", "match"), [
    (lambda a: a.update(actions=a["actions"][:2]), r"array 'actions' has 2 rows, the others 3"),
    (lambda a: a.update(track_id=a["track_id"][:2]), r"array 'track_id' has 2 rows, the "
                                                     r"others 3"),
    (lambda a: a.update(states=a["states"][:, :3]), r"array 'states' has shape \(3, 3, 15\), "
                                                    r"expected \(3, 4, 15\)"),
    (lambda a: a.update(has_next=a["has_next"].astype(np.int8)), r"'has_next' has dtype int8"),
    (lambda a: a.update(t=a["t"].astype(str)), r"array 't' has dtype <U"),
    (lambda a: a["actions"].__setitem__((1, 0), np.nan), r"'actions': non-finite value in "
                                                         r"sample 1"),
    (lambda a: a["states"].__setitem__((2, 3, 0), np.inf), r"'states': non-finite value in "
                                                           r"sample 2"),
    (lambda a: a["gaps"].__setitem__((0, 0), -np.inf), r"'gaps': non-finite value in sample 0"),
    (lambda a: a.pop("frame"), r"no array 'frame'"),
    (lambda a: a.update(schema_json=np.array("{")), r"not a dlirl samples shard"),
])
def test_bad_arrays_name_the_file_and_array(tmp_path: Path, edit: Any, match: str) -> None:
    arrays = _arrays(_samples())
    edit(arrays)
    p = _write(tmp_path / "train.npz", arrays)
    with pytest.raises(DataFormatError, match=match) as exc:
        Samples.load(p)
    assert exc.value.file == str(p)


def test_nothing_non_finite_is_saved(tmp_path: Path) -> None:
    s = _samples()
    s.next_states[0, 0, 0] = np.inf
    with pytest.raises(DataFormatError, match=r"out\.npz: array 'next_states': non-finite"):
        s.save(tmp_path / "out.npz")
    assert list(tmp_path.iterdir()) == []


def test_vehicle_runs_give_each_sample_its_vehicle_key() -> None:
    """One key per run of consecutive samples of a vehicle: track 1 of recording 'a' twice
    (its samples interrupted by track 2), track 1 of 'b' its own vehicle."""
    s = _samples(7)
    s.recording_id = np.array(["a", "a", "a", "a", "a", "b", "b"])
    s.track_id = np.array([1, 1, 2, 2, 1, 1, 1], dtype=np.int64)
    keys, run = s.vehicle_runs()
    assert keys.tolist() == ["a/1", "a/2", "a/1", "b/1"]
    assert run.tolist() == [0, 0, 1, 1, 2, 3, 3]
    assert keys[run].tolist() == s.vehicle_keys().tolist()
    assert s.select(np.zeros(7, dtype=bool)).vehicle_runs()[0].size == 0
