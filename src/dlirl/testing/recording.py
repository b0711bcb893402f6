"""A generated highway recording for the benchmarks: vehicles enter a 3-lane road at a steady
rate and drive at lane-dependent speeds with a small wobble, at 25 Hz (highD's native rate)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from dlirl.data.dataset import Dataset, RecordingMeta, assign_lanes
from dlirl.testing import canonical

BOUNDS = (0.0, -3.75, -7.5, -11.25)


def generate(n_rows: int = 1_000_000, *, frames_per_track: int = 1000, seed: int = 0,
             frame_rate: float = 25.0) -> Dataset:
    """About ``n_rows`` rows in one recording; tracks of ``frames_per_track`` frames."""
    rng = np.random.default_rng(seed)
    n_tracks = max(1, n_rows // frames_per_track)
    lane = rng.integers(1, 4, n_tracks)
    start = np.sort(rng.integers(0, n_tracks * 4, n_tracks))  # ~ one entry every 4 frames
    speed = np.array([34.0, 30.0, 25.0])[lane - 1] + rng.normal(0, 1.0, n_tracks)
    k = np.arange(frames_per_track)
    tid = np.repeat(np.arange(1, n_tracks + 1), frames_per_track)
    frame = (start[:, None] + k[None, :]).reshape(-1)
    t_rel = np.tile(k / frame_rate, n_tracks)
    v = np.repeat(speed, frames_per_track) + 0.5 * np.sin(t_rel / 3.0)
    x = np.repeat(speed, frames_per_track) * t_rel - 1.5 * np.cos(t_rel / 3.0) + 1.5
    centre = -3.75 * np.repeat(lane, frames_per_track) + 1.875
    y = centre + 0.3 * np.sin(t_rel / 5.0 + np.repeat(rng.uniform(0, 6, n_tracks), frames_per_track))
    df = pd.DataFrame({
        "recording_id": "bench", "track_id": tid.astype(np.int64), "frame": frame.astype(np.int64),
        "t": frame / frame_rate, "x": x, "y": y, "vx": v,
        "vy": 0.06 * np.cos(t_rel / 5.0), "ax": 0.5 / 3.0 * np.cos(t_rel / 3.0),
        "ay": -0.012 * np.sin(t_rel / 5.0),
        "length": np.repeat(rng.choice([4.5, 4.8, 12.0], n_tracks), frames_per_track),
        "width": 2.0, "lane_id": assign_lanes(y, BOUNDS), "vehicle_class": "car",
    })
    return canonical(df, {"bench": RecordingMeta(frame_rate=frame_rate, lane_boundaries=BOUNDS,
                                                 road_length=float(x.max()))},
                     culture="bench", source_format="bench")
