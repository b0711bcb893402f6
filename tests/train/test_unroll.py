"""The multi-step loss through the ego dynamics (dlirl.train.unroll): its state function
against the features, its dynamics against the log and the motion limits, its seeding and
gradients, and a model trained with it that returns to its drivers' gap where plain cloning
does not."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pandas as pd
import pytest
import torch

from dlirl.data.builtin import load_builtin
from dlirl.data.dataset import Dataset, DatasetMeta, RecordingMeta, assign_lanes, sort_tracks
from dlirl.errors import ConfigError
from dlirl.features.extract import extract_samples
from dlirl.features.resample import resample
from dlirl.features.samples import Samples
from dlirl.features.schema import FeatureSchema
from dlirl.models.dlirl import DlirlModel
from dlirl.models.localized import LocalizedModel
from dlirl.sim import simulate
from dlirl.train.localized import train_localized
from dlirl.train.unroll import Episodes, UnrolledLoss, frame_state

CF = FeatureSchema.named("car-following")
DRIVING = FeatureSchema.named("driving")
BOUNDS = (7.5, 3.75, 0.0, -3.75)  # three lanes of 3.75 m
LANE_Y = {1: 5.625, 2: 1.875, 3: -1.875}
DT = 0.2


def length(track_id: int | np.ndarray) -> float | np.ndarray:
    """Vehicle length (m) of a track: 4, 4.5 or 5 m."""
    return 4.0 + 0.5 * (np.asarray(track_id) % 3)


def dataset(tracks: Sequence[tuple[int, np.ndarray, np.ndarray, np.ndarray]],
            rate: float = 5.0) -> Dataset:
    """A one-recording dataset of (track_id, t, x, y) tracks; speeds by differences."""
    parts = []
    for tid, t, x, y in tracks:
        vx, vy = np.gradient(x, 1 / rate), np.gradient(y, 1 / rate)
        parts.append(pd.DataFrame({
            "recording_id": "r1", "track_id": tid, "frame": np.rint(t * rate).astype(np.int64),
            "t": t, "x": x, "y": y, "vx": vx, "vy": vy, "ax": np.gradient(vx, 1 / rate),
            "ay": np.gradient(vy, 1 / rate), "length": length(tid), "width": 1.8,
            "lane_id": assign_lanes(y, BOUNDS), "vehicle_class": "car"}))
    meta = DatasetMeta(source_format="test", culture="testland", recordings={
        "r1": RecordingMeta(frame_rate=rate, lane_boundaries=BOUNDS, road_length=5000.0,
                            speed_limit=None, x_start=-500.0)})
    ds = Dataset(tracks=sort_tracks(pd.concat(parts, ignore_index=True)), meta=meta)
    ds.validate()
    return ds


def traffic() -> Dataset:
    """Ten vehicles on three lanes for 20 s at 25 Hz: speed changes, one lane change, a
    leader that closes in from beyond the sensing range, vehicles alongside, behind and on
    both diagonals of the others."""
    rng = np.random.default_rng(3)
    t = np.arange(501) / 25.0
    tracks = []
    for tid, (x0, v0, a0, lane) in enumerate(
            [(0, 20, 0.3, 2), (30, 18, -0.2, 2), (200, 12, 0.0, 2), (5, 22, 0.1, 1),
             (-20, 25, -0.4, 1), (40, 21, 0.2, 3), (10, 19, 0.0, 3), (-40, 24, 0.1, 2),
             (70, 17, 0.5, 1), (-10, 20, -0.3, 3)], start=1):
        x = x0 + v0 * t + 0.5 * a0 * t**2 + 0.8 * np.sin(0.6 * t + tid)
        y = LANE_Y[lane] + 0.2 * np.sin(0.4 * t + tid) + rng.normal(0, 0.01, t.size)
        if tid == 2:
            y = y - 3.75 / (1 + np.exp(-(t - 9.0)))  # lane 2 -> lane 3
        tracks.append((tid, t, x, y))
    return dataset(tracks, rate=25.0)


def logged_states(ep: Episodes) -> np.ndarray:
    """frame_state over every episode's window on the logged trajectory: [E, W, F] float32."""
    rows = ep.starts[:, None] + torch.arange(ep.schema.window)
    return frame_state(ep, rows, ep.x[rows], ep.vx[rows], ep.ax_prev[rows]).float().numpy()


def matching_samples(ds: Dataset, ep: Episodes, samples: Samples) -> np.ndarray:
    """The index of the sample whose decision step is each episode's last window frame."""
    rs = resample(ds, ep.schema.decision_rate_hz)
    last = (ep.starts + ep.schema.window - 1).numpy()
    want = pd.MultiIndex.from_arrays([ep.keys[last], rs["frame"].to_numpy()[last]])
    pos = pd.MultiIndex.from_arrays([samples.vehicle_keys(), samples.frame]).get_indexer(want)
    assert (pos >= 0).all()
    return pos


