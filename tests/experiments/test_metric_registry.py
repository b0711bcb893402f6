"""The metric registry on hand-built drives tables: each answer is worked out by hand."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.stats import wasserstein_distance

from dlirl.errors import DataFormatError
from dlirl.experiments.metric_registry import (
    DEFAULT_HEADLINE,
    HIST_BINS,
    METRICS,
    REALISM_FEATURES,
    REGISTRY,
    EgoStats,
    evaluate_run,
    metric_names,
    point_values,
    poisson_interval,
    realism_score,
)
from dlirl.testing.drives import MULTI, ONE_LANE, drive, evaluate, per_ego


def test_every_headline_name_is_registered_once() -> None:
    names = metric_names()
    assert len(names) == len(set(names)) == len(METRICS)
    assert set(DEFAULT_HEADLINE) <= set(names)
    assert {"one_step.rmse_ax", "one_step.rmse_ay", "realism.composite"} <= set(names)
    assert all(REGISTRY[m].kind != "diagnostic" for m in DEFAULT_HEADLINE)


def test_the_log_itself_scores_zero_on_every_distance_rate_and_signed_metric() -> None:
    ref = drive([12.0, 20.0, 27.0, 31.0], noise=0.8, lanes=np.repeat([1, 2], [12, 13]),
                ttc={"front": 7.0, "left_back": 12.0})
    got = evaluate(ref, ref.copy())["metrics"]
    for m in METRICS:
        if m.kind in ("distance", "rate", "signed") and m.applies(MULTI):
            assert got[m.name] == pytest.approx(0.0, abs=1e-12), m.name


def test_w1_of_two_known_speed_sets() -> None:
    # speeds on bin centres: {10.125, 20.125} against {11.125, 20.125} -> W1 = (1 + 0) / 2
    got = evaluate(drive([10.125, 20.125]), drive([11.125, 20.125]))["metrics"]
    assert got["wasserstein.vx"] == pytest.approx(0.5)
    # any speeds: within one bin width of the exact W1 of the values
    ref, cand = drive([13.0, 17.3, 25.91], noise=1.0), drive([14.2, 16.0, 29.0], noise=1.0,
                                                            seed=3)
    exact = wasserstein_distance(ref["vx"], cand["vx"])
    got = evaluate(ref, cand)["metrics"]["wasserstein.vx"]
    assert got == pytest.approx(exact, abs=HIST_BINS["vx"][2])


def test_ttc_by_hand() -> None:
    # the log follows a leader at TTC 6 s; the rollout at 4 s with a closing left-front
    # vehicle at 8 s: front W1 = 2 s, the averaged TTC is 6 s on both sides
    ref = drive([20.0], ttc={"front": 6.0})
    cand = drive([20.0], ttc={"front": 4.0, "left_front": 8.0})
    got = evaluate(ref, cand)["metrics"]
    assert got["ttc.front_wasserstein"] == pytest.approx(2.0)
    assert got["ttc.paper_wasserstein"] == pytest.approx(0.0)
    assert got["ttc.lateral_wasserstein"] is None  # the log has no lateral neighbour


def test_time_headway_by_hand() -> None:
    # 30 m at 15 m/s = 2 s; 45 m at 15 m/s = 3 s (computed from the gap: no thw column)
    ref = drive([15.0], gap=30.0).drop(columns="thw")
    cand = drive([15.0], gap=45.0).drop(columns="thw")
    got = evaluate(ref, cand)["metrics"]
    assert got["time_headway.wasserstein"] == pytest.approx(1.0)
    assert got["time_headway.median_diff"] == pytest.approx(1.0)
    assert got["following.spacing_rmse"] == pytest.approx(15.0)
    assert got["following.speed_rmse"] == pytest.approx(0.0)
    no_leader = evaluate(drive([15.0], gap=None), drive([15.0], gap=None))["metrics"]
    assert no_leader["time_headway.wasserstein"] is None
    assert no_leader["following.spacing_rmse"] is None


def test_signed_statistics_and_ade_by_hand() -> None:
    ref = drive([20.0, 30.0])
    cand = drive([22.0, 32.0], y=6.5)  # 2 m/s faster, 3 m to the side
    got = evaluate(ref, cand)["metrics"]
    assert got["speed.mean_diff"] == pytest.approx(2.0)
    assert got["accel.std_ax_diff"] == pytest.approx(0.0, abs=1e-9)
    # ADE: at frame j the rollout is 2 m/s * 0.2 s * j ahead and 3 m aside
    j = np.arange(25)
    assert got["ade"] == pytest.approx(float(np.mean(np.hypot(0.4 * j, 3.0))))
    assert got["following.speed_rmse"] == pytest.approx(2.0)


def test_lane_changes_per_km_and_offroad_by_hand() -> None:
    # 25 frames at 20 m/s: 24 steps of 4 m = 96 m per ego, two egos -> 0.192 km
    lanes_once = np.repeat([1, 2], [10, 15])
    lanes_twice = np.repeat([1, 2, 1], [8, 8, 9])
    ref = drive([20.0, 20.0], lanes=lanes_once)
    cand = pd.concat([drive([20.0], lanes=lanes_twice),
                      drive([20.0], track0=1, lanes=np.repeat([1, 0], [20, 5]))],
                     ignore_index=True)
    got = evaluate(ref, cand)["metrics"]
    # log: 2 changes, rollout: 2 + 0 (lane 0 is off the road, not a lane)
    assert got["lane_change.per_km_abs_diff"] == pytest.approx(0.0)
    cand2 = drive([20.0, 20.0], lanes=lanes_twice)
    got2 = evaluate(ref, cand2)["metrics"]
    assert got2["lane_change.per_km_abs_diff"] == pytest.approx(2 / 0.192)
    assert got2["lane_change.per_km_diff"] == pytest.approx(2 / 0.192)
    assert got["offroad_rate_abs_diff"] == pytest.approx(0.5)  # one of two runs left the road


def test_collisions_per_100km_by_hand() -> None:
    ref = drive([20.0, 20.0])  # 2 x 96 m = 0.192 km
    run = evaluate_run(ref, ref, per_ego(ref, at_fault=[True, False]), target=MULTI,
                       one_step=None)
    assert run["metrics"]["at_fault_collisions_per_100km"] == pytest.approx(100 / 0.192)
    # the log's own overlap (the replay's per-ego table) is what the rollout is compared with
    assert run["metrics"]["at_fault_collisions_per_100km_abs_diff"] == pytest.approx(100 / 0.192)
    same = evaluate_run(ref, ref, per_ego(ref, at_fault=[True, False]), target=MULTI,
                        one_step=None, reference_per_ego=per_ego(ref, at_fault=[True, False]))
    assert same["metrics"]["at_fault_collisions_per_100km_abs_diff"] == 0.0
    assert same["metrics"]["at_fault_collisions_per_100km"] == pytest.approx(100 / 0.192)


def test_poisson_interval_matches_the_garwood_table() -> None:
    # exact 95 % intervals of a Poisson mean (Garwood 1936): 0 -> [0, 3.689], 3 -> [0.619, 8.767]
    lo, hi = poisson_interval(0, 0.95)
    assert lo == 0.0 and hi == pytest.approx(3.689, abs=1e-3)
    lo, hi = poisson_interval(3, 0.95)
    assert lo == pytest.approx(0.619, abs=1e-3) and hi == pytest.approx(8.767, abs=1e-3)


def test_style_rmse_by_hand() -> None:
    # three egos, one per style group; each 1 m/s faster in the rollout, same accelerations
    ref, cand = drive([10.0, 20.0, 30.0]), drive([11.0, 21.0, 31.0])
    got = evaluate(ref, cand)["metrics"]
    assert got["styles.rmse_v"] == pytest.approx(1.0)
    assert got["styles.rmse_a"] == pytest.approx(0.0)
    assert got["styles.rmse"] == pytest.approx(1.0 / np.std([10.0, 20.0, 30.0]))


def test_a_one_lane_target_has_no_lane_change_or_lateral_metric() -> None:
    ref = drive([20.0, 25.0])
    got = evaluate_run(ref, ref, per_ego(ref), target=ONE_LANE,
                       one_step={"rmse_ax": 0.4, "rmse_ay": 0.1})["metrics"]
    for name in ("lane_change.per_km_abs_diff", "ttc.lateral_wasserstein", "wasserstein.ay",
                 "one_step.rmse_ay"):
        assert name not in got
    assert got["one_step.rmse_ax"] == pytest.approx(0.4)


def test_ego_stats_round_trip_through_json_gives_the_same_values() -> None:
    ref, cand = drive([13.0, 22.0, 30.0], noise=1.0), drive([14.0, 20.0, 33.0], noise=1.0, seed=5)
    run = evaluate(ref, cand)
    again = point_values(EgoStats.from_json(run["ego_stats"]), MULTI)
    assert again == run["metrics"]


def test_only_common_frames_are_compared() -> None:
    ref = drive([20.0, 25.0])
    cand = ref.copy()
    cand.loc[cand["t"] < 0.5, "simulated"] = False  # the logged start frames
    cand.loc[cand["t"] < 0.5, "vx"] = 99.0  # would show if compared
    assert evaluate(ref, cand)["metrics"]["wasserstein.vx"] == pytest.approx(0.0)
    with pytest.raises(DataFormatError, match="share no frames"):
        evaluate(ref, cand.assign(t=cand["t"] + 100.0))


def _rollouts(table: pd.DataFrame, k: int, shift: float = 0.0) -> pd.DataFrame:
    return pd.concat([table.assign(rollout=r, recording_id=f"r1~r{r}", vx=table["vx"] + shift)
                      for r in range(k)], ignore_index=True)


def test_realism_is_high_for_the_log_and_low_for_a_far_off_rollout() -> None:
    # constant speeds: the 8 x 25 rollout frames of an ego fill one of the 30 speed bins, so
    # the log's likelihood is (200 + 0.1) / (200 + 30 x 0.1); shifted by 15 m/s: 0.1 / 203
    ref = drive([20.0, 25.0, 30.0])
    same, far = _rollouts(ref, 8), _rollouts(ref, 8, shift=15.0)
    pe = pd.concat([per_ego(ref).assign(rollout=r) for r in range(8)], ignore_index=True)
    good, bad = realism_score(ref, same, pe), realism_score(ref, far, pe)
    assert good["realism.speed"] == pytest.approx(200.1 / 203)
    assert bad["realism.speed"] == pytest.approx(0.1 / 203)
    noisy = drive([20.0, 25.0, 30.0], noise=1.0)
    assert (realism_score(noisy, _rollouts(noisy, 8), pe)["realism.speed"]
            > realism_score(noisy, _rollouts(noisy, 8, shift=3.0), pe)["realism.speed"])
    assert good["realism.collision"] == pytest.approx((8 + 0.1) / (8 + 0.2))
    w = {f: wt for f, (_, wt) in REALISM_FEATURES.items() if f"realism.{f}" in good}
    assert good["realism.composite"] == pytest.approx(
        sum(good[f"realism.{f}"] * wt for f, wt in w.items()) / sum(w.values()))
    assert bad["realism.composite"] < good["realism.composite"]


def test_the_docs_table_lists_every_registered_metric() -> None:
    from pathlib import Path

    doc = (Path(__file__).parents[2] / "docs" / "experiments.md").read_text()
    table = doc[doc.index("## Metrics"):]
    assert all(f"| `{m.name}` | {m.unit} | {m.kind} |" in table for m in METRICS)


#: The registry as metrics.json, the report and the docs show it: (name, unit, lower is better,
#: kind, applies only to) in order.
REGISTERED = [
    ("wasserstein.vx", "m/s", True, "distance", ""),
    ("wasserstein.ax", "m/s²", True, "distance", ""),
    ("wasserstein.vy", "m/s", True, "distance", "lateral"),
    ("wasserstein.ay", "m/s²", True, "distance", "lateral"),
    ("ttc.paper_wasserstein", "s", True, "distance", ""),
    ("ttc.front_wasserstein", "s", True, "distance", ""),
    ("ttc.lateral_wasserstein", "s", True, "distance", "multi_lane"),
    ("time_headway.wasserstein", "s", True, "distance", ""),
    ("lane_change.per_km_abs_diff", "1/km", True, "rate", "multi_lane"),
    ("styles.rmse", "1", True, "distance", ""),
    ("styles.rmse_v", "m/s", True, "distance", ""),
    ("styles.rmse_a", "m/s²", True, "distance", ""),
    ("ade", "m", True, "distance", ""),
    ("following.spacing_rmse", "m", True, "distance", ""),
    ("following.speed_rmse", "m/s", True, "distance", ""),
    ("at_fault_collisions_per_100km_abs_diff", "1/100 km", True, "rate", ""),
    ("at_fault_collisions_per_100km", "1/100 km", True, "rate", ""),
    ("collisions_per_100km", "1/100 km", True, "rate", ""),
    ("offroad_rate_abs_diff", "1", True, "rate", ""),
    ("speed.mean_diff", "m/s", True, "signed", ""),
    ("time_headway.median_diff", "s", True, "signed", ""),
    ("accel.std_ax_diff", "m/s²", True, "signed", ""),
    ("lane_change.per_km_diff", "1/km", True, "signed", "multi_lane"),
    ("one_step.rmse_ax", "m/s²", True, "diagnostic", ""),
    ("one_step.rmse_ay", "m/s²", True, "diagnostic", "lateral"),
    *((f"realism.{f}", "1", False, "realism", "") for f in
      ("speed", "accel", "lat_speed", "lat_accel", "gap", "ttc", "collision", "offroad",
       "composite")),
]


def test_the_registry_lists_each_metric_with_its_unit_direction_and_kind() -> None:
    got = [(m.name, m.unit, m.lower_is_better, m.kind,
            "multi_lane" if m.multi_lane else "lateral" if m.lateral else "") for m in METRICS]
    assert got == REGISTERED


def test_the_wasserstein_entries_describe_and_head_their_quantity() -> None:
    w1 = {m.name: (m.description.removeprefix("1-Wasserstein distance of "), m.short)
          for m in METRICS if m.description.startswith("1-Wasserstein")}
    assert w1 == {
        "wasserstein.vx": ("the speed distributions", "W1 vx"),
        "wasserstein.ax": ("the longitudinal acceleration distributions", "W1 ax"),
        "wasserstein.vy": ("the lateral speed distributions", "W1 vy"),
        "wasserstein.ay": ("the lateral acceleration distributions", "W1 ay"),
        "ttc.paper_wasserstein": ("the paper's averaged TTC (mean over the present directions, "
                                  "not closing = TTC_CAP)", "W1 TTC"),
        "ttc.front_wasserstein": ("the TTC to the leader", "W1 TTCf"),
        "ttc.lateral_wasserstein": ("the TTC to the neighbours left and right", "W1 TTClat"),
        "time_headway.wasserstein": ("the time headway (bumper gap / speed, behind a leader)",
                                     "W1 THW"),
    }
    # each measures its own quantity: the acceleration W1 sees only the acceleration change
    ref = drive([20.0, 25.0])
    cand = ref.copy()
    cand["ax"] = cand["ax"] + 1.0
    got = evaluate(ref, cand)["metrics"]
    assert got["wasserstein.ax"] == pytest.approx(1.0)
    assert got["wasserstein.vx"] == got["wasserstein.vy"] == got["wasserstein.ay"] == 0.0
