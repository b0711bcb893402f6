"""Recovery training (dlirl.train.recovery): the labeller, perturbed histories in state space,
DAgger in the log-replay simulator, and a model that returns to its log after a perturbed start
where plain cloning does not."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parents[1] / "sim"))
from simkit import Track, grid, make_dataset

from dlirl.cli import main
from dlirl.data.dataset import Dataset
from dlirl.errors import ConfigError
from dlirl.features.extract import extract_samples
from dlirl.features.resample import resample
from dlirl.features.samples import Samples
from dlirl.features.schema import FeatureSchema
from dlirl.features.state import World, compute_state
from dlirl.models.idm import IDMParams
from dlirl.models.policy import Observation
from dlirl.sim.engine import BatchSim
from dlirl.sim.log import LogIndex
from dlirl.train import train_archetype, train_localized
from dlirl.train.recovery import (
    RecoveryOptions,
    check_recovery,
    dagger_samples,
    perturbed_samples,
    ramp_profile,
    recovery_targets,
    shift_states,
)

CF = FeatureSchema.named("car-following")
DRIVING = FeatureSchema.named("driving")
#: The labeller's IDM of the hand-built cases (a zero-action log cannot calibrate one).
IDM = IDMParams(v0=30.0, T=1.5, s0=2.0, a_max=1.5, b=2.0)
#: (speed m/s, bumper gap m) of the hand-built platoons.
PLATOONS = ((10.0, 14.0), (15.0, 22.0), (20.0, 30.0))


def platoon_dataset(seconds: float = 30.0) -> Dataset:
    """Platoons on one lane, 2 km apart: a leader at constant speed and two followers at a
    constant gap behind it, so every logged action is 0. Track 10p+1 leads platoon p."""
    t = grid(seconds)
    tracks = []
    for p, (v, gap) in enumerate(PLATOONS):
        for i in range(3):
            tracks.append(Track(track_id=10 * p + i + 1, t=t,
                                x=200.0 + 2000.0 * p - i * (gap + 4.0) + v * t,
                                y=np.full(t.size, 1.875)))
    return make_dataset(tracks, bounds=(3.75, 0.0), road_length=10000.0)


@pytest.fixture(autouse=True)
def one_thread():  # type: ignore[no-untyped-def]
    """Tiny models: one torch thread (on a busy 2-core machine two threads' barriers made the
    closed-loop test's training 5x slower)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def platoons() -> tuple[Dataset, Samples]:
    ds = platoon_dataset()
    return ds, extract_samples(ds, CF)


def idm_by_hand(v: float, gap: float, closing: float) -> float:
    """IDM of ``IDM`` written out: 1.5 (1 - (v/30)^4 - (s*/gap)^2), s* = 2 + 1.5 v + v dv/(2√3)."""
    s_star = 2.0 + 1.5 * v + v * closing / (2.0 * np.sqrt(1.5 * 2.0))
    return 1.5 * (1.0 - (v / 30.0) ** 4 - (s_star / gap) ** 2)


def test_the_labeller_adds_idms_change_to_the_logged_action() -> None:
    # logged: 20 m/s, 30 m behind a leader at 20 m/s, action +0.3; the ego is 5 m/s slower
    # (closing at -5 m/s): IDM(15, 30, -5) = 1.393, IDM(20, 30, 0) = -0.503, so +1.896
    a = recovery_targets(np.array([15.0]), np.array([30.0]), np.array([-5.0]), np.array([20.0]),
                         np.array([30.0]), np.array([0.0]), np.array([0.3]), IDM, 0.2)
    assert a[0] == pytest.approx(0.3 + idm_by_hand(15, 30, -5) - idm_by_hand(20, 30, 0), abs=1e-9)
    assert a[0] == pytest.approx(2.196, abs=1e-3)
    # 5 m/s faster and 10 m closer: a negative correction; the logged state: the logged action
    faster = recovery_targets(np.array([25.0, 20.0]), np.array([20.0, 30.0]),
                              np.array([5.0, 0.0]), np.full(2, 20.0), np.full(2, 30.0),
                              np.zeros(2), np.full(2, 0.3), IDM, 0.2)
    assert faster[0] < -2.0
    assert faster[1] == pytest.approx(0.3, abs=1e-12)
    # without a leader in either state only the free-road term changes
    free = recovery_targets(np.array([15.0]), np.array([np.nan]), np.array([np.nan]),
                            np.array([20.0]), np.array([np.nan]), np.array([np.nan]),
                            np.array([0.0]), IDM, 0.2)
    assert free[0] == pytest.approx(1.5 * ((20 / 30) ** 4 - (15 / 30) ** 4), abs=1e-9)
    # held within the action box (-8 m/s²) and never braking below zero speed within dt
    hard = recovery_targets(np.array([20.0, 0.5]), np.array([2.0, 0.5]), np.array([10.0, 0.5]),
                            np.full(2, 20.0), np.full(2, 30.0), np.zeros(2), np.zeros(2), IDM,
                            0.2)
    assert hard[0] == -8.0
    assert hard[1] == pytest.approx(-0.5 / 0.2)


def _world(ego_x: np.ndarray, ego_vx: np.ndarray, ego_ax: np.ndarray, k: int) -> World:
    """Frame k: group 0 = a leader (track 1), the ego (2) and a follower (3) on lane 1;
    group 1 = a second ego (4) alone. Rows 1 and 3 are the egos."""
    f = 0.2 * k
    x = np.array([60.0 + 16.0 * f, ego_x[0], -20.0 + 13.0 * f, ego_x[1]])
    vx = np.array([16.0, ego_vx[0], 13.0, ego_vx[1]])
    ax = np.array([0.4, ego_ax[0], -0.2, ego_ax[1]])
    n = 4
    return World(group=np.array([0, 0, 0, 1]), track_id=np.arange(1, n + 1), x=x,
                 y=np.full(n, 1.875), vx=vx, vy=np.zeros(n), ax_prev=ax, ay_prev=np.zeros(n),
                 length=np.full(n, 4.0), width=np.full(n, 1.8), lane_id=np.ones(n, np.int64),
                 lane_centre_y=np.full(n, 1.875), road_left_y=np.full(n, 3.75),
                 road_right_y=np.zeros(n))


@pytest.mark.parametrize("schema", [CF, DRIVING], ids=["car-following", "driving"])
def test_perturbed_states_equal_compute_state_of_the_perturbed_world(schema: FeatureSchema
                                                                     ) -> None:
    w = schema.window
    ks = np.arange(w)
    ego_x = np.stack([20.0 + 14.0 * 0.2 * ks, 500.0 + 25.0 * 0.2 * ks], axis=1)  # [W, 2]
    ego_vx = np.stack([14.0 + 0.1 * ks, np.full(w, 25.0)], axis=1)
    ego_ax = np.stack([np.full(w, 0.5), np.zeros(w)], axis=1)
    dv_end, dx_off = np.array([-3.0, 2.0]), np.array([1.5, -4.0])
    pv, px, pa = ramp_profile(w, schema.dt, 2.0)
    dv, dx, dax = dv_end[:, None] * pv, dv_end[:, None] * px + dx_off[:, None], dv_end[:, None] * pa

    def window(xs: np.ndarray, vs: np.ndarray, axs: np.ndarray) -> tuple[np.ndarray, ...]:
        frames = [compute_state(_world(xs[k], vs[k], axs[k], k), schema, np.array([1, 3]))
                  for k in range(w)]
        return (np.stack([f.values for f in frames], axis=1), frames[-1].gaps,
                frames[-1].closing_speeds)

    states, gaps, closing = window(ego_x, ego_vx, ego_ax)
    z = np.zeros(2)
    s = Samples(schema=schema, states=states, actions=np.zeros((2, 2), np.float32),
                next_states=states, next_actions=np.zeros((2, 2), np.float32),
                has_next=np.zeros(2, bool), gaps=gaps, closing_speeds=closing,
                recording_id=np.array(["r", "r"]), track_id=np.array([2, 4]),
                frame=z.astype(np.int64), t=z)
    want = window(ego_x + dx.T, ego_vx + dv.T, ego_ax + dax.T)
    got = shift_states(s, dv, dx, dax)
    cols = schema.columns
    for name in ("vx", "ax_prev", "gap_front", "rel_speed_front", "headway_front", "vx_front"):
        assert np.abs(got[0][..., cols.index(name)] - want[0][..., cols.index(name)]).max() < 1e-4
    np.testing.assert_allclose(got[0], want[0], atol=1e-4)  # every column, both egos
    np.testing.assert_allclose(got[1], want[1], atol=1e-4)  # frame-t gaps (NaN = none)
    np.testing.assert_allclose(got[2], want[2], atol=1e-4)
    # the perturbation really moved the ego: 3 m/s slower at t, and 1.5 m ahead less the
    # 2.3 m it fell back on the ramp, (1/3) · 2 s · 3 m/s nearly
    assert got[0][0, -1, cols.index("vx")] == pytest.approx(states[0, -1, 0] - 3.0, abs=1e-5)
    grew = got[0][0, -1, cols.index("gap_front")] - states[0, -1, cols.index("gap_front")]
    assert grew == pytest.approx(-dx[0, -1], abs=1e-4) and 0.6 < grew < 1.0


def test_ramp_grows_into_frame_t() -> None:
    dv, dx, dax = ramp_profile(4, 0.2, 2.0)
    assert dv[-1] == 1.0 and np.all(np.diff(dv) > 0)
    # (1 + τ/2)² at τ = -0.6, -0.4, -0.2, 0 s
    np.testing.assert_allclose(dv, [0.7 ** 2, 0.8 ** 2, 0.9 ** 2, 1.0], atol=1e-12)
    np.testing.assert_allclose(np.diff(dx), 0.2 * dv[1:], atol=1e-12)  # x += v·dt
    np.testing.assert_allclose(dax[1:], np.diff(dv) / 0.2, atol=1e-12)


def test_perturbed_samples_are_seeded_and_labelled(platoons) -> None:  # type: ignore[no-untyped-def]
    _, s = platoons
    opts = RecoveryOptions(share=0.5, speed_std=2.0, gap_std=3.0)
    a, src = perturbed_samples(s, IDM, opts, seed=3)
    b, src_b = perturbed_samples(s, IDM, opts, seed=3)
    c, _ = perturbed_samples(s, IDM, opts, seed=4)
    assert np.array_equal(src, src_b) and np.array_equal(a.states, b.states)
    assert np.array_equal(a.actions, b.actions)
    assert not np.array_equal(a.states[: len(c)], c.states[: len(a)])
    assert 0.4 * len(s) < len(a) <= 0.55 * len(s)
    assert not a.has_next.any()  # no human next action: outside the inverse-TD term
    assert np.array_equal(a.track_id, s.track_id[src]) and np.array_equal(a.t, s.t[src])
    ivx, igap = CF.index("vx"), CF.index("gap_front")
    dv = a.states[:, -1, ivx] - s.states[src, -1, ivx]
    assert np.abs(dv).std() > 1.0
    # the labels are the labeller's on the perturbed frame t (logged actions are all 0)
    want = recovery_targets(a.states[:, -1, ivx], a.gaps[:, 0], a.closing_speeds[:, 0],
                            s.states[src, -1, ivx], s.gaps[src, 0], s.closing_speeds[src, 0],
                            s.actions[src, 0], IDM, CF.dt)
    np.testing.assert_allclose(a.actions[:, 0], want, atol=1e-5)
    led = s.states[src, -1, CF.index("front_valid")] > 0
    slower = led & (dv < -0.5) & (a.states[:, -1, igap] >= s.states[src, -1, igap])
    assert slower.sum() > 50 and (a.actions[slower, 0] > 0).all()


def test_check_recovery_names_the_value_and_the_choices(platoons) -> None:  # type: ignore[no-untyped-def]
    ds, _ = platoons
    assert check_recovery("perturb", CF, None) == "perturb"
    assert check_recovery("dagger", DRIVING, ds) == "dagger"
    assert check_recovery("none", FeatureSchema(), None) == "none"
    with pytest.raises(ConfigError, match=r"unknown method 'replay' \(choose from none, perturb, "
                                          r"dagger, unroll, perturb\+unroll\)"):
        check_recovery("replay", CF, ds)
    with pytest.raises(ConfigError, match=r"'perturb' needs the front gap.*paper"):
        check_recovery("perturb", FeatureSchema(), ds)
    with pytest.raises(ConfigError, match="'dagger' drives the training vehicles"):
        check_recovery("dagger", CF, None)
    with pytest.raises(ConfigError, match="recovery share"):
        RecoveryOptions(share=0.0).check()


class Braking:
    """Brakes at 1 m/s² whatever it sees (a policy of the car-following schema)."""

    schema = CF

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        return np.tile(np.array([-1.0, 0.0]), (obs.states.shape[0], 1))


def test_dagger_labels_the_states_the_policy_visits(platoons) -> None:  # type: ignore[no-untyped-def]
    ds, s = platoons
    a, row = dagger_samples(Braking(), ds, s, IDM, egos=100, steps=1000, seed=0)
    log = s.select(row)
    assert np.array_equal(a.track_id, log.track_id) and np.array_equal(a.t, log.t)
    assert not a.has_next.any()
    ivx = CF.index("vx")
    # every ego's decision k >= 1 is taken k·0.2 s after its first, at 0.2 m/s less per step
    t0 = {k: float(s.t[s.track_id == k].min()) for k in np.unique(s.track_id)}
    k = np.rint((a.t - np.array([t0[i] for i in a.track_id])) / 0.2)
    assert k.min() == 1
    v = a.states[:, -1, ivx]
    np.testing.assert_allclose(v, np.maximum(log.states[:, -1, ivx] - 0.2 * k, 0.0), atol=1e-3)
    want = recovery_targets(v, a.gaps[:, 0], a.closing_speeds[:, 0], log.states[:, -1, ivx],
                            log.gaps[:, 0], log.closing_speeds[:, 0], log.actions[:, 0], IDM,
                            CF.dt)
    np.testing.assert_allclose(a.actions[:, 0], want, atol=1e-5)
    # for 4 s, before the logged vehicle behind (which cannot react) runs through a braking
    # ego: followers fall back behind their logged leader and the labels pull them back, more
    # so the farther they fell; leaders (no one ahead) get the free-road term's change
    early = k <= 20
    assert (a.actions[early, 0] > 0).all()
    fol = (a.track_id == 2) & early
    assert np.all(np.diff(a.actions[fol, 0]) > 0)
    gap_log = log.states[fol, -1, CF.index("gap_front")]
    np.testing.assert_allclose(a.states[fol, -1, CF.index("gap_front")] - gap_log,
                               0.2 * 0.2 * k[fol] * (k[fol] + 1) / 2, atol=1e-3)
    # the caps: at most ``egos`` vehicles and ``steps`` states each, drawn by the seed
    b, _ = dagger_samples(Braking(), ds, s, IDM, egos=4, steps=5, seed=1)
    c, _ = dagger_samples(Braking(), ds, s, IDM, egos=4, steps=5, seed=1)
    assert len(np.unique(b.track_id)) == 4 and len(b) == 20
    assert np.array_equal(b.states, c.states) and np.array_equal(b.t, c.t)


def drive_kicked(policy, ds: Dataset, kick: float) -> tuple[np.ndarray, float]:  # type: ignore[no-untyped-def]
    """Each platoon's first follower driven by ``policy`` behind its logged leader, its speed
    changed by ``kick`` m/s after the logged start; per ego the final error of its position
    against its log (m, = the error of its gap to the logged leader) and the lowest speed."""
    log = LogIndex.build(resample(ds, 5.0), ds.meta, 5.0)
    seg = log.vehicle_segments(CF.window + 1)
    segs = seg.loc[seg["track_id"].isin([2, 12, 22]), "seg"].to_numpy()
    sim = BatchSim(log, segs, CF)
    sim.warmup()
    sim.vx = sim.vx + kick
    while sim.alive.any():
        sim.step(policy.act(sim.observation()))
    r = sim.rows()
    err = log.x[sim.row0[r["ego"]] + r["j"]] - r["x"]
    last = np.r_[r["ego"][1:] != r["ego"][:-1], True]
    return err[last], float(r["vx"].min())


def test_recovery_returns_to_the_logged_gap_where_cloning_does_not(platoons) -> None:  # type: ignore[no-untyped-def]
    ds, s = platoons
    opts = RecoveryOptions(share=1.0, idm=IDM)
    fit = {rec: train_archetype(s, s, epochs=4, batch_size=32, seed=0, progress=False,
                                recovery=rec, recovery_options=opts)
           for rec in ("none", "perturb")}
    assert fit["perturb"].meta["recovery"]["augmented_samples"] > 0.9 * len(s)
    assert fit["none"].meta["recovery"] == {"method": "none", "augmented_samples": 0}
    plain, _ = drive_kicked(fit["none"].policy(), ds, -5.0)
    back, v_min = drive_kicked(fit["perturb"].policy(), ds, -5.0)
    # 5 m/s slower for 29 s: cloning stays far behind its leader (or drifts anyway)
    assert np.abs(plain).min() > 20.0
    # recovery closes the gap again to within 5 m (measured: 0.8, 0.7, 2.6), never reversing
    assert np.abs(back).max() < 5.0 and v_min >= 0.0
    kept, _ = drive_kicked(fit["perturb"].policy(), ds, 0.0)
    assert np.abs(kept).max() < 3.0  # and from the logged start it keeps the logged gap


def test_dagger_training_adds_its_rounds_and_is_seeded(platoons) -> None:  # type: ignore[no-untyped-def]
    ds, s = platoons
    opts = RecoveryOptions(rounds=3, egos=4, steps=10, idm=IDM)
    a, b = (train_localized(s, s, epochs=2, seed=2, progress=False, recovery="dagger",
                            dataset=ds, recovery_options=opts) for _ in range(2))
    for (k, p), q in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert p.equal(q), k
    meta = a.meta["recovery"]
    # one round before the second (and last) epoch: 4 egos, 10 states each
    assert meta["method"] == "dagger" and meta["rounds_done"] == 1
    assert meta["augmented_samples"] == 4 * 10
    assert meta["options"] == {"rounds": 3, "egos": 4, "steps": 10}
    assert meta["idm"]["calibration"] == "given"
    with pytest.raises(ConfigError, match="'dagger' drives"):
        train_localized(s, s, epochs=1, progress=False, recovery="dagger")


def test_the_recovery_flag_reaches_the_model(tmp_path: Path, platoons,  # type: ignore[no-untyped-def]
                                             capsys: pytest.CaptureFixture[str]) -> None:
    ds, _ = platoons
    data = tmp_path / "platoons"
    ds.write(data)
    out = tmp_path / "m"
    rc = main(["train", "localized", str(data), "--fraction", "1", "--schema", "car-following",
               "--recovery", "perturb", "--epochs", "1", "-o", str(out), "--json"])
    assert rc == 0
    meta = json.loads((out / "model.json").read_text())["recovery"]
    assert meta["method"] == "perturb" and meta["augmented_samples"] > 0
    assert meta["options"] == {"share": 0.5, "speed_std": 2.0, "gap_std": 3.0, "ramp_s": 2.0}
    capsys.readouterr()
    rc = main(["train", "localized", str(data), "--fraction", "1", "--recovery", "perturb",
               "--epochs", "1", "-o", str(tmp_path / "p"), "--json"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "needs the front gap" in err[0]
    assert not (tmp_path / "p").exists()
