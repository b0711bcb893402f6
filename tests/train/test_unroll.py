"""The multi-step loss through the ego dynamics (dlirl.train.unroll): its state function
against the features, its dynamics against the log and the motion limits, its seeding and
gradients, and a model trained with it that returns to its drivers' gap where plain cloning
does not."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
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
from dlirl.models.idm import IDMParams
from dlirl.models.localized import LocalizedModel
from dlirl.sim import simulate
from dlirl.torchdevice import single_thread
from dlirl.train.localized import train_localized
from dlirl.train.recovery import RecoveryOptions
from dlirl.train.unroll import (
    UNROLL_EVERY,
    Episodes,
    UnrolledLoss,
    check_unroll_device,
    frame_state,
    unroll_hooks,
)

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
        "r1": RecordingMeta(frame_rate=rate, lane_boundaries=BOUNDS, road_length=20000.0,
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


#: The pairs' labeller for perturbed histories: their drivers' gap S0 + T_GAP · v.
PAIRS_LABELLER = RecoveryOptions(idm=IDMParams(v0=30.0, T=1.2, s0=2.0, a_max=1.5, b=2.0))


def test_schemas_without_a_front_gap_and_a_missing_dataset_are_refused() -> None:
    ds = traffic()
    keys = np.array(["r1/1"])
    with pytest.raises(ConfigError, match=r"front gap.*'paper'"):
        UnrolledLoss(ds, keys, FeatureSchema.named("paper"))
    with pytest.raises(ConfigError, match="dataset"):
        UnrolledLoss(None, keys, CF)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="no training vehicle has 104 consecutive"):
        UnrolledLoss(ds, keys, CF, horizon=100)
    samples = extract_samples(ds, CF)
    with pytest.raises(ConfigError, match="unknown method 'unrol'"):
        train_localized(samples, samples, epochs=1, recovery="unrol", dataset=ds,
                        progress=False)
    # the combination needs what both of its parts need
    with pytest.raises(ConfigError, match="'perturb\\+unroll' drives the training vehicles"):
        train_localized(samples, samples, epochs=1, recovery="perturb+unroll", progress=False)
    with pytest.raises(ConfigError, match="'perturb\\+unroll' trains on the CPU only"):
        check_unroll_device("perturb+unroll", torch.device("cuda"))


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
    with torch.no_grad(), single_thread():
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
    m = DlirlModel(CF)
    states = torch.randn(16, CF.window, len(CF.columns))
    # the archetype drives with its longitudinal axis alone: the same ax as expected_action
    assert torch.equal(m.expected_ax(states), m.expected_action(states)[:, 0])
    for model, act in ((m, m.expected_ax), (n := LocalizedModel(CF), lambda s: n(s)[:, 0])):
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
        if isinstance(model, DlirlModel):  # and autograd did no work in the lateral one
            assert all(p.grad is None for p in model.lat.parameters())


def test_every_kth_minibatch_unrolls_at_k_times_the_weight() -> None:
    """every=3: minibatches 0, 3, 6 of an epoch draw the episodes that minibatches 0, 1, 2
    draw with every=1, at 3 times the loss (parts reported times 3); the others add 0, call no
    model and report nothing; each epoch restarts the count and the draws."""
    ds = traffic()
    s = extract_samples(ds, CF)
    torch.manual_seed(0)
    model = LocalizedModel(CF)
    calls = []

    def act(x: torch.Tensor) -> torch.Tensor:
        calls.append(len(x))
        return model(x)[:, 0]

    hooks = {k: unroll_hooks("unroll", ds, s, act, horizon=5, weight=0.5, seed=0, every=k)
             for k in (1, 3)}
    with torch.no_grad(), single_thread():
        ref = {}
        for epoch in (0, 1):
            extra, start = hooks[1]
            assert start is not None and extra is not None
            start(epoch)
            ref[epoch] = [extra() for _ in range(3)]
        extra, start = hooks[3]
        assert start is not None and extra is not None
        start(0)
        calls.clear()
        got = [extra() for _ in range(7)]
        assert calls == [32] * 15  # 3 unrolls of 5 steps, 32 episodes each
        for b, (loss, parts) in enumerate(got):
            if b % 3:
                assert loss.item() == 0.0 and parts == {}
                continue
            want, want_parts = ref[0][b // 3]
            assert loss.item() == pytest.approx(3 * want.item(), rel=1e-6)
            assert parts == pytest.approx({k: 3 * v for k, v in want_parts.items()}, rel=1e-9)
            assert loss.item() > 0
        start(1)  # a new epoch: its first minibatch unrolls, with that epoch's draws
        assert extra()[0].item() == pytest.approx(3 * ref[1][0][0].item(), rel=1e-6)
        start(0)  # a resumed epoch repeats itself
        assert extra()[0].item() == got[0][0].item()
    for bad in (0, -2, 2.5, True):
        with pytest.raises(ConfigError, match="unroll every must be a positive integer"):
            unroll_hooks("unroll", ds, s, act, horizon=5, weight=1.0, seed=0, every=bad)


#: The pairs of ``pairs``: the leader's speed at t = 0 (m/s) and its constant acceleration (m/s²).
PAIRS = ((14.0, -0.2), (11.0, -0.1), (16.0, 0.0), (13.0, 0.1), (18.0, 0.2))
S0, T_GAP = 2.0, 1.2  # the followers' gap: S0 + T_GAP · v, bumper to bumper
T_END = 30.0


def pairs(shift: float = 0.0) -> Dataset:
    """Five leader (odd id) / follower (even id) pairs on their own stretches of road, 30 s at
    5 Hz. Each leader drives at a constant acceleration; its follower has the same
    acceleration and keeps exactly the gap its driver wants, S0 + T_GAP · v (so it is T_GAP · a
    slower). A perfect demonstration: nothing in it shows how to get back to that gap. With
    ``shift`` the follower is that much farther back (same speeds)."""
    t = np.arange(round(T_END / DT) + 1) * DT
    tracks = []
    for k, (v0, a) in enumerate(PAIRS):
        lane, x0 = 1 + k % 3, 2000.0 * k
        y = np.full(t.size, LANE_Y[lane])
        x_lead = x0 + v0 * t + 0.5 * a * t**2
        v_follow = v0 - T_GAP * a + a * t
        bumpers = (length(2 * k + 1) + length(2 * k + 2)) / 2
        tracks += [(2 * k + 1, t, x_lead, y),
                   (2 * k + 2, t, x_lead - bumpers - (S0 + T_GAP * v_follow) - shift, y)]
    return dataset(tracks)


def final_gap_error(model: LocalizedModel, shift: float) -> np.ndarray:
    """Per follower, driven in closed loop from ``shift`` m behind its place: how far it still
    is behind its place (m), i.e. its gap minus its driver's logged gap, over the last 5 s."""
    from dlirl.models.policy import LongitudinalOnly

    with single_thread():
        res = simulate(LongitudinalOnly(model.policy()), pairs(shift),
                       vehicles=[f"r1/{2 * k + 2}" for k in range(len(PAIRS))], progress=False)
    tr = res.rollouts.tracks
    tr = tr[tr["t"] >= T_END - 5.0]
    logged = pairs().tracks.merge(tr[["track_id", "frame"]], on=["track_id", "frame"])
    k = tr["track_id"].to_numpy() // 2 - 1
    assert np.array_equal(logged["track_id"].to_numpy(), tr["track_id"].to_numpy())
    behind = logged["x"].to_numpy() - tr["x"].to_numpy()
    return np.bincount(k, behind) / np.bincount(k)


