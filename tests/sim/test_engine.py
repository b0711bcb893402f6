"""The batched simulator: exact replay, collisions, off-road, lane changes, IDM followers."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from dlirl.data.dataset import Dataset, assign_lanes
from dlirl.errors import ConfigError, DataFormatError, SchemaError
from dlirl.features.resample import resample
from dlirl.features.schema import FeatureSchema
from dlirl.sim import ConstantVelocityPolicy, ReplayPolicy, simulate
from dlirl.sim.batch import BatchSim
from dlirl.sim.log import LogIndex
from dlirl.testing.sim import BOUNDS, LANE_Y, ScriptedPolicy, Track, grid, make_dataset


def test_replay_reproduces_the_resampled_log(wavy_highd: Dataset) -> None:
    res = simulate(ReplayPolicy(), wavy_highd, progress=False)
    log = resample(wavy_highd, 5.0)
    sim = res.rollouts.tracks
    assert len(sim) == len(log)  # every decision frame of every vehicle, nothing more
    both = sim.merge(log, on=["track_id", "t"], suffixes=("_sim", "_log"))
    assert len(both) == len(log)
    for c in ("x", "y", "vx", "vy"):
        assert np.abs(both[f"{c}_sim"] - both[f"{c}_log"]).max() < 1e-6, c
    assert (res.per_ego["ade_m"] < 1e-6).all() and (res.per_ego["fde_m"] < 1e-6).all()
    # the third vehicle's scripted lane change (lane 1 -> 2) is counted once, the others none
    assert res.per_ego.set_index("track_id")["lane_changes"].to_dict() == {1: 0, 2: 0, 3: 1}
    # 61 native-rate-decimated frames: 4 logged to start, 57 simulated steps each
    assert res.per_ego["steps"].tolist() == [57, 57, 57]
    assert res.totals["ego_steps"] == 171


def _braking_leader(ego_len: float = 5.0) -> Dataset:
    """Ego (id 1) at 20 m/s from x = 0; leader (id 2, length 4) from x = 60 at 20 m/s braking
    at 5 m/s² from t = 0 to a stop at x = 100 (t = 4 s), same lane."""
    t = grid(8.0)
    ego = Track(1, t, 20.0 * t, np.full(t.size, LANE_Y[2]), length=ego_len)
    tb = np.minimum(t, 4.0)
    leader = Track(2, t, 60.0 + 20.0 * tb - 2.5 * tb**2, np.full(t.size, LANE_Y[2]), length=4.0)
    return make_dataset([ego, leader])


def test_constant_velocity_ego_hits_braking_leader_when_computed_by_hand(tmp_path) -> None:
    # boxes overlap once 20 t + 2.5 > 100 - 2, i.e. t > 4.775 s: the first frame is t = 4.8 s
    res = simulate(ConstantVelocityPolicy(), _braking_leader(), egos=[("r1", 1)], progress=False)
    row = res.per_ego.iloc[0]
    assert bool(row["collided"]) and row["collision_t"] == pytest.approx(4.8)
    assert row["collision_with"] == 2
    assert res.collisions["t"].min() == pytest.approx(4.8)
    assert set(res.collisions["partner"]) == {2}
    assert res.totals["collision_rate"] == 1.0
    # the ego ran into the vehicle ahead of it: an at-fault collision
    assert bool(row["collision_ahead"]) and res.totals["at_fault_collision_rate"] == 1.0
    # the rollout keeps the TTC ahead: at t = 4.2 s the leader stands (gap 95.5 - 20 t = 11.5 m,
    # closing at 20 m/s) -> 0.575 s
    tr = res.rollouts.tracks.set_index("t")
    assert tr.loc[4.2, "ttc_front"] == pytest.approx(0.575, abs=1e-5)
    # rollouts re-open as a canonical dataset with the same road and the metrics
    out = res.write(tmp_path / "roll")
    ds = Dataset.open(out)
    assert ds.meta.source_format == "rollout" and ds.meta.culture == "testland"
    assert ds.meta.recordings["r1"].frame_rate == 5.0
    assert ds.meta.recordings["r1"].lane_boundaries == BOUNDS
    assert ds.meta.extra["totals"]["collisions"] == 1
    assert ds.meta.extra["per_ego"][0]["collision_with"] == 2
    assert pd.read_parquet(out / "per_ego.parquet")["collided"].tolist() == [True]
    assert len(ds.tracks) == 41 and ds.tracks["x"].iloc[-1] == pytest.approx(160.0)


def test_steering_off_the_left_edge_is_off_road() -> None:
    # from lane 1's centre (5.625 m) with vy = 0, ay = 0.5: after n steps y = 5.625 + 0.01 n(n+1),
    # beyond the left edge (7.5 m) first at n = 14, i.e. t = 0.6 + 14 * 0.2 = 3.4 s
    t = grid(8.0)
    ds = make_dataset([Track(1, t, 20.0 * t, np.full(t.size, LANE_Y[1]))])
    res = simulate(ScriptedPolicy(lambda k: (0.0, 0.5)), ds, progress=False)
    row = res.per_ego.iloc[0]
    assert bool(row["offroad"]) and row["offroad_t"] == pytest.approx(3.4)
    assert res.totals["offroad_rate"] == 1.0
    assert not bool(row["collided"]) and row["lane_changes"] == 0
    tr = res.rollouts.tracks
    assert (tr.loc[tr["t"] >= 3.4 - 1e-9, "lane_id"] == 0).all()
    # the rollout's lane ids agree with the dataset's lane rule
    np.testing.assert_array_equal(tr["lane_id"], assign_lanes(tr["y"].to_numpy(), BOUNDS))


def test_scripted_move_across_one_boundary_counts_one_lane_change() -> None:
    # bang-bang: ay = -a for 10 steps then +a for 10 steps moves y by -a dt² n² = -3.75 m
    a = 3.75 / (0.04 * 100)
    t = grid(8.0)
    ds = make_dataset([Track(1, t, 20.0 * t, np.full(t.size, LANE_Y[1]))])
    pol = ScriptedPolicy(lambda k: (0.0, -a if k < 10 else (a if k < 20 else 0.0)))
    res = simulate(pol, ds, progress=False)
    tr = res.rollouts.tracks
    assert tr["y"].iloc[-1] == pytest.approx(LANE_Y[2], abs=1e-9)
    assert res.per_ego["lane_changes"].tolist() == [1]
    assert tr["lane_id"].iloc[0] == 1 and tr["lane_id"].iloc[-1] == 2
    # a constant-velocity ego that stays in its lane changes lanes zero times
    res0 = simulate(ConstantVelocityPolicy(), ds, progress=False)
    assert res0.per_ego["lane_changes"].tolist() == [0]
    assert res0.totals["lane_change_share"] == 0.0


def test_the_ego_state_is_rebuilt_from_the_simulated_world() -> None:
    # ego closes on the braking leader: the ego's state window holds its previous action as
    # ax_prev, its own speed, and the front TTC of the simulated gap
    pol = ScriptedPolicy(lambda k: (-1.0, 0.0))
    simulate(pol, _braking_leader(), egos=[("r1", 1)], progress=False)
    s = FeatureSchema()
    first, second = pol.seen[0][0], pol.seen[1][0]
    assert first[-1, s.index("ax_prev")] == pytest.approx(0.0)  # logged: constant speed
    assert second[-1, s.index("ax_prev")] == pytest.approx(-1.0)  # the previous action
    assert second[-1, s.index("vx")] == pytest.approx(19.8)
    # window shifts by one frame per step
    np.testing.assert_array_equal(second[:-1], first[1:])
    # at t = 0.8 s: ego x = 12 + 19.8 * 0.2 = 15.96; leader x = 60 + 16 - 1.6 = 74.4, its
    # decision-rate speed the backward difference (74.4 - 71.1) / 0.2 = 16.5 m/s
    gap = (74.4 - 2.0) - (15.96 + 2.5)
    assert second[-1, s.index("ttc_front")] == pytest.approx(gap / (19.8 - 16.5), rel=1e-5)


def test_idm_followers_react_to_a_braking_ego() -> None:
    # follower (id 2) 30 m behind the ego at 20 m/s; the ego brakes at 3 m/s² to a stop
    t = grid(12.0)
    y = np.full(t.size, LANE_Y[2])
    ds = make_dataset([Track(1, t, 50.0 + 20.0 * t, y), Track(2, t, 16.0 + 20.0 * t, y)])

    def brake(k: int) -> tuple[float, float]:
        return (-3.0 if 20.0 - 0.6 * k > 0.3 else 0.0), 0.0

    log = simulate(ScriptedPolicy(brake), ds, egos=[("r1", 1)], agents="log", progress=False)
    assert bool(log.per_ego["collided"].iloc[0]) and log.per_ego["collision_with"].iloc[0] == 2
    idm = simulate(ScriptedPolicy(brake), ds, egos=[("r1", 1)], agents="idm", progress=False)
    row = idm.per_ego.iloc[0]
    assert not bool(row["collided"]) and row["idm_followers"] == 1
    # the follower's reaction shows in the ego's back TTC: absent a crash it stays positive
    tr = idm.rollouts.tracks
    assert (tr.loc[tr["simulated"], "ttc_back"] > 0).all()


def test_idm_follower_brakes_by_the_model() -> None:
    """One IDM step by hand: follower at 20 m/s, 30 m gap, closing at 0: s* = 2 + 30 = 32,
    a = 1 * (1 - (20/v0)^4 - (32/30)^2) with v0 = 20 (its own top speed) = -(32/30)^2."""
    t = grid(6.0)
    y = np.full(t.size, LANE_Y[2])
    ds = make_dataset([Track(1, t, 50.0 + 20.0 * t, y), Track(2, t, 16.0 + 20.0 * t, y)])
    rows = resample(ds, 5.0)
    lg = LogIndex.build(rows, ds.meta, 5.0)
    seg = lg.vehicle_segments(5)
    sim = BatchSim(lg, seg.loc[seg["track_id"] == 1, "seg"].to_numpy(), FeatureSchema(), agents="idm")
    sim.warmup()
    assert sim.followers.seg[0, 0] >= 0 and sim.followers.gap[0, 0] == pytest.approx(30.0)
    sim.step(np.zeros((1, 2)))
    acc = -((32.0 / 30.0) ** 2)
    assert sim.followers.vx[0, 0] == pytest.approx(20.0 + acc * 0.2)
    assert sim.followers.x[0, 0] == pytest.approx(16.0 + 20.0 * 0.6 + (20.0 + acc * 0.2) * 0.2)


def test_stochastic_rollouts_are_seeded_and_separate(wavy_highd: Dataset) -> None:
    import torch

    from dlirl.models.dlirl import DlirlConfig, DlirlModel

    torch.manual_seed(0)
    policy = DlirlModel(FeatureSchema(), DlirlConfig(encoder="small")).policy()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # batches of 6: extra threads only cost on a busy machine
    try:
        a = simulate(policy, wavy_highd, stochastic=True, rollouts=2, seed=3, progress=False)
        b = simulate(policy, wavy_highd, stochastic=True, rollouts=2, seed=3, progress=False)
        c = simulate(policy, wavy_highd, stochastic=True, rollouts=2, seed=4, progress=False)
    finally:
        torch.set_num_threads(threads)
    pd.testing.assert_frame_equal(a.rollouts.tracks, b.rollouts.tracks)
    assert not np.allclose(a.rollouts.tracks["x"], c.rollouts.tracks["x"])
    assert set(a.rollouts.meta.recordings) == {"r1~r0", "r1~r1"}
    assert a.totals["egos"] == 3 and a.totals["ego_runs"] == 6
    t0 = a.rollouts.tracks[a.rollouts.tracks["rollout"] == 0]
    t1 = a.rollouts.tracks[a.rollouts.tracks["rollout"] == 1]
    assert not np.allclose(t0["x"].to_numpy(), t1["x"].to_numpy())


def test_ego_choice_and_vehicle_restriction(wavy_highd: Dataset) -> None:
    two = simulate(ConstantVelocityPolicy(), wavy_highd, egos=2, seed=1, progress=False)
    again = simulate(ConstantVelocityPolicy(), wavy_highd, egos=2, seed=1, progress=False)
    assert len(two.per_ego) == 2
    assert two.per_ego["track_id"].tolist() == again.per_ego["track_id"].tolist()
    only = simulate(ConstantVelocityPolicy(), wavy_highd, vehicles=["r1/3"], progress=False)
    assert only.per_ego["track_id"].tolist() == [3]
    with pytest.raises(ConfigError, match="r1/9"):
        simulate(ConstantVelocityPolicy(), wavy_highd, egos=[("r1", 9)], progress=False)


def test_listed_egos_skipped_to_start_are_skipped_and_counted() -> None:
    t, short = grid(4.0), grid(0.6)
    ds = make_dataset([Track(1, t, 20.0 * t, np.full(t.size, LANE_Y[2])),
                       Track(2, short, 20.0 * short, np.full(short.size, LANE_Y[1]))])
    res = simulate(ConstantVelocityPolicy(), ds, egos=["r1/1", "r1/2"], progress=False)
    assert res.per_ego["track_id"].tolist() == [1] and res.totals["egos_skipped"] == 1
    with pytest.raises(DataFormatError, match="none of the 1 listed egos is a vehicle with"):
        simulate(ConstantVelocityPolicy(), ds, egos=[("r1", 2)], progress=False)


def test_an_ego_leaving_the_observed_road_ends_there() -> None:
    t = grid(8.0)
    ds = make_dataset([Track(1, t, 20.0 * t, np.full(t.size, LANE_Y[2]))], road_length=160.0)
    res = simulate(ScriptedPolicy(lambda k: (2.0, 0.0)), ds, progress=False)
    assert res.per_ego["end_reason"].tolist() == ["road_end"]
    assert res.rollouts.tracks["x"].max() <= 160.0


def test_bad_input() -> None:
    t = grid(0.6)  # 4 frames: one short of the window plus one step
    ds = make_dataset([Track(1, t, 20.0 * t, np.full(t.size, LANE_Y[2]))])
    with pytest.raises(DataFormatError, match="5 consecutive decision frames"):
        simulate(ConstantVelocityPolicy(), ds, progress=False)
    t = grid(4.0, 25.0)
    ds = make_dataset([Track(1, t, 20.0 * t, np.full(t.size, LANE_Y[2]))], frame_rate=25.0)
    with pytest.raises(SchemaError, match="does not divide"):
        simulate(ConstantVelocityPolicy(FeatureSchema(decision_rate_hz=3.0)), ds, progress=False)
    no_lanes = make_dataset([Track(1, t, 20.0 * t, np.zeros(t.size))], frame_rate=25.0, bounds=())
    with pytest.raises(SchemaError, match="no lane boundaries"):
        simulate(ConstantVelocityPolicy(), no_lanes, progress=False)
    # the paper-exact state needs no lanes
    res = simulate(ConstantVelocityPolicy(FeatureSchema.make(lane_state=False)), no_lanes,
                   progress=False)
    assert not res.per_ego["offroad"].any()


def test_pipelined_halves_give_the_same_rollouts(wavy_highd: Dataset) -> None:
    for policy in (ReplayPolicy(), ConstantVelocityPolicy()):
        one = simulate(policy, wavy_highd, pipeline=False, progress=False)
        two = simulate(policy, wavy_highd, pipeline=True, agents="log", progress=False)
        pd.testing.assert_frame_equal(one.rollouts.tracks, two.rollouts.tracks)
        pd.testing.assert_frame_equal(one.per_ego, two.per_ego)
    assert (two.per_ego["ade_m"] > 0).any()  # constant velocity leaves the log


class _RecordingReplay(ReplayPolicy):
    def __init__(self, schema: FeatureSchema | None = None) -> None:
        super().__init__(schema)
        self.seen: list[np.ndarray] = []

    def act(self, obs, *, stochastic=False, rng=None):  # type: ignore[no-untyped-def]
        self.seen.append(obs.states.copy())
        return super().act(obs, stochastic=stochastic, rng=rng)


@pytest.mark.parametrize("schema", ["paper", "driving", "car-following"])
@pytest.mark.parametrize("world_range", [None, 150.0])
def test_replayed_egos_see_exactly_the_training_samples_states(wavy_highd: Dataset,
                                                               world_range: float | None,
                                                               schema: str) -> None:
    from dlirl.features.extract import extract_samples

    pol = _RecordingReplay(FeatureSchema.named(schema))
    simulate(pol, wavy_highd, world_range=world_range, progress=False)
    samples = extract_samples(wavy_highd, pol.schema)
    assert len(samples) == sum(s.shape[0] for s in pol.seen)  # one sample per ego-step
    for ego, track in enumerate((1, 2, 3)):  # egos in candidate order, all equally long
        m = samples.track_id == track
        want = samples.states[m][np.argsort(samples.t[m])]
        got = np.stack([s[ego] for s in pol.seen])
        np.testing.assert_array_equal(got, want)


def _closing_leader() -> Dataset:
    """Ego (id 1) at 20 m/s from x = 0; leader (id 2) in the same lane from x = 170 at 15 m/s:
    centre to centre 170 - 5 t, inside the 150 m sensing range from t = 4 s on."""
    t = grid(12.0)
    y = np.full(t.size, LANE_Y[2])
    return make_dataset([Track(1, t, 20.0 * t, y), Track(2, t, 170.0 + 15.0 * t, y)])


@pytest.mark.parametrize("world_range", [None, 150.0])
def test_a_leader_beyond_the_sensing_range_is_unseen_in_samples_and_rollouts(
        world_range: float | None) -> None:
    from dlirl.features.extract import extract_samples

    ds = _closing_leader()
    pol = _RecordingReplay()
    res = simulate(pol, ds, world_range=world_range, progress=False)
    samples = extract_samples(ds)
    for ego, track in enumerate((1, 2)):
        m = samples.track_id == track
        want = samples.states[m][np.argsort(samples.t[m])]
        np.testing.assert_array_equal(np.stack([s[ego] for s in pol.seen]), want)
    tr = res.rollouts.tracks
    ego = tr[tr["track_id"] == 1].set_index("t")
    # t = 2 s: 160 m centre to centre, not sensed; t = 6 s: 140 m, bumper gap 136 m, the ego
    # 5 m/s faster: TTC 27.2 s, headway 136 / 20 = 6.8 s
    assert np.isnan(ego.loc[2.0, "gap_front"]) and np.isnan(ego.loc[2.0, "thw"])
    assert ego.loc[2.0, "ttc_front"] == -1
    assert ego.loc[6.0, "gap_front"] == pytest.approx(136.0, abs=1e-4)
    assert ego.loc[6.0, "dv_front"] == pytest.approx(5.0, abs=1e-4)
    assert ego.loc[6.0, "thw"] == pytest.approx(6.8, abs=1e-5)
    assert ego.loc[6.0, "ttc_front"] == pytest.approx(27.2, abs=1e-4)
    # the paper's TTC: 140 m / 5 m/s along x plus the capped lateral term (no relative vy)
    assert ego.loc[6.0, "ttc_paper"] == pytest.approx(28.0 + 100.0, abs=1e-4)
    assert np.isnan(ego.loc[2.0, "ttc_paper"])
    # the leader has nobody ahead: no gap, no headway, ever
    assert tr.loc[tr["track_id"] == 2, "gap_front"].isna().all()


def test_timing_is_kept_apart_from_the_totals(wavy_highd: Dataset) -> None:
    one = simulate(ReplayPolicy(), wavy_highd, progress=False)
    two = simulate(ReplayPolicy(), wavy_highd, progress=False)
    assert one.totals == two.totals  # no wall time in them
    assert not {"wall_s", "ego_steps_per_s", "km_per_s"} & set(one.totals)
    assert one.timing["wall_s"] > 0 and one.timing["ego_steps_per_s"] > 0


def test_the_package_and_the_old_engine_path_export_the_same_names() -> None:
    """The engine lives in parts (docs/architecture.md); what users import stays where it was."""
    import dlirl.sim
    from dlirl.sim import engine

    assert set(dlirl.sim.__all__) == {
        "ACTION_HIGH", "ACTION_LOW", "DEFAULT_WORLD_RANGE", "ENV_ID", "JERK_MAX",
        "REFERENCE_NAMES", "BatchSim", "ConstantVelocityPolicy", "IDMParams", "LogAware",
        "MotionLimits", "ReplayPolicy", "SimResult", "check_schema", "reference_policy",
        "simulate"}
    shared = set(dlirl.sim.__all__) & set(engine.__all__)
    assert shared == {"ACTION_HIGH", "ACTION_LOW", "DEFAULT_WORLD_RANGE", "JERK_MAX", "BatchSim",
                      "MotionLimits", "SimResult", "check_schema", "simulate"}
    assert all(getattr(engine, n) is getattr(dlirl.sim, n) for n in shared)
    assert {"CLIP_TOL", "TTC_COLUMNS", "FOLLOWING_COLUMNS", "clip_exempt"} <= set(engine.__all__)
