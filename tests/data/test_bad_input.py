"""Bad raw input through ``dlirl ingest``: one line naming file/column/row, exit 2, no output."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dlirl.cli import main
from dlirl.data.formats.levelx import TRACKS_HEADER
from dlirl.data.readers import read_raw
from dlirl.errors import ConfigError
from dlirl.testing.raw import write_highd_recording, write_ngsim_dtg, write_ngsim_original


def _ingest(capsys: pytest.CaptureFixture[str], fmt: str, src: Path, out: Path) -> str:
    try:
        code = main(["ingest", "--format", fmt, str(src), "-o", str(out)])
    except SystemExit as exc:  # argparse's own usage errors (e.g. an unknown --format choice)
        code = int(exc.code or 0)
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("dlirl: error: "), err
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}")]
    return err


def _edit(path: Path, line: int, old: str, new: str) -> None:
    lines = path.read_text().splitlines()
    assert old in lines[line]
    lines[line] = lines[line].replace(old, new, 1)
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture
def raw(tmp_path: Path) -> Path:
    return write_highd_recording(tmp_path / "raw")


def test_missing_file(raw: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (raw / "01_tracksMeta.csv").unlink()
    err = _ingest(capsys, "highd", raw, tmp_path / "out")
    assert "01_tracksMeta.csv" in err and "missing file" in err


def test_missing_column(raw: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = raw / "01_tracks.csv"
    _edit(p, 0, "xVelocity", "xVelocityX")
    err = _ingest(capsys, "highd", raw, tmp_path / "out")
    assert "01_tracks.csv" in err and "'xVelocity'" in err and "missing column" in err


def test_non_numeric_value(raw: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = raw / "01_tracks.csv"
    lines = p.read_text().splitlines()
    fields = lines[2].split(",")
    fields[2] = "abc"  # column x of data row 2
    lines[2] = ",".join(fields)
    p.write_text("\n".join(lines) + "\n")
    err = _ingest(capsys, "highd", raw, tmp_path / "out")
    assert "01_tracks.csv" in err and "'x'" in err and "row 2" in err and "abc" in err


def test_nan_in_required_column(raw: Path, tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    p = raw / "01_tracks.csv"
    lines = p.read_text().splitlines()
    fields = lines[4].split(",")
    fields[3] = "NaN"  # column y of data row 4
    lines[4] = ",".join(fields)
    p.write_text("\n".join(lines) + "\n")
    err = _ingest(capsys, "highd", raw, tmp_path / "out")
    assert "'y'" in err and "row 4" in err


def _set_field(path: Path, row: int, column: str, value: str) -> None:
    """Data row ``row`` (1-based) of ``column`` in a highD XX_tracks.csv set to ``value``."""
    lines = path.read_text().splitlines()
    fields = lines[row].split(",")
    fields[TRACKS_HEADER.index(column)] = value
    lines[row] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(("column", "value", "match"), [
    ("id", "1.5", "'id'.*row 3.*not a whole number: 1.5"),
    ("laneId", "", "'laneId'.*row 3.*missing"),
    ("leftFollowingId", "x7", "'leftFollowingId'.*row 3.*not a number: 'x7'"),
    ("frame", "99999999999999999999", "'frame'.*row 3.*out of range"),
])
def test_bad_value_in_an_integer_column(raw: Path, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str], column: str,
                                        value: str, match: str) -> None:
    """ids, frames, lanes and neighbour ids are parsed as integers; a value that is not one
    still gets the message naming the column, the row and the value."""
    _set_field(raw / "01_tracks.csv", 3, column, value)
    err = _ingest(capsys, "highd", raw, tmp_path / "out")
    assert re.search(match, err), err


def test_whole_numbers_written_as_floats_read_as_integers(raw: Path, tmp_path: Path) -> None:
    """``3.0`` in an integer column (a file written by a float-only tool) reads as 3, the same
    dataset as ``3``."""
    p = raw / "01_tracks.csv"
    plain = read_raw("highd", raw)
    lines = p.read_text().splitlines()
    for row, col, form in ((3, "id", "{}.0"), (3, "frame", "{}.0"), (4, "laneId", "{}e0"),
                           (5, "leftFollowingId", "{}.00")):
        _set_field(p, row, col, form.format(lines[row].split(",")[TRACKS_HEADER.index(col)]))
    assert p.read_text().splitlines()[3].startswith("3.0,1.0,")  # frame 3 of vehicle 1
    floats = read_raw("highd", raw)
    pd.testing.assert_frame_equal(floats.tracks, plain.tracks)
    assert floats.tracks["track_id"].dtype == np.int64


def test_duplicate_vehicle_frame(raw: Path, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    p = raw / "01_tracks.csv"
    lines = p.read_text().splitlines()
    lines.insert(2, lines[1])  # data row 2 repeats data row 1
    p.write_text("\n".join(lines) + "\n")
    err = _ingest(capsys, "highd", raw, tmp_path / "out")
    assert "duplicate" in err and "'frame'" in err and "row 2" in err


def test_frames_going_backwards(raw: Path, tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    p = raw / "01_tracks.csv"
    lines = p.read_text().splitlines()
    lines[2], lines[3] = lines[3], lines[2]  # vehicle 1: frames 1, 3, 2
    p.write_text("\n".join(lines) + "\n")
    err = _ingest(capsys, "highd", raw, tmp_path / "out")
    assert "backwards" in err and "row 3" in err


def test_empty_file(raw: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (raw / "01_tracks.csv").write_text("")
    err = _ingest(capsys, "highd", raw, tmp_path / "out")
    assert "01_tracks.csv" in err and "empty" in err


def test_truncated_last_line(raw: Path, tmp_path: Path,
                             capsys: pytest.CaptureFixture[str]) -> None:
    p = raw / "01_tracks.csv"
    text = p.read_text().rstrip("\n")
    p.write_text(text[: len(text) - 30])  # the last of 6 data rows cut short
    err = _ingest(capsys, "highd", raw, tmp_path / "out")
    assert "01_tracks.csv" in err and "row 6" in err and "truncated" in err


def test_unknown_format(raw: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    err = _ingest(capsys, "foo", raw, tmp_path / "out")
    assert "highd" in err and "ngsim" in err
    with pytest.raises(ConfigError, match="known formats: highd, ad4che, ngsim, sumo-fcd"):
        read_raw("foo", raw)


def test_ngsim_truncated_and_non_numeric(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    p = write_ngsim_original(tmp_path / "t.txt")
    lines = p.read_text().splitlines()
    lines[9] = lines[9].replace("1113433", "x113433", 1)  # Global_Time of data row 10
    p.write_text("\n".join(lines) + "\n")
    err = _ingest(capsys, "ngsim", p, tmp_path / "out")
    assert "'Global_Time'" in err and "row 10" in err
    p = write_ngsim_original(tmp_path / "u.txt")
    lines = p.read_text().splitlines()
    p.write_text("\n".join(lines[:-1] + [" ".join(lines[-1].split()[:7])]) + "\n")
    err = _ingest(capsys, "ngsim", p, tmp_path / "out")
    assert "row 80" in err and "truncated" in err


def test_failed_ingest_keeps_existing_output(raw: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    assert main(["ingest", "--format", "highd", str(raw), "-o", str(out)]) == 0
    before = (out / "tracks.parquet").read_bytes()
    (raw / "01_tracks.csv").write_text("")
    assert main(["ingest", "--format", "highd", str(raw), "-o", str(out)]) == 2
    assert (out / "tracks.parquet").read_bytes() == before
    capsys.readouterr()


def test_ngsim_csv_cut_inside_its_last_field(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    p = write_ngsim_dtg(tmp_path / "n.csv")  # Location "us-101" is the last field
    text = p.read_text().rstrip("\n")
    assert text.endswith(",us-101")
    p.write_text(text[:-3])  # the last (80th) row now says "us-"
    err = _ingest(capsys, "ngsim", p, tmp_path / "out")
    assert "n.csv" in err and "'Location'" in err and "row 80" in err and "alone" in err


@pytest.mark.parametrize("value", ["1e22", "-1"])
def test_ngsim_global_time_out_of_range(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                        value: str) -> None:
    p = write_ngsim_original(tmp_path / "t.txt")
    lines = p.read_text().splitlines()
    fields = lines[40].split()
    fields[3] = value  # Global_Time of data row 41 (vehicle 2's first row)
    lines[40] = "   ".join(fields)
    p.write_text("\n".join(lines) + "\n")
    err = _ingest(capsys, "ngsim", p, tmp_path / "out")
    assert "'Global_Time'" in err and "row 41" in err and "[0, 1e+13] ms" in err


def test_ngsim_global_time_of_another_period(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    p = write_ngsim_original(tmp_path / "t.txt")
    lines = p.read_text().splitlines()
    fields = lines[7].split()
    fields[3] = str(int(fields[3]) + 3_600_000)  # an hour late: a period of its own
    lines[7] = "   ".join(fields)
    p.write_text("\n".join(lines) + "\n")
    err = _ingest(capsys, "ngsim", p, tmp_path / "out")
    assert "'Global_Time'" in err and "row 8" in err and "alone" in err


def test_highd_nul_byte_in_a_header_name(raw: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    p = raw / "01_tracks.csv"
    p.write_bytes(p.read_bytes().replace(b"precedingId", b"preceding\x00Id", 1))
    err = _ingest(capsys, "highd", raw, tmp_path / "out")
    assert "01_tracks.csv" in err and "'preceding\\x00Id'" in err and "NUL" in err


def test_highd_some_neighbour_columns_missing(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    header = [c for c in TRACKS_HEADER if c != "leftAlongsideId"]
    raw = write_highd_recording(tmp_path / "raw", track_header=header)
    err = _ingest(capsys, "highd", raw, tmp_path / "out")
    assert "01_tracks.csv" in err and "'leftAlongsideId'" in err and "missing column" in err


def test_highd_repeated_lane_marking(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    raw = write_highd_recording(tmp_path / "raw", upper="8.0;12.0;12.0")
    err = _ingest(capsys, "highd", raw, tmp_path / "out")
    assert "01_recordingMeta.csv" in err and "'upperLaneMarkings'" in err and "repeat" in err
