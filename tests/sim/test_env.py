"""The gymnasium environment dlirl/HighwayReplay-v0."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dlirl.sim
from dlirl.data.dataset import Dataset
from dlirl.testing.sim import LANE_Y, Track, grid, make_dataset


def test_env_passes_gymnasiums_check_env(wavy_highd: Dataset) -> None:
    env = gymnasium.make(dlirl.sim.ENV_ID, dataset=wavy_highd)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs.shape == (4, 15) and obs.dtype == np.float32
    assert info["track_id"] in (1, 2, 3)


def test_env_makes_from_a_folder_and_ends_episodes(tmp_path) -> None:
    # a constant-velocity ego 40 m behind a standing car, same lane: terminated by the crash
    t = grid(8.0)
    ds = make_dataset([Track(1, t, 20.0 * t, np.full(t.size, LANE_Y[2])),
                       Track(2, t, np.full(t.size, 100.0), np.full(t.size, LANE_Y[2]))])
    ds.write(tmp_path / "ds")
    env = gymnasium.make("dlirl/HighwayReplay-v0", dataset=str(tmp_path / "ds"))
    env.reset(seed=0, options={"ego": ("r1", 1)})
    total, steps, terminated, truncated = 0.0, 0, False, False
    while not (terminated or truncated):
        _, r, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
        total += r
        steps += 1
    # overlap once 20 t + 2 > 98, t > 4.8 s: first frame t = 5.0 s, 22 steps after t = 0.6
    assert terminated and info["collided"] and info["t"] == pytest.approx(5.0)
    assert steps == 22
    assert total == pytest.approx(0.1 * 20.0 * 0.2 * 22 - 10.0)
    # as ego, the standing car is rammed by the replayed car 1 at the same time
    env.reset(options={"ego": ("r1", 2)})
    terminated = truncated = False
    while not (terminated or truncated):
        _, _, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
    assert terminated and info["collided"] and info["t"] == pytest.approx(5.0)
    # alone on the road, an episode runs to the end of the log: 41 frames, 4 to start
    alone = gymnasium.make(dlirl.sim.ENV_ID, dataset=ds.filter(tracks=[1]))
    alone.reset(seed=1)
    n = 0
    while True:
        _, _, terminated, truncated, info = alone.step(np.zeros(2, dtype=np.float32))
        n += 1
        if terminated or truncated:
            break
    assert truncated and not terminated and info["end_reason"] == "log_end" and n == 37
