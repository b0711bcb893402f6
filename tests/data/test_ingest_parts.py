"""``dlirl ingest`` one recording file at a time: the dataset and the summary of reading
everything at once, and nothing written when a later recording is bad."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd

from dlirl.cli import main
from dlirl.data.dataset import Dataset
from dlirl.data.formats.highd import read_highd
from dlirl.testing.raw import highd_track_rows, write_highd_recording


def _two_recordings(src: Path, *, bad_class: bool = False) -> Path:
    write_highd_recording(src / "a", "01")  # one vehicle per carriageway
    tracks = (highd_track_rows(1, range(1, 40), x0=300.0, y=12.5, vx_img=-25.0, lane=3)
              + highd_track_rows(2, range(5, 30), x0=20.0, y=21.0, vx_img=30.0, lane=5)
              + highd_track_rows(3, range(5, 30), x0=60.0, y=25.0, vx_img=28.0, lane=6))
    metas = [{"id": 1, "class": "Car", "drivingDirection": 1},
             {"id": 2, "class": "Truck", "drivingDirection": 2},
             {"id": 3, "class": "Lorry" if bad_class else "Car", "drivingDirection": 2}]
    write_highd_recording(src / "b", "02", tracks=tracks, metas=metas)
    return src


def test_ingest_by_file_equals_reading_everything(tmp_path: Path, capsys) -> None:
    src = _two_recordings(tmp_path / "raw")
    out = tmp_path / "canon"
    assert main(["ingest", "--format", "highd", str(src), "-o", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    whole = read_highd(src)
    got = Dataset.open(out)
    pd.testing.assert_frame_equal(got.tracks, whole.tracks, check_dtype=False)
    assert got.meta.to_json() == whole.meta.to_json()
    assert list(got.meta.recordings) == ["01-lower", "01-upper", "02-lower", "02-upper"]
    assert summary == {"output": str(out), **whole.summary()}
    # by hand: 3 + 3 rows in 01, 39 + 25 + 25 in 02; 5 vehicles; classes 3 cars, 2 trucks
    assert summary["rows"] == 6 + 89 and summary["vehicles"] == 5 and summary["recordings"] == 4
    assert summary["vehicle_classes"] == {"car": 3, "truck": 2}


def test_a_bad_later_recording_leaves_nothing(tmp_path: Path, capsys) -> None:
    src = _two_recordings(tmp_path / "raw", bad_class=True)
    out = tmp_path / "canon"
    assert main(["ingest", "--format", "highd", str(src), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "02_tracksMeta.csv" in err[0] and "Lorry" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw"]  # no half-written dataset


def test_ingest_of_highd_imports_no_pandas(tmp_path: Path) -> None:
    """``dlirl ingest --format highd`` reads, checks and writes numpy and Arrow columns: it
    never imports pandas (a third of its start-up; BENCHMARKS.md, "Full size")."""
    src = _two_recordings(tmp_path / "raw")
    code = ("import sys, contextlib, io\nfrom dlirl.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            f"    rc = main(['ingest', '--format', 'highd', {str(src)!r}, '-o', "
            f"{str(tmp_path / 'canon')!r}, '--json'])\n"
            "print(rc, 'pandas' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert out.stdout.split() == ["0", "False"]
    assert Dataset.open(tmp_path / "canon").summary()["vehicles"] == 5
