"""Fixtures of the simulator tests; the builders live in dlirl.testing.sim."""

from __future__ import annotations

import numpy as np
import pytest

from dlirl.data.dataset import Dataset
from dlirl.testing.sim import LANE_Y, Track, grid, make_dataset


@pytest.fixture
def wavy_highd() -> Dataset:
    """25 Hz, three vehicles: accelerating, weaving, one changing lanes; plus noise."""
    rng = np.random.default_rng(7)
    t = grid(12.0, 25.0)
    tracks = []
    for i, (x0, v0, a0, lane) in enumerate(((10.0, 25.0, 0.4, 2), (60.0, 22.0, -0.3, 2),
                                             (30.0, 30.0, 0.1, 1))):
        x = x0 + v0 * t + 0.5 * a0 * t**2 + rng.normal(0, 0.02, t.size)
        y = LANE_Y[lane] + 0.3 * np.sin(0.7 * t + i) + rng.normal(0, 0.01, t.size)
        if i == 2:
            y = y - 3.75 / (1 + np.exp(-(t - 6.0)))  # lane 1 -> lane 2
        tracks.append(Track(i + 1, t, x, y))
    return make_dataset(tracks, frame_rate=25.0)