@pytest.fixture(scope="module")
def follower_models() -> dict[str, LocalizedModel]:
    ds = pairs()
    s = extract_samples(ds, CF)
    train = s.select(s.track_id % 2 == 0)  # the followers
    common: dict[str, Any] = {"epochs": 30, "seed": 0, "progress": False, "patience": 100}
    with single_thread():  # tiny networks: threads cost more than they give
        return {"clone": train_localized(train, train, **common),
                "unroll": train_localized(train, train, recovery="unroll", dataset=ds,
                                          **common),
                "perturb+unroll": train_localized(train, train, recovery="perturb+unroll",
                                                  dataset=ds, recovery_options=PAIRS_LABELLER,
                                                  **common),
                "every 4": train_localized(train, train, recovery="perturb+unroll", dataset=ds,
                                           recovery_options=PAIRS_LABELLER, unroll_every=4,
                                           **common)}


def test_unrolled_training_returns_to_the_logged_gap_where_cloning_does_not(
        follower_models: dict[str, LocalizedModel]) -> None:
    for shift in (4.0, -4.0):  # behind and ahead of its place
        clone = np.abs(final_gap_error(follower_models["clone"], shift))
        unroll = np.abs(final_gap_error(follower_models["unroll"], shift))
        # cloning learnt to repeat the logged acceleration: most followers end farther off
        # than they started
        assert np.median(clone) > abs(shift), clone
        # trained through its own dynamics, every follower closes most of the 4 m
        assert unroll.max() < 0.25 * abs(shift), unroll
    history = follower_models["unroll"].meta["history"]
    assert "unroll_position" in history[0] and "unroll_speed" in history[0]
    assert follower_models["unroll"].meta["unroll"] == {"horizon": 15, "weight": 1.0, "every": UNROLL_EVERY}


