"""``dlirl ingest`` and ``dlirl data info|list`` end to end through the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dlirl.cli import main
from dlirl.data.dataset import Dataset
from dlirl.testing.raw import write_highd_recording, write_ngsim_dtg


def _json(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict:  # type: ignore[type-arg]
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)  # type: ignore[no-any-return]


def test_ingest_highd_then_info(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    raw = write_highd_recording(tmp_path / "raw")
    out = tmp_path / "canon"
    r = _json(capsys, ["ingest", "--format", "highd", str(raw), "-o", str(out), "--json"])
    assert r["output"] == str(out) and r["culture"] == "germany"
    assert (r["recordings"], r["vehicles"], r["rows"]) == (2, 2, 6)
    ds = Dataset.open(out)
    assert set(ds.meta.recordings) == {"01-upper", "01-lower"}
    info = _json(capsys, ["data", "info", str(out), "--json"])
    assert info["lanes"] == {"01-upper": 2, "01-lower": 2}
    # vehicle 1: 3 frames at 30 m/s and 25 Hz = 2.4 m; vehicle 2: 3 frames at 20 m/s = 1.6 m
    assert info["km_driven"] == pytest.approx(0.004)
    assert main(["data", "info", str(out)]) == 0
    assert "2 vehicles" in capsys.readouterr().out


def test_ingest_culture_label(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = write_ngsim_dtg(tmp_path / "n.csv")
    r = _json(capsys, ["ingest", "--format", "ngsim", str(src), "-o", str(tmp_path / "o"),
                       "--culture", "california", "--json"])
    assert r["culture"] == "california"
    assert Dataset.open(tmp_path / "o").meta.culture == "california"


def test_data_list_and_builtin_info(capsys: pytest.CaptureFixture[str]) -> None:
    items = _json(capsys, ["data", "list", "--json"])
    assert [d["name"] for d in items] == ["ngsim-i80-lane1"]
    info = _json(capsys, ["data", "info", "ngsim-i80-lane1", "--json"])
    assert info["vehicles"] == 374 and info["culture"] == "usa"
    orig = _json(capsys, ["data", "info", "ngsim-i80-lane1:ngsim_original", "--json"])
    assert orig["rows"] == 68923 and orig["km_driven"] != info["km_driven"]


def test_info_on_missing_dataset_is_one_line(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["data", "info", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nope" in err and "ngsim-i80-lane1" in err
