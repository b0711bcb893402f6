"""Tiny canonical datasets and worlds, built by hand for the feature and culture tests."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from dlirl.data.dataset import Dataset, RecordingMeta, assign_lanes
from dlirl.features.state import World
from dlirl.testing import canonical

#: Three lanes of 3.5 m, left to right: lane 1 centre y=-1.75, lane 2 -5.25, lane 3 -8.75.
BOUNDS = (0.0, -3.5, -7.0, -10.5)


def lane_y(lane: int) -> float:
    return -3.5 * lane + 1.75


def make_world(vehicles: Sequence[dict[str, Any]], *, neighbour_ids: np.ndarray | None = None,
               bounds: Sequence[float] = BOUNDS) -> World:
    """A World from per-vehicle dicts (x, lane or y, vx, ...); missing values get defaults:
    a 4 m x 2 m car in group 0, centred in its lane, no lateral motion."""
    n = len(vehicles)

    def col(name: str, default: Any) -> np.ndarray:
        return np.array([v.get(name, default) for v in vehicles])

    lane = np.array([v.get("lane", 1) for v in vehicles], dtype=np.int64)
    y = np.array([v.get("y", lane_y(int(ln))) for v, ln in zip(vehicles, lane)], dtype=np.float64)
    if any("y" in v for v in vehicles):
        lane = np.where([("lane" in v) for v in vehicles], lane, assign_lanes(y, bounds))
    centres = np.array([lane_y(int(ln)) if ln >= 1 else yy for ln, yy in zip(lane, y)])
    return World(
        group=col("group", 0).astype(np.int64), track_id=np.array(
            [v.get("id", i + 1) for i, v in enumerate(vehicles)], dtype=np.int64),
        x=col("x", 0.0).astype(float), y=y, vx=col("vx", 30.0).astype(float),
        vy=col("vy", 0.0).astype(float), ax_prev=col("ax", 0.0).astype(float),
        ay_prev=col("ay", 0.0).astype(float), length=col("length", 4.0).astype(float),
        width=col("width", 2.0).astype(float), lane_id=lane, lane_centre_y=centres,
        road_left_y=np.full(n, bounds[0]), road_right_y=np.full(n, bounds[-1]),
        neighbour_ids=neighbour_ids,
    )


def make_dataset(tracks: dict[int, dict[str, Any]], *, frame_rate: float = 25.0,
                 recording: str = "r1", bounds: Sequence[float] = BOUNDS,
                 culture: str = "test", extra_recordings: dict[str, Any] | None = None,
                 ) -> Dataset:
    """A canonical dataset from per-track arrays: {track_id: {"frame": [...], "x": [...], ...}}.

    Scalars broadcast over a track's frames; vx/vy/ax/ay default to the gradient of x/y; y
    defaults to the centre of ``lane`` (default 1); lane_id is assigned from y.
    """
    parts = []
    for tid, spec in tracks.items():
        frame = np.asarray(spec["frame"], dtype=np.int64)
        n = frame.size
        t = frame / frame_rate
        x = np.broadcast_to(np.asarray(spec.get("x", 0.0), dtype=float), (n,)).copy()
        y = np.broadcast_to(np.asarray(spec.get("y", lane_y(spec.get("lane", 1))), dtype=float),
                            (n,)).copy()
        dt = 1.0 / frame_rate
        vx = spec.get("vx", np.gradient(x, dt) if n > 1 else 0.0)
        vy = spec.get("vy", np.gradient(y, dt) if n > 1 else 0.0)
        vx = np.broadcast_to(np.asarray(vx, dtype=float), (n,)).copy()
        vy = np.broadcast_to(np.asarray(vy, dtype=float), (n,)).copy()
        ax = spec.get("ax", np.gradient(vx, dt) if n > 1 else 0.0)
        ay = spec.get("ay", np.gradient(vy, dt) if n > 1 else 0.0)
        part = pd.DataFrame({
            "recording_id": spec.get("recording", recording), "track_id": tid, "frame": frame,
            "t": t, "x": x, "y": y, "vx": vx, "vy": vy,
            "ax": np.broadcast_to(np.asarray(ax, dtype=float), (n,)),
            "ay": np.broadcast_to(np.asarray(ay, dtype=float), (n,)),
            "length": spec.get("length", 4.0), "width": spec.get("width", 2.0),
            "lane_id": assign_lanes(y, bounds), "vehicle_class": spec.get("cls", "car"),
        })
        parts.append(part)
    df = pd.concat(parts, ignore_index=True)
    recs = {r: RecordingMeta(frame_rate=frame_rate, lane_boundaries=tuple(bounds),
                             road_length=1000.0) for r in sorted(df["recording_id"].unique())}
    return canonical(df, recs, culture=culture)


def constant_accel_track(n_frames: int, *, x0: float = 0.0, v0: float = 20.0, a: float = 1.0,
                         frame_rate: float = 25.0, lane: int = 2) -> dict[str, Any]:
    """Exact positions of constant acceleration ``a`` from speed ``v0``."""
    frame = np.arange(n_frames)
    t = frame / frame_rate
    return {"frame": frame, "x": x0 + v0 * t + 0.5 * a * t**2, "vx": v0 + a * t, "ax": a,
            "lane": lane}


def highway_dataset() -> Dataset:
    """Three vehicles, 4 s at 25 Hz: a leader and a follower in lane 2, one car in lane 3."""
    frames = np.arange(100)
    t = frames / 25.0
    return make_dataset({
        1: {"frame": frames, "x": 100.0 + 25.0 * t, "lane": 2},
        2: {"frame": frames, "x": 76.0 + 30.0 * t, "lane": 2},
        3: {"frame": frames, "x": 60.0 + 28.0 * t, "lane": 3},
    })