@pytest.mark.parametrize("schema", [CF, DRIVING], ids=["car-following", "driving"])
def test_the_state_function_on_the_log_equals_the_training_samples(schema: FeatureSchema
                                                                   ) -> None:
    ds = traffic()
    samples = extract_samples(ds, schema)
    ep = Episodes.build(ds, np.unique(samples.vehicle_keys()), schema, horizon=1)
    # horizon 1: one episode per sample (a window and the frame its action leads to)
    assert ep.starts.numel() == len(samples)
    want = samples.states[matching_samples(ds, ep, samples)]
    np.testing.assert_allclose(logged_states(ep), want, rtol=1e-6, atol=1e-6)
    # the scene has what the columns are about: leaders, absent ones, closing and not
    front = want[..., schema.index("front_valid")]
    assert 0 < front.mean() < 1
    assert (want[..., schema.index("rel_speed_front")] > 0.5).any()
    if schema is DRIVING:
        for d in ("back", "left_front", "right_back"):
            assert want[..., schema.index(f"{d}_valid")].any()
        assert (want[..., schema.index("ttc_left_alongside")] >= 0).any()


def test_the_state_function_on_the_i80_log_equals_the_training_samples() -> None:
    ds = load_builtin("ngsim-i80-lane1")
    samples = extract_samples(ds, CF)
    ep = Episodes.build(ds, np.unique(samples.vehicle_keys()), CF, horizon=1)
    assert ep.starts.numel() == len(samples)
    np.testing.assert_allclose(logged_states(ep), samples.states[matching_samples(ds, ep, samples)],
                               rtol=1e-6, atol=1e-6)


def test_schemas_without_a_front_gap_and_a_missing_dataset_are_refused() -> None:
    ds = traffic()
    keys = np.array(["r1/1"])
    with pytest.raises(ConfigError, match=r"front gap.*'paper'"):
        UnrolledLoss(ds, keys, FeatureSchema.named("paper"))
    with pytest.raises(ConfigError, match="dataset"):
        UnrolledLoss(None, keys, CF)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="no training vehicle has 104 consecutive"):
        UnrolledLoss(ds, keys, CF, horizon=100)
    with pytest.raises(ConfigError, match="recovery must be one of"):
        train_localized(*[extract_samples(ds, CF)] * 2, epochs=1, recovery="unrol", dataset=ds,
                        progress=False)


def logged_actions(ep: Episodes, first: torch.Tensor
                   ) -> tuple[Callable[[torch.Tensor], torch.Tensor], list[torch.Tensor]]:
    """An action function that returns, at its h-th call, the log's action of step h, and the
    states it is called with."""
    calls: list[torch.Tensor] = []

    def act(states: torch.Tensor) -> torch.Tensor:
        h = len(calls)
        calls.append(states)
        # the log's a_t = (v_{t+1} - v_t) / dt is the ax_prev of the next frame
        return ep.ax_prev[first + ep.schema.window + h].float()

    return act, calls


def test_unrolling_the_logged_actions_reproduces_the_log_and_its_states() -> None:
    ds = traffic()
    keys = np.array([f"r1/{k}" for k in range(1, 11)])
    loss = UnrolledLoss(ds, keys, CF, horizon=20, batch=16, seed=0)
    ep = loss.episodes
    first = ep.starts[::7]
    act, calls = logged_actions(ep, first)
    zero = torch.zeros(first.numel(), dtype=torch.float64)
    x, v, _ = loss.unroll(act, first, zero, zero)
    rows = first[:, None] + CF.window + torch.arange(20)
    np.testing.assert_allclose(x.detach().numpy(), ep.x[rows].numpy(), atol=1e-9)
    np.testing.assert_allclose(v.detach().numpy(), ep.vx[rows].numpy(), atol=1e-9)
    # the model saw, at every step, the features' state of that frame
    samples = extract_samples(ds, CF)
    idx = pd.MultiIndex.from_arrays([samples.vehicle_keys(), samples.frame])
    frames = resample(ds, 5.0)["frame"].to_numpy()
    for h in (0, 5, 19):
        r = (first + CF.window - 1 + h).numpy()
        want = samples.states[idx.get_indexer(pd.MultiIndex.from_arrays([ep.keys[r], frames[r]]))]
        np.testing.assert_allclose(calls[h].numpy(), want, rtol=1e-6, atol=1e-5)


def test_an_always_braking_action_function_stops_within_the_limits_and_never_reverses() -> None:
    ds = traffic()
    loss = UnrolledLoss(ds, np.array(["r1/1", "r1/5"]), CF, horizon=60, batch=8, seed=1)
    first, dx, dv = loss.draw()
    xt, vt, at = loss.unroll(lambda s: torch.full((s.shape[0],), -30.0), first, dx, dv)
    x, v, a = xt.detach().numpy(), vt.detach().numpy(), at.detach().numpy()
    assert v.min() >= 0.0
    assert (v[:, -1] < 1e-12).all()  # 20-25 m/s stop within 12 s at <= 8 m/s²
    assert a.min() >= -8.0 - 1e-12
    assert (np.diff(a, axis=1) >= -2.0 - 1e-9).all()  # 10 m/s³ · 0.2 s per step
    assert (np.diff(x, axis=1) >= 0).all()  # standing still, never backwards


