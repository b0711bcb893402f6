"""AD4CHE to the canonical dataset (docs/data.md, "AD4CHE"): the highD layout
(dlirl.data.formats.levelx) at 30 Hz, with its differences as data: classes with spaces,
lane markings optional, lanes from positions, laneId >= 100 off the main line."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from dlirl.data.dataset import Dataset, DatasetColumns
from dlirl.data.formats.levelx import Layout, iter_levelx, read_levelx

#: AD4CHE: laneId >= 100 marks ramps and other areas off the main line.
MAIN_LINE_MAX_LANE = 100

AD4CHE = Layout(
    "ad4che", markings_required=False, strip_classes=True, lanes_from_position=True,
    main_line_max_lane=MAIN_LINE_MAX_LANE,
    lanes_note=("lane_id from the centre's y and the lane markings; laneId >= 100 -> "
                "on_main_line False, lane_id 0; without markings, lanes ranked by the "
                "median y of each laneId and boundaries midway between them"))


def read_ad4che(path: str | Path, *, culture: str = "china") -> Dataset:
    """Read AD4CHE recordings (highD layout at 30 Hz; ``orientation``/``ego_offset`` ignored;
    classes case-insensitive; ``laneId >= 100`` -> ``on_main_line`` False and lane 0; missing
    lane markings tolerated). Searches folders recursively (``DJI_00NN/NN_tracks.csv``)."""
    return read_levelx(path, AD4CHE, culture)


def iter_ad4che(path: str | Path, *, culture: str = "china"
                ) -> tuple[Iterator[DatasetColumns], dict[str, Any]]:
    """``read_ad4che`` one recording file at a time (dlirl.data.formats.levelx.iter_levelx)."""
    return iter_levelx(path, AD4CHE, culture)
