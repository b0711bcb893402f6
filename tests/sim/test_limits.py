"""The simulator's motion limits: no reversing, the action box, the jerk limit, counted clips."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import dlirl.sim
from dlirl.data.dataset import Dataset
from dlirl.sim import ACTION_HIGH, ACTION_LOW, JERK_MAX, MotionLimits, ReplayPolicy, simulate
from dlirl.testing.sim import LANE_Y, ScriptedPolicy, Track, grid, make_dataset


def _cruise(seconds: float = 20.0, v: float = 20.0) -> Dataset:
    """One vehicle alone in lane 2 at a constant speed (its logged actions are 0)."""
    t = grid(seconds)
    return make_dataset([Track(1, t, v * t, np.full(t.size, LANE_Y[2]))])


def test_the_limits_are_the_gymnasium_box_and_ten_metres_per_second_cubed() -> None:
    assert ACTION_LOW == (-8.0, -3.0) and ACTION_HIGH == (5.0, 3.0) and JERK_MAX == 10.0
    env = gymnasium.make(dlirl.sim.ENV_ID, dataset=_cruise()).unwrapped
    np.testing.assert_array_equal(env.action_space.low, ACTION_LOW)
    np.testing.assert_array_equal(env.action_space.high, ACTION_HIGH)


def test_an_always_braking_ego_stops_and_never_reverses() -> None:
    # From 20 m/s with ax_prev = 0, braking builds up by jerk_max * dt = 2 m/s² per step:
    # -2, -4, -6 (three clipped requests), then -8 for 11 steps: 17.6 - 11 * 1.6 = 0.
    # Distance: 0.2 * (19.6 + 18.8 + 17.6 + 1.6 * (10 + 9 + ... + 1)) = 0.2 * 144 = 28.8 m.
    res = simulate(ScriptedPolicy(lambda k: (-8.0, 0.0)), _cruise(), progress=False)
    tr = res.rollouts.tracks.sort_values("frame")
    sim = tr[tr["simulated"]]
    assert sim["vx"].min() >= 0.0
    assert (np.diff(tr["x"].to_numpy()) >= 0.0).all()  # never moves backwards
    x_takeover = 20.0 * 0.6  # the ego takes over at frame W - 1 = 3 (t = 0.6 s)
    assert sim["x"].iloc[-1] == pytest.approx(x_takeover + 28.8, abs=1e-9)
    assert sim["vx"].iloc[-1] == 0.0
    np.testing.assert_allclose(tr["ax"].to_numpy()[3:7], [-2.0, -4.0, -6.0, -8.0], atol=1e-9)
    # clipped: the three jerk-limited steps and every request to brake at a standstill
    steps = int(res.per_ego["steps"].iloc[0])
    assert res.per_ego["clipped_actions"].tolist() == [3 + (steps - 14)]
    assert res.totals["clipped_actions"] == 3 + (steps - 14)
    assert res.totals["clipped_share"] == pytest.approx((3 + steps - 14) / steps)


def test_an_action_outside_the_box_is_clipped_and_counted() -> None:
    lim = MotionLimits()
    # the box: -20 m/s² from a previous -8 (within the jerk band) becomes -8; ay 9 -> 3
    out = lim.apply(np.array([[-20.0, 9.0]]), np.array([[-8.0, 2.0]]), np.array([20.0]), 0.2)
    np.testing.assert_allclose(out, [[-8.0, 3.0]])
    # in the simulator every step's -20 request is changed, so every step is counted
    res = simulate(ScriptedPolicy(lambda k: (-20.0, 0.0)), _cruise(), progress=False)
    assert res.per_ego["clipped_actions"].iloc[0] == res.per_ego["steps"].iloc[0]
    assert res.totals["clipped_share"] == 1.0
    assert res.rollouts.tracks["ax"].min() >= ACTION_LOW[0]
    # a policy inside every limit is never counted
    calm = simulate(ScriptedPolicy(lambda k: (0.5, 0.0)), _cruise(), progress=False)
    assert calm.totals["clipped_actions"] == 0 and calm.totals["clipped_share"] == 0.0


def test_a_jerk_beyond_the_limit_is_clipped_to_it() -> None:
    # +4 m/s² from ax_prev = 0 is a jerk of 20 m/s³: the first step gets 2, the second 4
    res = simulate(ScriptedPolicy(lambda k: (4.0, 0.0)), _cruise(seconds=3.0), progress=False)
    tr = res.rollouts.tracks.sort_values("frame")
    np.testing.assert_allclose(tr["ax"].to_numpy()[3:5], [2.0, 4.0], atol=1e-9)
    np.testing.assert_allclose(tr["vx"].to_numpy()[4:6], [20.4, 21.2], atol=1e-9)
    assert res.per_ego["clipped_actions"].tolist() == [1]
    # laterally too: ay = -3 from 0 goes -2 then -3
    lat = simulate(ScriptedPolicy(lambda k: (0.0, -3.0)), _cruise(seconds=3.0), progress=False)
    np.testing.assert_allclose(lat.rollouts.tracks.sort_values("frame")["ay"].to_numpy()[3:5],
                               [-2.0, -3.0], atol=1e-9)


def _hard_brake_log() -> Dataset:
    """20 m/s, then from t = 2 s braking at 6 m/s² to a stop: the log's action jumps from 0
    to -6 m/s² in one step, a jerk of 30 m/s³."""
    t = grid(8.0)
    tb = np.clip(t - 2.0, 0.0, 20.0 / 6.0)
    x = 20.0 * np.minimum(t, 2.0) + 20.0 * tb - 3.0 * tb**2
    return make_dataset([Track(1, t, x, np.full(t.size, LANE_Y[2]))])


class _ClippedReplay(ReplayPolicy):
    clip_exempt = False


def test_the_replay_reference_is_counted_but_not_clipped() -> None:
    ds = _hard_brake_log()
    res = simulate(ReplayPolicy(), ds, progress=False)
    tr = res.rollouts.tracks.sort_values("frame")
    # not clipped: the replay reproduces the resampled log exactly
    np.testing.assert_allclose(tr["x"].to_numpy(), ds.tracks.sort_values("frame")["x"].to_numpy(),
                               atol=1e-9)
    assert res.per_ego["ade_m"].iloc[0] == pytest.approx(0.0, abs=1e-9)
    # but counted. The resampled log brakes 0 -> -3 -> -6 m/s² (15 m/s³ twice: both beyond
    # jerk_max * dt = 2 m/s² a step), then -5.67 -> -1.33 -> 0 at the stop: the -1.33 is
    # exactly the braking that stops the ego from 0.27 m/s, which the speed floor allows.
    np.testing.assert_allclose(tr["ax"].to_numpy()[9:12], [0.0, -3.0, -6.0], atol=1e-9)
    assert res.per_ego["clipped_actions"].tolist() == [2]
    over = 2
    assert res.rollouts.meta.extra["simulator"]["clip_exempt"] is True
    # the same actions from a policy that is not exempt are limited, so the ego drifts off
    clipped = simulate(_ClippedReplay(), ds, progress=False)
    assert clipped.per_ego["clipped_actions"].iloc[0] >= over
    assert clipped.per_ego["ade_m"].iloc[0] > 0.1


def test_the_gymnasium_env_steps_through_the_same_limits() -> None:
    env = gymnasium.make(dlirl.sim.ENV_ID, dataset=_cruise()).unwrapped
    env.reset(seed=0)
    vx0 = float(env._sim.vx[0])
    _, _, _, _, info = env.step(np.array([-20.0, 0.0], np.float32))
    # box, then jerk: -2 m/s² for one step
    assert float(env._sim.vx[0]) == pytest.approx(vx0 - 2.0 * 0.2)
    assert info["clipped_actions"] == 1
    for _ in range(40):
        _, _, term, trunc, info = env.step(np.array([-8.0, 0.0], np.float32))
        assert float(env._sim.vx[0]) >= 0.0
        if term or trunc:
            break
    assert float(env._sim.vx[0]) == 0.0