def test_the_draws_are_seeded_and_restart_with_each_epoch() -> None:
    ds = traffic()
    keys = np.array([f"r1/{k}" for k in range(1, 11)])
    torch.manual_seed(0)
    model = LocalizedModel(CF)

    def act(s: torch.Tensor) -> torch.Tensor:
        return model(s)[:, 0]

    a, b, c = (UnrolledLoss(ds, keys, CF, horizon=5, seed=s) for s in (0, 0, 1))
    la = [a(act)[0].item() for _ in range(3)]
    assert la == [b(act)[0].item() for _ in range(3)]
    assert la[0] != c(act)[0].item()
    assert la[0] != la[1]  # each call draws new episodes
    a.start_epoch(0)
    assert a(act)[0].item() == la[0]
    a.start_epoch(1)
    assert a(act)[0].item() != la[0]


def test_gradients_reach_every_parameter_of_both_models() -> None:
    ds = traffic()
    keys = np.array([f"r1/{k}" for k in range(1, 11)])
    loss = UnrolledLoss(ds, keys, CF, horizon=8, seed=0)
    torch.manual_seed(0)
    for model, act in ((m := DlirlModel(CF), lambda s: m.expected_action(s)[:, 0]),
                       (n := LocalizedModel(CF), lambda s: n(s)[:, 0])):
        value, parts = loss(act)
        assert set(parts) == {"unroll_position", "unroll_speed"}
        assert value.item() == pytest.approx(parts["unroll_position"] + parts["unroll_speed"],
                                             rel=1e-5)
        value.backward()
        axis_nets = [model.lon] if isinstance(model, DlirlModel) else [model]
        for net in axis_nets:
            for name, p in net.named_parameters():
                if name == "w" or name.startswith("phi_head"):  # not in π (w fixed here)
                    continue
                assert p.grad is not None and p.grad.abs().sum() > 0, name


def pairs(shift: float = 0.0) -> Dataset:
    """Five leader (odd id) / follower (even id) pairs on separate lanes and places, 60 s at
    5 Hz: the leader at a constant 10-22 m/s, the follower at the same speed at the gap its
    driver keeps, bumper to bumper 2 m + 1.2 s · v; with ``shift`` the follower is that much
    farther back."""
    t = np.arange(301) * DT
    tracks = []
    for k, v in enumerate((10.0, 13.0, 16.0, 19.0, 22.0)):
        lane, x0 = 1 + k % 3, 1500.0 * k
        gap = 2.0 + 1.2 * v
        y = np.full(t.size, LANE_Y[lane])
        x_lead = x0 + v * t
        bumpers = (length(2 * k + 1) + length(2 * k + 2)) / 2
        tracks += [(2 * k + 1, t, x_lead, y), (2 * k + 2, t, x_lead - bumpers - gap - shift, y)]
    return dataset(tracks)


def final_gap_error(model: LocalizedModel, shift: float) -> np.ndarray:
    """Per follower, driven from ``shift`` m behind its place: the gap minus the gap its
    driver keeps, averaged over the last 10 s of the drive (m)."""
    from dlirl.experiments.evaluate import LongitudinalOnly

    res = simulate(LongitudinalOnly(model.policy()), pairs(shift), vehicles=[
        f"r1/{k}" for k in (2, 4, 6, 8, 10)], progress=False)
    tr = res.rollouts.tracks
    tr = tr[tr["t"] >= 50.0]
    tid = tr["track_id"].to_numpy()
    k = tid // 2 - 1  # pair k
    v = np.array([10.0, 13.0, 16.0, 19.0, 22.0])[k]
    bumpers = (length(tid - 1) + length(tid)) / 2
    gap = 1500.0 * k + v * tr["t"].to_numpy() - tr["x"].to_numpy() - bumpers
    return np.bincount(k, gap - (2.0 + 1.2 * v)) / np.bincount(k)


@pytest.fixture(scope="module")
def follower_models() -> dict[str, LocalizedModel]:
    ds = pairs()
    s = extract_samples(ds, CF)
    train = s.select(s.track_id % 2 == 0)  # the followers
    common: dict[str, Any] = {"epochs": 40, "seed": 0, "progress": False, "patience": 100}
    return {"clone": train_localized(train, train, **common),
            "unroll": train_localized(train, train, recovery="unroll", dataset=ds, **common)}


def test_unrolled_training_returns_to_the_drivers_gap_where_cloning_does_not(
        follower_models: dict[str, LocalizedModel]) -> None:
    shift = 4.0
    clone = final_gap_error(follower_models["clone"], shift)
    unroll = final_gap_error(follower_models["unroll"], shift)
    # cloning learnt "do nothing": it keeps whatever gap it starts at
    assert np.abs(clone).min() > 0.6 * shift
    # trained through its own dynamics it closes most of the 4 m
    assert np.abs(unroll).max() < 0.3 * shift
    history = follower_models["unroll"].meta["history"]
    assert "unroll_position" in history[0] and "unroll_speed" in history[0]
    assert follower_models["unroll"].meta["unroll"] == {"horizon": 15, "weight": 1.0}
