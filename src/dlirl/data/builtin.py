"""Datasets shipped inside the package (``dlirl data list``).

``ngsim-i80-lane1``: real NGSIM I-80 car-following in one lane (see builtin/PROVENANCE.md).
The file has longitudinal positions only, so the canonical rows assume what it lacks: one lane
(lane 1, 12 ft = 3.66 m wide, centred on y = 0, vy = ay = 0), every vehicle a car of 4.5 m x
1.8 m, ``local_y_ft`` taken as the front-centre (as in NGSIM) so x = local_y - 4.5 / 2 (m).
x, vx and ax come from Savitzky-Golay smoothing of the positions (21 frames = 2.1 s, order 3),
as for the NGSIM reader. ``track_id`` is the file's ``track_index``.
"""

from __future__ import annotations

from importlib import resources
from typing import Any

import numpy as np
import pandas as pd

from dlirl.data.dataset import Dataset, DatasetMeta, RecordingMeta
from dlirl.data.formats.ngsim import FRAME_RATE, FT, LANE_WIDTH_FT, SMOOTH_ORDER, SMOOTH_WINDOW
from dlirl.data.smoothing import savgol_tracks, segment_starts
from dlirl.errors import ConfigError

ASSUMED_LENGTH = 4.5  # m
ASSUMED_WIDTH = 1.8  # m
SERIES = ("reconstructed", "ngsim_original")

_BUILTIN: dict[str, dict[str, Any]] = {
    "ngsim-i80-lane1": {
        "name": "ngsim-i80-lane1",
        "description": "NGSIM I-80 (Emeryville, CA) lane 1 (HOV): every vehicle of the lane for "
                       "965.9 s at 10 Hz, longitudinal positions only (374 vehicles per series)",
        "file": "ngsim_i80_lane1.csv.gz",
        "culture": "usa",
        "series": list(SERIES),
        "default_series": "reconstructed",
        "licence": "MIT (c) 2021 Terry Zhang; NGSIM data US public domain",
        "assumptions": f"one lane, vy = 0, every vehicle a car {ASSUMED_LENGTH} m x "
                       f"{ASSUMED_WIDTH} m, positions are the front-centre",
    },
}


def list_builtin() -> list[dict[str, Any]]:
    """Name, description, culture, series, licence and assumptions of each built-in dataset."""
    return [{k: v for k, v in d.items() if k != "file"} for d in _BUILTIN.values()]


def is_builtin(name: str) -> bool:
    return name in _BUILTIN


def load_builtin(name: str, series: str = "reconstructed") -> Dataset:
    """The built-in dataset ``name`` as a canonical Dataset. ConfigError for an unknown name or
    series."""
    if name not in _BUILTIN:
        raise ConfigError(f"unknown built-in dataset {name!r}; known: {', '.join(_BUILTIN)}")
    if series not in SERIES:
        raise ConfigError(f"unknown series {series!r} of {name!r}; known: {', '.join(SERIES)}")
    info = _BUILTIN[name]
    with resources.files("dlirl.data").joinpath("builtin", info["file"]).open("rb") as fh:
        raw = pd.read_csv(fh, compression="gzip", dtype={"series": str, "track_index": np.int64,
                                                          "frame": np.int64,
                                                          "local_y_ft": np.float64})
    raw = raw.loc[raw["series"] == series].sort_values(["track_index", "frame"],
                                                        ignore_index=True)
    tid = raw["track_index"].to_numpy()
    frame = raw["frame"].to_numpy()
    x_front = raw["local_y_ft"].to_numpy() * FT
    starts = segment_starts(tid, frame)
    x, vx, ax = savgol_tracks(x_front - ASSUMED_LENGTH / 2, starts, window=SMOOTH_WINDOW,
                              polyorder=SMOOTH_ORDER, dt=1.0 / FRAME_RATE)
    vx, ax = np.nan_to_num(vx), np.nan_to_num(ax)  # one-frame tracks: speed unknown
    n = len(raw)
    rec = "i80-lane1"
    half = LANE_WIDTH_FT * FT / 2
    tracks = pd.DataFrame({
        "recording_id": np.full(n, rec, dtype=object), "track_id": tid, "frame": frame,
        "t": frame / FRAME_RATE, "x": x, "y": np.zeros(n), "vx": vx, "vy": np.zeros(n),
        "ax": ax, "ay": np.zeros(n), "length": np.full(n, ASSUMED_LENGTH),
        "width": np.full(n, ASSUMED_WIDTH), "lane_id": np.ones(n, dtype=np.int64),
        "vehicle_class": np.full(n, "car", dtype=object),
    }, copy=False)
    lo = float(np.min(x - ASSUMED_LENGTH / 2))
    hi = float(np.max(x + ASSUMED_LENGTH / 2))
    meta = DatasetMeta(
        source_format="ngsim-i80-lane1", culture=info["culture"],
        recordings={rec: RecordingMeta(frame_rate=FRAME_RATE, lane_boundaries=(half, -half),
                                       road_length=hi - lo, speed_limit=None, x_start=lo)},
        extra={"builtin": name, "series": series, "assumptions": info["assumptions"],
               "smoothing": {"method": "savgol", "window_frames": SMOOTH_WINDOW,
                             "window_s": SMOOTH_WINDOW / FRAME_RATE, "polyorder": SMOOTH_ORDER},
               "licence": info["licence"]},
    )
    ds = Dataset(tracks=tracks, meta=meta)
    ds.validate()
    return ds
