"""``dlirl simulate`` end to end, and its bad input (one line, exit code 2, nothing written)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dlirl.cli import main
from dlirl.data.dataset import Dataset
from dlirl.features.schema import FeatureSchema
from dlirl.testing.sim import LANE_Y, Track, grid, make_dataset


def test_simulate_replay_writes_rollouts(wavy_highd: Dataset, tmp_path, capsys) -> None:
    wavy_highd.write(tmp_path / "ds")
    code = main(["simulate", "replay", str(tmp_path / "ds"), "-o", str(tmp_path / "roll"),
                 "--no-progress", "--json"])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["totals"]["egos"] == 3 and out["totals"]["ade_mean"] < 1e-6
    ds = Dataset.open(tmp_path / "roll")
    assert ds.meta.source_format == "rollout"
    assert {p.name for p in (tmp_path / "roll").iterdir()} == {
        "tracks.parquet", "meta.json", "per_ego.parquet", "collisions.parquet", "totals.json",
        "timing.json"}


def test_simulate_test_split_and_idm(wavy_highd: Dataset, tmp_path, capsys) -> None:
    wavy_highd.write(tmp_path / "ds")
    code = main(["simulate", "constant-velocity", str(tmp_path / "ds"), "-o",
                 str(tmp_path / "roll"), "--split", "test", "--agents", "idm", "--no-progress"])
    assert code == 0
    assert "simulated 1 egos" in capsys.readouterr().out  # 20 % of 3 vehicles, at least one
    from dlirl.features.extract import extract_samples
    from dlirl.features.splits import make_split

    test_keys = make_split(extract_samples(wavy_highd), seed=0).keys("test")
    ds = Dataset.open(tmp_path / "roll")
    assert [f"r1/{k}" for k in ds.tracks["track_id"].unique()] == test_keys


def _fails(argv: list[str], capsys) -> str:  # type: ignore[no-untyped-def]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("dlirl: error:")
    return err


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys) -> None:
    t = grid(0.6)
    make_dataset([Track(1, t, 20.0 * t, np.full(t.size, LANE_Y[2]))]).write(tmp_path / "short")
    err = _fails(["simulate", "constant-velocity", str(tmp_path / "short"), "-o",
                  str(tmp_path / "o1")], capsys)
    assert "no vehicle has the 5 consecutive decision frames" in err
    assert not (tmp_path / "o1").exists()

    from dlirl.models.dlirl import DlirlModel

    t = grid(4.0, 25.0)
    make_dataset([Track(1, t, 20.0 * t, np.full(t.size, LANE_Y[2]))],
                 frame_rate=25.0).write(tmp_path / "ds")
    DlirlModel(FeatureSchema(decision_rate_hz=3.0)).save(tmp_path / "model3hz")
    err = _fails(["simulate", str(tmp_path / "model3hz"), str(tmp_path / "ds"), "-o",
                  str(tmp_path / "o2")], capsys)
    assert "feature schema" in err and "3.0 Hz" in err
    assert not (tmp_path / "o2").exists()

    err = _fails(["simulate", str(tmp_path / "nope"), str(tmp_path / "ds"), "-o",
                  str(tmp_path / "o3")], capsys)
    assert "nope" in err and not (tmp_path / "o3").exists()
    err = _fails(["simulate", "replay", str(tmp_path / "ds"), "-o", str(tmp_path / "o4"),
                  "--egos", "0"], capsys)
    assert "--egos" in err


@pytest.mark.parametrize("flag", [["--rollouts", "0"], ["--world-range", "-1"]])
def test_bad_numbers(flag: list[str], tmp_path, capsys) -> None:
    t = grid(4.0)
    make_dataset([Track(1, t, 20.0 * t, np.full(t.size, LANE_Y[2]))]).write(tmp_path / "ds")
    err = _fails(["simulate", "replay", str(tmp_path / "ds"), "-o", str(tmp_path / "o"), *flag],
                 capsys)
    assert flag[0] in err
