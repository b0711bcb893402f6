"""The one list of closed-loop metrics (interface skeleton; filled in by the closed-loop-measure
work). Each metric: name, unit, lower-is-better, which targets it applies to, and how it is
computed from a reference (the logged egos) and a candidate (a scheme's rollouts)."""

from __future__ import annotations

#: The headline set when a config names none: closed-loop only.
DEFAULT_HEADLINE: tuple[str, ...] = (
    "wasserstein.vx",
    "wasserstein.ax",
    "ttc.paper_wasserstein",
    "time_headway.wasserstein",
    "lane_change.per_km_abs_diff",
    "styles.rmse",
    "ade",
    "at_fault_collisions_per_100km",
    "offroad_rate_abs_diff",
)


def metric_names() -> tuple[str, ...]:
    """Every registered metric name (headline candidates and diagnostics)."""
    return DEFAULT_HEADLINE + ("one_step.rmse_ax", "one_step.rmse_ay")


# ----------------------------------------------------------------------------------------
# PROVISIONAL (runner work): the two functions the runner calls and their TargetInfo, kept
# only until the metric-registry work replaces them with the registry's own versions. They
# compute a few headline metrics from the drives tables (dlirl.sim.drives) so that the
# runner's path is exercised end to end.
from dataclasses import dataclass  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402


@dataclass(frozen=True)
class TargetInfo:
    """Which metrics apply to a target: lane changes and lateral TTC need several lanes and
    lateral data."""

    name: str
    lanes: int
    lateral: bool


def _w1(a: np.ndarray, b: np.ndarray) -> float | None:
    from scipy.stats import wasserstein_distance

    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    return float(wasserstein_distance(a, b)) if a.size and b.size else None


def _per_ego_log(reference: pd.DataFrame) -> pd.DataFrame:
    """Per logged ego, counted as the simulator counts a rollout's: distance (m, path length
    from the last logged start frame on), lane changes (between non-zero lanes, lane 0 frames
    skipped) and off-road (any simulated frame in lane 0)."""
    df = reference.sort_values(["recording_id", "track_id", "t"], kind="stable")
    ego = [df["recording_id"], df["track_id"]]
    g = df.groupby(ego, sort=False)
    step = pd.Series(np.hypot(g["x"].diff(), g["y"].diff()), index=df.index).fillna(0.0)
    lane = df["lane_id"].where(df["lane_id"] != 0)
    last = lane.groupby(ego, sort=False).ffill().groupby(ego, sort=False).shift()
    change = lane.notna() & last.notna() & (lane != last)
    sim = df["simulated"]
    return pd.DataFrame({"distance_m": step.where(sim, 0.0).groupby(ego).sum(),
                         "lane_changes": (change & sim).groupby(ego).sum(),
                         "offroad": ((df["lane_id"] == 0) & sim).groupby(ego).any()})


def evaluate_run(reference: pd.DataFrame, candidate: pd.DataFrame,
                 candidate_per_ego: pd.DataFrame, *, target: TargetInfo,
                 one_step: dict[str, float] | None) -> dict[str, Any]:
    """Headline metrics of one run (PROVISIONAL subset) and per-ego statistics."""
    ref = reference[reference["simulated"]]
    cand = candidate[candidate["simulated"]]
    log = _per_ego_log(reference)
    pe = candidate_per_ego
    km = float(pe["distance_m"].sum()) / 1000.0
    sim_ok = pe["steps"] > 0
    out: dict[str, float | None] = {
        "wasserstein.vx": _w1(ref["vx"].to_numpy(), cand["vx"].to_numpy()),
        "wasserstein.ax": _w1(ref["ax"].to_numpy(), cand["ax"].to_numpy()),
        "time_headway.wasserstein": _w1(ref["thw"].to_numpy(), cand["thw"].to_numpy()),
        "ade": float(pe.loc[sim_ok, "ade_m"].mean()) if sim_ok.any() else None,
        "at_fault_collisions_per_100km": (100.0 * float(pe["collision_ahead"].sum()) / km
                                          if km > 0 else None),
        "offroad_rate_abs_diff": abs(float(pe["offroad"].mean()) - float(log["offroad"].mean())),
    }
    if target.lanes > 1 and target.lateral:
        log_km = float(log["distance_m"].sum()) / 1000.0
        if km > 0 and log_km > 0:
            out["lane_change.per_km_abs_diff"] = abs(
                float(pe["lane_changes"].sum()) / km - float(log["lane_changes"].sum()) / log_km)
    for k, v in (one_step or {}).items():
        out[f"one_step.{k}"] = float(v)
    metrics = {k: v for k, v in out.items() if v is not None and np.isfinite(v)}
    ego_stats = {
        "keys": (pe["recording_id"].astype(str) + "/" + pe["track_id"].astype(str)).tolist(),
        "distance_m": pe["distance_m"].astype(float).tolist(),
        "ade_m": pe["ade_m"].astype(float).fillna(0.0).tolist(),
        "at_fault": pe["collision_ahead"].astype(int).tolist(),
        "offroad": pe["offroad"].astype(int).tolist(),
        "lane_changes": pe["lane_changes"].astype(int).tolist(),
    }
    return {"metrics": metrics, "ego_stats": ego_stats}


#: Feature -> (bin range, bins) of the realism histograms (PROVISIONAL).
_REALISM_BINS = {"vx": ((0.0, 50.0), 50), "ax": ((-10.0, 10.0), 40), "thw": ((0.0, 10.0), 40)}


def realism_score(reference: pd.DataFrame, rollouts: pd.DataFrame,
                  rollouts_per_ego: pd.DataFrame) -> dict[str, float]:
    """Sim-agents style likelihood (PROVISIONAL): per logged ego and feature, the mean
    likelihood of its simulated-frame values under the histogram of its K rollouts' values
    (add-one smoothed), averaged over egos; the composite is their mean. Higher is better."""
    ref = reference[reference["simulated"]]
    sim = rollouts[rollouts["simulated"]]
    out: dict[str, float] = {}
    for feat, ((lo, hi), n) in _REALISM_BINS.items():
        edges = np.linspace(lo, hi, n + 1)

        def codes(df: pd.DataFrame, feat: str = feat, edges: np.ndarray = edges) -> pd.DataFrame:
            v = df[feat].to_numpy(np.float64)
            ok = np.isfinite(v)
            b = np.clip(np.searchsorted(edges, v[ok], side="right") - 1, 0, len(edges) - 2)
            return pd.DataFrame({"rec": df["recording_id"].to_numpy()[ok],
                                 "track": df["track_id"].to_numpy()[ok], "bin": b})

        r, s = codes(ref), codes(sim)
        if r.empty or s.empty:
            continue
        hist = s.groupby(["rec", "track", "bin"]).size().rename("count").reset_index()
        tot = s.groupby(["rec", "track"]).size().rename("total").reset_index()
        m = r.merge(hist, on=["rec", "track", "bin"], how="left").merge(
            tot, on=["rec", "track"], how="left")
        p = (m["count"].fillna(0.0) + 1.0) / (m["total"].fillna(0.0) + n)
        out[f"realism.{feat}"] = float(p.groupby([m["rec"], m["track"]]).mean().mean())
    if out:
        out["realism.composite"] = float(np.mean(list(out.values())))
    return out