def test_perturbed_histories_with_the_unrolled_loss_return_to_the_logged_gap(
        follower_models: dict[str, LocalizedModel]) -> None:
    both = follower_models["perturb+unroll"]
    for shift in (4.0, -4.0):
        err = np.abs(final_gap_error(both, shift))
        assert err.max() < 0.25 * abs(shift), err
    # both parts ran: the perturbed copies (half the samples, the default share) joined the
    # minibatches and every batch added the unrolled loss
    meta = both.meta
    n = int((extract_samples(pairs(), CF).track_id % 2 == 0).sum())
    assert meta["recovery"]["method"] == "perturb+unroll"
    assert 0.4 * n < meta["recovery"]["augmented_samples"] <= 0.55 * n
    assert meta["recovery"]["options"] == {"share": 0.5, "speed_std": 2.0, "gap_std": 3.0,
                                           "ramp_s": 2.0}
    assert meta["recovery"]["idm"]["calibration"] == "given"
    assert meta["unroll"] == {"horizon": 15, "weight": 1.0, "every": UNROLL_EVERY}
    assert "unroll_position" in meta["history"][0]


def test_the_unrolled_loss_on_every_fourth_minibatch_still_returns_to_the_logged_gap(
        follower_models: dict[str, LocalizedModel]) -> None:
    model = follower_models["every 4"]
    for shift in (4.0, -4.0):
        err = np.abs(final_gap_error(model, shift))
        assert err.max() < 0.25 * abs(shift), err
    assert model.meta["unroll"] == {"horizon": 15, "weight": 1.0, "every": 4}
    # the parts are reported times 4 on a quarter of the minibatches: the epoch means are
    # those of the unrolled minibatches, of the size every minibatch gives with every=1
    ratio = (model.meta["history"][0]["unroll_speed"]
             / follower_models["perturb+unroll"].meta["history"][0]["unroll_speed"])
    assert 0.5 < ratio < 2.0, ratio


def test_the_combination_with_a_zero_unroll_weight_is_perturb() -> None:
    """With weight 0 the unrolled loss adds nothing: the same parameters as ``perturb``, so the
    combination trains on exactly perturb's minibatches; with weight 1 it does not."""
    ds = pairs()
    s = extract_samples(ds, CF)
    common: dict[str, Any] = {"epochs": 2, "seed": 1, "progress": False, "dataset": ds,
                              "recovery_options": PAIRS_LABELLER}
    with single_thread():
        perturb = train_localized(s, s, recovery="perturb", **common)
        zero = train_localized(s, s, recovery="perturb+unroll", unroll_weight=0.0, **common)
        one = train_localized(s, s, recovery="perturb+unroll", **common)
    for (k, p), q in zip(perturb.state_dict().items(), zero.state_dict().values(), strict=True):
        assert p.equal(q), k
    assert not perturb.state_dict()["head.weight"].equal(one.state_dict()["head.weight"])


def test_the_train_cli_takes_recovery_unroll_on_a_canonical_dataset_only(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from dlirl.cli import main
    from dlirl.features.commands import write_features

    data = pairs().write(tmp_path / "pairs")
    out = tmp_path / "model"
    assert main(["train", "localized", str(data), "--fraction", "1", "--schema",
                 "car-following", "--recovery", "unroll", "--epochs", "1", "-o", str(out),
                 "--json"]) == 0
    meta = json.loads((out / "model.json").read_text())
    assert meta["unroll"] == {"horizon": 15, "weight": 1.0, "every": UNROLL_EVERY}
    assert "unroll_speed" in meta["history"][0]
    write_features(data, tmp_path / "feats", schema_name="car-following", progress=False)
    capsys.readouterr()
    assert main(["train", "localized", str(tmp_path / "feats"), "--fraction", "1", "--schema",
                 "car-following", "--recovery", "unroll", "-o", str(tmp_path / "m2")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "pass the canonical dataset (a features folder" in err
    assert main(["train", "localized", str(data), "--fraction", "1", "--recovery", "unroll",
                 "-o", str(tmp_path / "m3")]) == 2
    assert "front gap" in capsys.readouterr().err
