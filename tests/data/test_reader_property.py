"""Property: malformed rows thrown at every reader give a DataFormatError and nothing else."""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dlirl.data.readers import READERS, read_raw
from dlirl.errors import DataFormatError
from dlirl.testing.raw import write_highd_recording, write_ngsim_dtg, write_ngsim_original

SUMO_HEADER = ("timestep_time;vehicle_id;vehicle_x;vehicle_y;vehicle_angle;vehicle_type;"
               "vehicle_speed;vehicle_lane;vehicle_acceleration;vehicle_accelerationLat;"
               "vehicle_posLat;vehicle_speedLat")


def _sumo(folder: Path) -> tuple[Path, list[Path]]:
    folder.mkdir(parents=True, exist_ok=True)
    rows = [f"{t:.2f};v{k};{10 + 20 * t + 30 * k:.2f};-1.75;90.00;DEFAULT_VEHTYPE;20.00;e_0;"
            "0.00;0.00;0.00;0.00" for t in (0.0, 0.5, 1.0, 1.5) for k in (0, 1)]
    p = folder / "fcd.csv"
    p.write_text("\n".join([SUMO_HEADER, *rows]) + "\n")
    return p, [p]


def _highd(folder: Path) -> tuple[Path, list[Path]]:
    write_highd_recording(folder)
    return folder, sorted(folder.iterdir())


def _ngsim_original(folder: Path) -> tuple[Path, list[Path]]:
    folder.mkdir(parents=True, exist_ok=True)
    p = write_ngsim_original(folder / "trajectories.txt")
    return p, [p]


def _ngsim_dtg(folder: Path) -> tuple[Path, list[Path]]:
    folder.mkdir(parents=True, exist_ok=True)
    p = write_ngsim_dtg(folder / "ngsim.csv")
    return p, [p]


CASES: dict[str, tuple[str, Callable[[Path], tuple[Path, list[Path]]]]] = {
    "highd": ("highd", _highd),
    "ad4che": ("ad4che", _highd),
    "ngsim-original": ("ngsim", _ngsim_original),
    "ngsim-dtg25": ("ngsim", _ngsim_dtg),
}
if "sumo-fcd" in READERS:  # its module is written by the synthetic-cultures issue
    CASES["sumo-fcd"] = ("sumo-fcd", _sumo)

ODD_VALUES = st.one_of(
    st.sampled_from(["", "nan", "NaN", "inf", "-inf", "-1", "0", "1e400", "1.5", "abc", '"',
                     ";", "1;2", "99999999999999999999", "-0", " ", "\t", "1e-320", "100"]),
    st.text(max_size=6),
)
MUTATION = st.one_of(
    st.tuples(st.just("field"), st.integers(0, 10**6), st.integers(0, 40), ODD_VALUES),
    st.tuples(st.just("delete"), st.integers(0, 10**6)),
    st.tuples(st.just("duplicate"), st.integers(0, 10**6)),
    st.tuples(st.just("swap"), st.integers(0, 10**6), st.integers(0, 10**6)),
    st.tuples(st.just("truncate"), st.integers(0, 10**6)),
    st.tuples(st.just("insert"), st.integers(0, 10**6), st.text(max_size=30)),
    st.tuples(st.just("bytes"), st.binary(min_size=1, max_size=4)),
)


def _mutate(path: Path, m: tuple) -> None:  # type: ignore[type-arg]
    if m[0] == "bytes":
        path.write_bytes(path.read_bytes() + m[1])
        return
    text = path.read_text(encoding="utf-8", errors="replace")
    lines = text.splitlines()
    if not lines:
        return
    i = m[1] % len(lines)
    kind = m[0]
    if kind == "field":
        sep = ";" if ";" in lines[i] and "," not in lines[i] else ("," if "," in lines[i] else None)
        fields = lines[i].split(sep) if sep else lines[i].split()
        if fields:
            fields[m[2] % len(fields)] = m[3]
        lines[i] = (sep or " ").join(fields)
    elif kind == "delete":
        del lines[i]
    elif kind == "duplicate":
        lines.insert(i, lines[i])
    elif kind == "swap":
        j = m[2] % len(lines)
        lines[i], lines[j] = lines[j], lines[i]
    elif kind == "truncate":
        path.write_text(text[: m[1] % (len(text) + 1)])
        return
    elif kind == "insert":
        lines.insert(i, m[2])
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("case", sorted(CASES))
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_malformed_rows_raise_only_data_format_errors(case: str, data: st.DataObject) -> None:
    fmt, make = CASES[case]
    with tempfile.TemporaryDirectory() as tmp:
        src, files = make(Path(tmp) / "raw")
        for m in data.draw(st.lists(MUTATION, min_size=1, max_size=3)):
            _mutate(files[data.draw(st.integers(0, len(files) - 1))], m)
        try:
            read_raw(fmt, src)
        except DataFormatError as exc:
            assert str(exc)  # a message the user can act on
