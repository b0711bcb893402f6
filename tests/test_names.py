"""Names that become path components: only plain slugs pass, everywhere a name enters."""

from __future__ import annotations

import pandas as pd
import pytest

from dlirl.data.dataset import COLUMNS, Dataset, DatasetMeta, RecordingMeta
from dlirl.errors import ConfigError, DataFormatError
from dlirl.names import check_name, is_safe_name

SAFE = ["germany", "usa-i80", "highd-01", "01-upper", "peachtree-1", "a", "A.b_c-d", "x" * 64]
UNSAFE = ["", ".", "..", "../../ESC", "/abs/dir/X", "a/b", "a\\b", "C:", " a", "a b", "a\n",
          "-a", ".hidden", "_a", "é", "x" * 65, "a\x00"]


@pytest.mark.parametrize("name", SAFE)
def test_safe_names_pass_unchanged(name: str) -> None:
    assert check_name(name, "culture name") == name and is_safe_name(name)


@pytest.mark.parametrize("name", UNSAFE)
def test_unsafe_names_are_one_line_errors_naming_what_they_are(name: str) -> None:
    with pytest.raises(ConfigError) as exc:
        check_name(name, "culture name")
    message = str(exc.value)
    assert message.startswith(f"culture name {name!r} is not a safe name (") and "\n" not in message
    assert not is_safe_name(name)


@pytest.mark.parametrize("value", [None, 3, b"abc", ["a"]])
def test_non_strings_are_not_names(value: object) -> None:
    with pytest.raises(ConfigError):
        check_name(value, "culture name")


def test_the_caller_chooses_the_error() -> None:
    with pytest.raises(ValueError, match=r"^recording id '\.\.' is not a safe name"):
        check_name("..", "recording id", ValueError)


def _two_tracks(second_id: str) -> Dataset:
    """One-frame tracks in recordings 'r1' and ``second_id``."""
    row = {"track_id": 1, "frame": 0, "t": 0.0, "x": 0.0, "y": -1.75, "vx": 20.0, "vy": 0.0,
           "ax": 0.0, "ay": 0.0, "length": 4.5, "width": 1.8, "lane_id": 1, "vehicle_class": "car"}
    df = pd.DataFrame([{"recording_id": "r1", **row}, {"recording_id": second_id, **row}])
    recs = {r: RecordingMeta(frame_rate=5.0, lane_boundaries=(0.0, -3.5), road_length=100.0)
            for r in ("r1", second_id)}
    meta = DatasetMeta(source_format="test", culture="x", recordings=recs)
    return Dataset(tracks=df[list(COLUMNS)], meta=meta)


def test_dataset_recording_ids_are_checked() -> None:
    with pytest.raises(DataFormatError) as exc:
        _two_tracks("../up").validate(file="tracks.parquet")
    assert str(exc.value).startswith(
        "tracks.parquet, column 'recording_id': recording id '../up' is not a safe name")
    _two_tracks("up").validate()  # the same rows with a safe id pass
