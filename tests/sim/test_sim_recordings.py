"""``dlirl simulate --egos K`` reads only the recordings of its egos and drives the same
rollouts as ``simulate`` on the whole dataset."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dlirl.cli import main
from dlirl.data.dataset import Dataset
from dlirl.features.schema import FeatureSchema
from dlirl.models.checkpoint import load_policy
from dlirl.models.dlirl import DlirlModel
from dlirl.sim import DEFAULT_WORLD_RANGE, simulate
from dlirl.sim.rollout import choose_egos, read_log
from dlirl.testing.sim import LANE_Y, Track, grid, make_dataset

# file order differs from the name order that simulate sorts its candidates by
RECORDINGS = ("c", "a", "d", "b")


def _recording(name: str, seed: int) -> Dataset:
    """25 Hz: three vehicles long enough to be egos, and one of 0.4 s that is not."""
    rng = np.random.default_rng(seed)
    t = grid(8.0, 25.0)
    tracks = [Track(k + 1, t, rng.uniform(0, 200) + rng.uniform(20, 30) * t,
                    LANE_Y[1 + k % 2] + 0.2 * np.sin(0.5 * t + k)) for k in range(3)]
    short = grid(0.4, 25.0)
    tracks.append(Track(9, short, 300.0 + 25.0 * short, np.full(short.size, LANE_Y[2])))
    return make_dataset(tracks, frame_rate=25.0, recording=name)


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    parts = [_recording(r, seed=k) for k, r in enumerate(RECORDINGS)]
    meta = replace(parts[0].meta, recordings={r: p.meta.recordings[r]
                                              for r, p in zip(RECORDINGS, parts, strict=True)})
    path = tmp_path_factory.mktemp("multi") / "ds"
    Dataset(pd.concat([p.tracks for p in parts], ignore_index=True), meta).write(path)
    DlirlModel(FeatureSchema()).save(path.parent / "model")
    return path


def test_the_egos_chosen_a_recording_at_a_time_are_simulate_s(folder: Path) -> None:
    whole = Dataset.open(folder)
    policy = load_policy(folder.parent / "model")
    for egos, seed in ((3, 0), (5, 2), (100, 1)):  # 100: every one of the 12 candidates
        ran = simulate(policy, whole, egos=egos, seed=seed, progress=False)
        picked = ran.per_ego[["recording_id", "track_id"]].drop_duplicates()
        want = sorted(zip(picked["recording_id"], picked["track_id"].astype(int)))
        got = choose_egos(folder, policy.schema, egos, seed=seed, max_rows=1)  # one per read
        assert len(got) == min(egos, 12) and sorted(got) == want
        assert all(track != 9 for _, track in got)  # too short to start
    got = choose_egos(folder, policy.schema, 12, vehicles=["a/1", "b/2", "b/9"], max_rows=1)
    assert got == [("a", 1), ("b", 2)]


def test_the_log_read_a_recording_at_a_time_drives_the_same_rollouts(folder: Path) -> None:
    policy = load_policy(folder.parent / "model")
    runs = [simulate(policy, data, egos=5, seed=3, stochastic=True, progress=False)
            for data in (Dataset.open(folder), read_log(folder, policy.schema, max_rows=1))]
    assert runs[0].totals == runs[1].totals and runs[0].totals["egos"] == 5
    pd.testing.assert_frame_equal(runs[0].per_ego, runs[1].per_ego)
    pd.testing.assert_frame_equal(runs[0].rollouts.tracks, runs[1].rollouts.tracks)
    assert runs[0].rollouts.meta == runs[1].rollouts.meta
    log = read_log(folder, policy.schema, recordings=["d", "a"], max_rows=1)
    assert log.rec_names == ["a", "d"] and set(log.meta.recordings) == {"a", "d"}


def test_simulate_reads_only_the_egos_recordings_with_the_same_rollouts(
        folder: Path, tmp_path: Path, capsys, monkeypatch) -> None:
    model = folder.parent / "model"
    whole = Dataset.open(folder)
    ran = simulate(load_policy(model), whole, egos=2, seed=4, stochastic=True, progress=False,
                   world_range=DEFAULT_WORLD_RANGE)
    ran.write(tmp_path / "whole")
    egos_recs = set(ran.per_ego["recording_id"])
    assert len(egos_recs) <= 2

    opened: list[set[str]] = []
    real_open = Dataset.open

    def spy(path, **kw):  # type: ignore[no-untyped-def]
        ds = real_open(path, **kw)
        opened.append(set(ds.tracks["recording_id"]))
        return ds

    monkeypatch.setattr(Dataset, "open", staticmethod(spy))
    assert main(["simulate", str(model), str(folder), "-o", str(tmp_path / "cli"), "--egos",
                 "2", "--seed", "4", "--stochastic", "--no-progress", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["totals"] == json.loads((tmp_path / "whole" / "totals.json").read_text())
    # the last read is the simulation's: the egos' recordings only
    assert opened[-1] == egos_recs and opened[-1] != set(RECORDINGS)
    for name in ("per_ego.parquet", "tracks.parquet", "collisions.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "cli" / name),
                                      pd.read_parquet(tmp_path / "whole" / name))
    assert (json.loads((tmp_path / "cli" / "meta.json").read_text())
            == json.loads((tmp_path / "whole" / "meta.json").read_text()))
