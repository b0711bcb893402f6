"""Tiny canonical datasets built by hand for the simulator tests, and a scripted policy."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from dlirl.data.dataset import Dataset, RecordingMeta, assign_lanes
from dlirl.features.schema import FeatureSchema
from dlirl.models.policy import Observation
from dlirl.testing import canonical

#: Three lanes of 3.75 m, left to right: lane 1 centre 5.625, lane 2 1.875, lane 3 -1.875.
BOUNDS = (7.5, 3.75, 0.0, -3.75)
LANE_Y = {1: 5.625, 2: 1.875, 3: -1.875}


@dataclass
class Track:
    track_id: int
    t: np.ndarray  # s, on the dataset's frame grid
    x: np.ndarray
    y: np.ndarray
    length: float = 4.0
    width: float = 1.8


def make_dataset(tracks: Sequence[Track], *, frame_rate: float = 5.0, recording: str = "r1",
                 bounds: Sequence[float] = BOUNDS, road_length: float = 1000.0,
                 culture: str = "testland") -> Dataset:
    """A one-recording canonical dataset; velocities and accelerations by finite differences."""
    parts = []
    for tr in tracks:
        dt = 1.0 / frame_rate
        vx = np.gradient(tr.x, dt) if tr.x.size > 1 else np.zeros(1)
        vy = np.gradient(tr.y, dt) if tr.y.size > 1 else np.zeros(1)
        ax = np.gradient(vx, dt) if tr.x.size > 1 else np.zeros(1)
        ay = np.gradient(vy, dt) if tr.y.size > 1 else np.zeros(1)
        parts.append(pd.DataFrame({
            "recording_id": recording, "track_id": tr.track_id,
            "frame": np.rint(tr.t * frame_rate).astype(np.int64), "t": tr.t,
            "x": tr.x, "y": tr.y, "vx": vx, "vy": vy, "ax": ax, "ay": ay,
            "length": tr.length, "width": tr.width,
            "lane_id": assign_lanes(tr.y, bounds), "vehicle_class": "car",
        }))
    return canonical(pd.concat(parts, ignore_index=True), {
        recording: RecordingMeta(frame_rate=frame_rate, lane_boundaries=tuple(bounds),
                                 road_length=road_length, speed_limit=None, x_start=0.0)},
        culture=culture)


def grid(duration: float, rate: float = 5.0, t0: float = 0.0) -> np.ndarray:
    """Times t0, t0 + 1/rate, ... up to t0 + duration (inclusive)."""
    n = round(duration * rate) + 1
    return t0 + np.arange(n) / rate


class ScriptedPolicy:
    """Returns ``script(step)`` for every ego at the step-th call (a Policy for tests)."""

    def __init__(self, script: Callable[[int], tuple[float, float]]) -> None:
        self.schema = FeatureSchema()
        self.script = script
        self.calls = 0
        self.seen: list[np.ndarray] = []

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        self.seen.append(obs.states.copy())
        a = np.tile(np.asarray(self.script(self.calls), dtype=np.float64), (obs.states.shape[0], 1))
        self.calls += 1
        return a


