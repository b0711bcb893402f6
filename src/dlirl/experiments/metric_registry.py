"""The one list of closed-loop metrics (docs/experiments.md, "Metrics").

Each metric is a ``Metric`` record: name, unit, lower-is-better, kind, the targets it applies
to, and how it is computed from per-ego sufficient statistics (``EgoStats``) of a reference
(the logged egos) and a candidate (a scheme's rollouts of the same egos). A metric is computed
from ego-weighted sums (``Pooled``): weights of ones give the point value, a matrix of bootstrap
weights [B, E] gives B resamples with one matrix product, so point values and intervals come
from the same code.

Kinds: ``distance`` (>= 0, 0 when the candidate is the log), ``rate`` (events or shares, as
|rollout - log| where the log has the same quantity), ``signed`` (rollout - log; closer to 0 is
better), ``realism`` (a likelihood in [0, 1], higher is better), ``diagnostic`` (one step).

Inputs are drives tables at the decision rate (one row per ego frame: recording_id, track_id,
rollout, t, x, y, vx, vy, ax, ay, lane_id, simulated, gap_front, dv_front, thw and the 8
``ttc_<direction>`` columns, -1 = no neighbour). Only the frames both tables hold are compared
(the rollout's simulated frames), so a rollout that stops early is compared with the log over
the same time.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy.stats import chi2

from dlirl.culture.profile import lane_changes
from dlirl.errors import DataFormatError
from dlirl.features.schema import DIRECTIONS, TTC_ABSENT, TTC_CAP
from dlirl.features.state import headway_from_gaps

#: The headline set when a config names none: closed-loop only.
DEFAULT_HEADLINE: tuple[str, ...] = (
    "wasserstein.vx",
    "wasserstein.ax",
    "ttc.paper_wasserstein",
    "time_headway.wasserstein",
    "lane_change.per_km_abs_diff",
    "styles.rmse",
    "ade",
    "at_fault_collisions_per_100km_abs_diff",
    "offroad_rate_abs_diff",
)

KINDS = ("distance", "rate", "signed", "realism", "diagnostic")

#: Histogram bins (lo, hi, width) of the distributions, SI units. Values outside [lo, hi) are
#: counted in the first or last bin, so every value weighs in the distance.
HIST_BINS: dict[str, tuple[float, float, float]] = {
    "vx": (0.0, 60.0, 0.25),  # m/s
    "vy": (-3.0, 3.0, 0.05),  # m/s
    "ax": (-8.0, 8.0, 0.1),  # m/s²
    "ay": (-3.0, 3.0, 0.05),  # m/s²
    "thw": (0.0, 10.0, 0.1),  # s
    "ttc": (0.0, TTC_CAP + 1.0, 1.0),  # s; not closing = TTC_CAP, in its own bin
    "ttc_front": (0.0, TTC_CAP + 1.0, 1.0),
    "ttc_lateral": (0.0, TTC_CAP + 1.0, 1.0),
}
LATERAL_DIRECTIONS = tuple(d for d in DIRECTIONS if d.startswith(("left", "right")))


@dataclass(frozen=True)
class TargetInfo:
    """What a target's data can show: lane changes and lateral TTC need several lanes and
    lateral motion."""

    name: str
    lanes: int
    lateral: bool

    @property
    def multi_lane(self) -> bool:
        return self.lanes > 1 and self.lateral


# ------------------------------------------------------------------- per-ego statistics
#: Per-ego sums kept in ``EgoStats.sums`` (each a vector over egos).
SUM_KEYS = (
    "one",  # 1 per ego: the ego count under resampling
    "n_ref", "n_cand",  # frames compared (candidate: over its rollouts)
    "vx_ref", "vx_cand", "ax_ref", "ax_cand", "ax2_ref", "ax2_cand",
    "lc_ref", "lc_cand", "km_ref", "km_cand",
    "runs_ref", "runs_cand", "off_ref", "off_cand",  # runs driven, runs that left the road
    "at_fault", "collided",  # candidate runs with an at-fault / any collision
    "at_fault_ref", "collided_ref",  # the same for the logged drives (the replay's overlaps)
    "ade",  # mean position error of the ego (over its rollouts), m
    "gap_se", "gap_n", "spd_se", "spd_n",  # behind a leader: squared errors and frames
    "v_ref", "a_ref", "v_cand", "a_cand",  # per-ego mean speed and |acceleration| (styles)
)
HIST_KEYS = tuple(f"{q}_{side}" for q in HIST_BINS for side in ("ref", "cand"))


def _nbins(q: str) -> int:
    lo, hi, width = HIST_BINS[q]
    return round((hi - lo) / width)


@dataclass
class EgoStats:
    """Per-ego sufficient statistics of one run: ``sums[k]`` [E], ``hists[k]`` [E, bins]."""

    egos: list[str]
    sums: dict[str, np.ndarray]
    hists: dict[str, np.ndarray]

    def to_json(self) -> dict[str, Any]:
        """JSON with the histograms stored sparsely (ego, bin, count of the nonzero cells)."""
        hists = {}
        for k, h in self.hists.items():
            e, b = np.nonzero(h)
            hists[k] = {"ego": e.tolist(), "bin": b.tolist(), "count": h[e, b].tolist()}
        return {"egos": list(self.egos),
                "sums": {k: [float(x) for x in v] for k, v in self.sums.items()},
                "hists": hists}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> EgoStats:
        n = len(d["egos"])
        hists = {}
        for k, sp in d["hists"].items():
            h = np.zeros((n, _nbins(k.rsplit("_", 1)[0])))
            h[np.asarray(sp["ego"], dtype=np.int64), np.asarray(sp["bin"], dtype=np.int64)] = (
                np.asarray(sp["count"], dtype=np.float64))
            hists[k] = h
        return cls(egos=list(d["egos"]),
                   sums={k: np.asarray(v, dtype=np.float64) for k, v in d["sums"].items()},
                   hists=hists)


class Pooled:
    """Ego-weighted totals of an ``EgoStats``: ``weights`` [B, E] (ones for the point value)."""

    def __init__(self, stats: EgoStats, weights: np.ndarray) -> None:
        self.stats = stats
        self.w = np.atleast_2d(np.asarray(weights, dtype=np.float64))

    def sum(self, key: str) -> np.ndarray:
        return self.w @ self.stats.sums[key]

    def hist(self, key: str) -> np.ndarray:
        return self.w @ self.stats.hists[key]


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def hist_wasserstein(ha: np.ndarray, hb: np.ndarray, width: float,
                     gaps: np.ndarray | None = None, *, cumulative: bool = False) -> np.ndarray:
    """1-Wasserstein distance between histograms on the same bins, row by row [B, bins] -> [B]:
    the area between the two CDFs (NaN where a side is empty). ``gaps``: the bins' distance to
    the next given bin, in bins, where empty bins have been dropped (the CDFs are flat there);
    ``cumulative``: ha and hb are already cumulative counts."""
    if not cumulative:
        ha, hb = np.cumsum(ha, axis=1), np.cumsum(hb, axis=1)
    na, nb = ha[:, -1:], hb[:, -1:]
    diff = np.abs(ha / np.where(na > 0, na, 1.0) - hb / np.where(nb > 0, nb, 1.0))
    d = (diff @ gaps if gaps is not None else diff.sum(axis=1)) * width
    return np.where((na[:, 0] > 0) & (nb[:, 0] > 0), d, np.nan)


def hist_median(h: np.ndarray, q: str) -> np.ndarray:
    """Median of histograms [B, bins] -> [B]: the centre of the bin where the CDF reaches 1/2."""
    lo, _, width = HIST_BINS[q]
    n = h.sum(axis=1, keepdims=True)
    cdf = np.cumsum(h, axis=1) / np.where(n > 0, n, 1.0)
    idx = np.argmax(cdf >= 0.5, axis=1)
    return np.where(n[:, 0] > 0, lo + width * (idx + 0.5), np.nan)


def _w1(q: str) -> Callable[[Pooled], np.ndarray]:
    def f(p: Pooled) -> np.ndarray:
        ha, hb = p.stats.hists[f"{q}_ref"], p.stats.hists[f"{q}_cand"]
        keep = np.flatnonzero((ha.sum(axis=0) + hb.sum(axis=0)) > 0)  # bins with data only
        if keep.size == 0:
            return np.full(p.w.shape[0], np.nan)
        gaps = np.append(np.diff(keep), 0).astype(np.float64)
        # the weighted sum of per-ego cumulative counts is the resample's cumulative count
        ca, cb = np.cumsum(ha[:, keep], axis=1), np.cumsum(hb[:, keep], axis=1)
        return hist_wasserstein(p.w @ ca, p.w @ cb, HIST_BINS[q][2], gaps, cumulative=True)
    return f


def _mean_diff(key: str) -> Callable[[Pooled], np.ndarray]:
    def f(p: Pooled) -> np.ndarray:
        return _ratio(p.sum(f"{key}_cand"), p.sum("n_cand")) - _ratio(p.sum(f"{key}_ref"),
                                                                      p.sum("n_ref"))
    return f


def _std_ax(p: Pooled, side: str) -> np.ndarray:
    n = p.sum(f"n_{side}")
    m = _ratio(p.sum(f"ax_{side}"), n)
    return np.sqrt(np.maximum(_ratio(p.sum(f"ax2_{side}"), n) - m ** 2, 0.0))


def _lc_per_km(p: Pooled, side: str) -> np.ndarray:
    return _ratio(p.sum(f"lc_{side}"), p.sum(f"km_{side}"))


def _share(p: Pooled, key: str, side: str) -> np.ndarray:
    return _ratio(p.sum(f"{key}_{side}"), p.sum(f"runs_{side}"))


def _per_100km(key: str) -> Callable[[Pooled], np.ndarray]:
    def f(p: Pooled) -> np.ndarray:
        return 100.0 * _ratio(p.sum(key), p.sum("km_cand"))
    return f


def style_centroids(v: np.ndarray, a: np.ndarray, w: np.ndarray, sv: float, sa: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Centroids (mean v, mean a) of the three style groups [B, 3] under ego weights w [B, E]:
    egos ranked by v²/σv² + a²/σa², split in three equal shares of the weight (as
    ``dlirl.culture.profile.driving_styles`` does with weights of one)."""
    score = (v / sv) ** 2 if sv > 1e-9 else np.zeros_like(v)
    score = score + ((a / sa) ** 2 if sa > 1e-9 else 0.0)
    order = np.argsort(score, kind="stable")
    ws = w[:, order]
    before = np.cumsum(ws, axis=1) - ws
    tot = ws.sum(axis=1, keepdims=True)
    group = np.floor(3.0 * before / np.where(tot > 0, tot, 1.0))
    cv, ca = np.full((w.shape[0], 3), np.nan), np.full((w.shape[0], 3), np.nan)
    for k in range(3):  # three groups, not a loop over data
        wk = ws * (group == k)
        n = wk.sum(axis=1)
        cv[:, k] = _ratio(wk @ v[order], n)
        ca[:, k] = _ratio(wk @ a[order], n)
    return cv, ca


def _styles(part: str) -> Callable[[Pooled], np.ndarray]:
    def f(p: Pooled) -> np.ndarray:
        s = p.stats.sums
        if len(p.stats.egos) < 3:
            return np.full(p.w.shape[0], np.nan)
        sv, sa = float(np.std(s["v_ref"])), float(np.std(s["a_ref"]))
        rv, ra = style_centroids(s["v_ref"], s["a_ref"], p.w, sv, sa)
        cv, ca = style_centroids(s["v_cand"], s["a_cand"], p.w, float(np.std(s["v_cand"])),
                                 float(np.std(s["a_cand"])))
        if part == "v":
            return np.sqrt(np.mean((cv - rv) ** 2, axis=1))
        if part == "a":
            return np.sqrt(np.mean((ca - ra) ** 2, axis=1))
        # in units of the log's spread between vehicles, so that speed and acceleration add
        tv = ((cv - rv) / sv) ** 2 if sv > 1e-9 else 0.0
        ta = ((ca - ra) / sa) ** 2 if sa > 1e-9 else 0.0
        return np.asarray(np.sqrt(np.mean(tv + ta, axis=1)))
    return f


# ------------------------------------------------------------------------ the registry
@dataclass(frozen=True)
class Metric:
    """One metric. ``compute`` maps ego-weighted totals to values [B]; None for metrics given
    by the run itself (one-step errors, realism). ``poisson``: (event key, exposure key, scale)
    of a count whose interval is the exact Poisson (Garwood) one; ``poisson_ref``: (event key,
    exposure key) of the log's rate that the metric is the distance to (|rollout - log|)."""

    name: str
    unit: str
    lower_is_better: bool
    kind: str
    description: str
    compute: Callable[[Pooled], np.ndarray] | None = None
    multi_lane: bool = False  # applies only to targets with several lanes and lateral data
    lateral: bool = False  # applies only to targets with lateral data
    short: str = ""  # column header of the CLI summary
    poisson: tuple[str, str, float] | None = None
    poisson_ref: tuple[str, str] | None = None

    def applies(self, target: TargetInfo) -> bool:
        if self.multi_lane and not target.multi_lane:
            return False
        return not (self.lateral and not target.lateral)

    def info(self) -> dict[str, Any]:
        return {"unit": self.unit, "lower_is_better": self.lower_is_better, "kind": self.kind,
                "description": self.description}

    def badness(self, x: np.ndarray) -> np.ndarray:
        """The value turned into 'lower is better' (|x| for signed, -x for realism)."""
        if self.kind == "signed":
            return np.abs(x)
        return x if self.lower_is_better else -x


REALISM_FEATURES: dict[str, tuple[str, float]] = {
    # feature -> (drives-table column or per-ego outcome, weight of the Sim Agents Challenge)
    "speed": ("vx", 0.05),
    "accel": ("ax", 0.05),
    "lat_speed": ("vy", 0.05),
    "lat_accel": ("ay", 0.05),
    "gap": ("gap_front", 0.10),  # distance to the nearest object ahead
    "ttc": ("ttc_front", 0.10),
    "collision": ("collided", 0.25),
    "offroad": ("offroad", 0.25),
}
REALISM_BINS: dict[str, tuple[float, float, int]] = {
    "vx": (0.0, 60.0, 30), "ax": (-8.0, 8.0, 32), "vy": (-3.0, 3.0, 20),
    "ay": (-3.0, 3.0, 20), "gap_front": (0.0, 150.0, 30), "ttc_front": (0.0, TTC_CAP + 1.0, 21),
}
REALISM_PSEUDOCOUNT = 0.1  # additive smoothing of each histogram bin (a count)

def _w1_metric(name: str, unit: str, of: str, q: str, short: str, **kw: Any) -> Metric:
    """A distance metric: the 1-Wasserstein distance of the histograms of ``q`` (HIST_BINS)."""
    return Metric(name, unit, True, "distance", f"1-Wasserstein distance of {of}", _w1(q),
                  short=short, **kw)


_M = Metric
METRICS: tuple[Metric, ...] = (
    _w1_metric("wasserstein.vx", "m/s", "the speed distributions", "vx", "W1 vx"),
    _w1_metric("wasserstein.ax", "m/s²", "the longitudinal acceleration distributions", "ax",
               "W1 ax"),
    _w1_metric("wasserstein.vy", "m/s", "the lateral speed distributions", "vy", "W1 vy",
               lateral=True),
    _w1_metric("wasserstein.ay", "m/s²", "the lateral acceleration distributions", "ay",
               "W1 ay", lateral=True),
    _w1_metric("ttc.paper_wasserstein", "s", "the paper's averaged TTC (mean over the present "
               "directions, not closing = TTC_CAP)", "ttc", "W1 TTC"),
    _w1_metric("ttc.front_wasserstein", "s", "the TTC to the leader", "ttc_front", "W1 TTCf"),
    _w1_metric("ttc.lateral_wasserstein", "s", "the TTC to the neighbours left and right",
               "ttc_lateral", "W1 TTClat", multi_lane=True),
    _w1_metric("time_headway.wasserstein", "s", "the time headway (bumper gap / speed, behind "
               "a leader)", "thw", "W1 THW"),
    _M("lane_change.per_km_abs_diff", "1/km", True, "rate",
       "|lane changes per km driven, rollout - log|",
       lambda p: np.abs(_lc_per_km(p, "cand") - _lc_per_km(p, "ref")), multi_lane=True,
       short="LC/km err"),
    _M("styles.rmse", "1", True, "distance",
       "RMSE of the three style centroids (mean speed, mean |acceleration|), in units of the "
       "log's spread between vehicles", _styles("va"), short="style RMSE"),
    _M("styles.rmse_v", "m/s", True, "distance",
       "RMSE of the three style centroids' mean speeds", _styles("v"), short="style v"),
    _M("styles.rmse_a", "m/s²", True, "distance",
       "RMSE of the three style centroids' mean |acceleration|", _styles("a"), short="style a"),
    _M("ade", "m", True, "distance",
       "average displacement from the log over the simulated frames (mean over egos)",
       lambda p: _ratio(p.sum("ade"), p.sum("one")), short="ADE"),
    _M("following.spacing_rmse", "m", True, "distance",
       "RMSE of the bumper gap to the leader, rollout vs log at the same t (frames where both "
       "have a leader)", lambda p: np.sqrt(_ratio(p.sum("gap_se"), p.sum("gap_n"))),
       short="gap RMSE"),
    _M("following.speed_rmse", "m/s", True, "distance",
       "RMSE of the speed, rollout vs log at the same t, where the log follows a leader",
       lambda p: np.sqrt(_ratio(p.sum("spd_se"), p.sum("spd_n"))), short="v RMSE"),
    _M("at_fault_collisions_per_100km_abs_diff", "1/100 km", True, "rate",
       "|at-fault collisions per 100 km, rollout - log| (the log's own: overlaps the replay "
       "finds in it); interval: the exact Poisson one of the rollout's count, the log's rate "
       "held fixed", lambda p: np.abs(_per_100km("at_fault")(p) - 100.0 * _ratio(
           p.sum("at_fault_ref"), p.sum("km_ref"))), short="atfault/100",
       poisson=("at_fault", "km_cand", 100.0), poisson_ref=("at_fault_ref", "km_ref")),
    _M("at_fault_collisions_per_100km", "1/100 km", True, "rate",
       "collisions into a vehicle ahead per 100 km driven (exact Poisson interval); the replay "
       "row is the logs' own rate", _per_100km("at_fault"), short="fault/100",
       poisson=("at_fault", "km_cand", 100.0)),
    _M("collisions_per_100km", "1/100 km", True, "rate",
       "collisions of any kind per 100 km driven (logged followers do not react)",
       _per_100km("collided"), short="coll/100", poisson=("collided", "km_cand", 100.0)),
    _M("offroad_rate_abs_diff", "1", True, "rate",
       "|share of runs that leave the road, rollout - log|",
       lambda p: np.abs(_share(p, "off", "cand") - _share(p, "off", "ref")), short="offroad"),
    _M("speed.mean_diff", "m/s", True, "signed", "mean speed, rollout - log",
       _mean_diff("vx"), short="dv mean"),
    _M("time_headway.median_diff", "s", True, "signed", "median time headway, rollout - log",
       lambda p: hist_median(p.hist("thw_cand"), "thw") - hist_median(p.hist("thw_ref"), "thw"),
       short="dTHW med"),
    _M("accel.std_ax_diff", "m/s²", True, "signed",
       "standard deviation of ax, rollout - log",
       lambda p: _std_ax(p, "cand") - _std_ax(p, "ref"), short="d std ax"),
    _M("lane_change.per_km_diff", "1/km", True, "signed", "lane changes per km, rollout - log",
       lambda p: _lc_per_km(p, "cand") - _lc_per_km(p, "ref"), multi_lane=True,
       short="dLC/km"),
    _M("one_step.rmse_ax", "m/s²", True, "diagnostic",
       "one-step RMSE of ax on the test samples (open loop)", short="1-step ax"),
    _M("one_step.rmse_ay", "m/s²", True, "diagnostic",
       "one-step RMSE of ay on the test samples (open loop)", lateral=True, short="1-step ay"),
    *(_M(f"realism.{f}", "1", False, "realism",
         f"likelihood of the logged {f.replace('_', ' ')} under the histogram of K stochastic "
         "rollouts (Sim Agents Challenge style)", short=f"real {f}")
      for f in REALISM_FEATURES),
    _M("realism.composite", "1", False, "realism",
       "weighted mean of the realism features with the Sim Agents Challenge weights",
       short="realism"),
)
REGISTRY: dict[str, Metric] = {m.name: m for m in METRICS}
assert all(m.kind in KINDS for m in METRICS) and set(DEFAULT_HEADLINE) <= set(REGISTRY)


def metric_names() -> tuple[str, ...]:
    """Every registered metric name (headline candidates and diagnostics)."""
    return tuple(REGISTRY)


def metric_info() -> dict[str, dict[str, Any]]:
    return {m.name: m.info() for m in METRICS}


def poisson_interval(k: float, confidence: float) -> tuple[float, float]:
    """Exact (Garwood) interval of a Poisson mean from ``k`` observed events."""
    alpha = 1.0 - confidence
    lo = 0.0 if k <= 0 else float(chi2.ppf(alpha / 2, 2 * k) / 2)
    return lo, float(chi2.ppf(1 - alpha / 2, 2 * k + 2) / 2)


# ------------------------------------------------------------------ from drives tables
_ROLLOUT_SUFFIX = re.compile(r"~r\d+$")


def _keys(df: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Ego key 'recording/track' (a rollout's '~rK' suffix dropped) and t in ms per row."""
    rec = df["recording_id"].astype(str).str.replace(_ROLLOUT_SUFFIX, "", regex=True)
    ego = (rec + "/" + df["track_id"].astype(np.int64).astype(str)).to_numpy(dtype=str)
    return ego, np.round(df["t"].to_numpy(np.float64) * 1000.0).astype(np.int64)


def _rollout(df: pd.DataFrame) -> np.ndarray:
    return (df["rollout"].to_numpy(np.int64) if "rollout" in df.columns
            else np.zeros(len(df), dtype=np.int64))


def _col(df: pd.DataFrame, name: str) -> np.ndarray:
    return (df[name].to_numpy(np.float64) if name in df.columns
            else np.full(len(df), np.nan))


def _ttc_values(df: pd.DataFrame) -> dict[str, np.ndarray]:
    """Per row: the averaged TTC over present directions, the front TTC and, pooled, the
    lateral TTCs (with their row index); NaN / absent where no neighbour is there."""
    cols = [f"ttc_{d}" for d in DIRECTIONS]
    if not all(c in df.columns for c in cols):
        nan = np.full(len(df), np.nan)
        return {"ttc": nan, "ttc_front": nan, "ttc_lateral": np.zeros(0),
                "ttc_lateral_row": np.zeros(0, dtype=np.int64)}
    t = df[cols].to_numpy(np.float64)
    present = (t != TTC_ABSENT) & np.isfinite(t)
    t = np.minimum(np.where(present, t, 0.0), TTC_CAP)
    n = present.sum(axis=1)
    avg = np.where(n > 0, t.sum(axis=1) / np.maximum(n, 1), np.nan)
    front = np.where(present[:, 0], t[:, 0], np.nan)
    lat_idx = [DIRECTIONS.index(d) for d in LATERAL_DIRECTIONS]
    r, c = np.nonzero(present[:, lat_idx])
    return {"ttc": avg, "ttc_front": front, "ttc_lateral": t[:, lat_idx][r, c],
            "ttc_lateral_row": r}


def _thw(df: pd.DataFrame) -> np.ndarray:
    if "thw" in df.columns:
        return df["thw"].to_numpy(np.float64)
    return headway_from_gaps(_col(df, "gap_front"), df["vx"].to_numpy(np.float64))


def _hist(ego: np.ndarray, values: np.ndarray, q: str, n_egos: int) -> np.ndarray:
    """Per-ego counts [E, bins] of finite ``values`` on the bins of q (outside: edge bins)."""
    lo, _, width = HIST_BINS[q]
    nb = _nbins(q)
    ok = np.isfinite(values)
    b = np.clip(np.floor((values[ok] - lo) / width).astype(np.int64), 0, nb - 1)
    return np.bincount(ego[ok] * nb + b, minlength=n_egos * nb).reshape(n_egos, nb).astype(
        np.float64)


def _side_stats(df: pd.DataFrame, ego: np.ndarray, n: int, side: str,
                sums: dict[str, np.ndarray], hists: dict[str, np.ndarray]) -> None:
    """The per-ego statistics of one side (reference or candidate); ``ego`` indexes rows."""
    run = ego * (int(_rollout(df).max()) + 1 if len(df) else 1) + _rollout(df)
    vx, vy = df["vx"].to_numpy(np.float64), df["vy"].to_numpy(np.float64)
    ax, ay = df["ax"].to_numpy(np.float64), df["ay"].to_numpy(np.float64)
    lane = df["lane_id"].to_numpy(np.int64)

    def per_ego(w: np.ndarray) -> np.ndarray:
        return np.bincount(ego, weights=w, minlength=n).astype(np.float64)

    ok_ax = np.isfinite(ax)
    sums[f"n_{side}"] = per_ego(np.ones(len(df)))
    sums[f"vx_{side}"] = per_ego(vx)
    sums[f"ax_{side}"] = per_ego(np.where(ok_ax, ax, 0.0))
    sums[f"ax2_{side}"] = per_ego(np.where(ok_ax, ax ** 2, 0.0))
    # rows are sorted by run and t: consecutive rows of one run are consecutive frames
    same = np.zeros(len(df), dtype=bool)
    same[1:] = run[1:] == run[:-1]
    step = np.zeros(len(df))
    step[1:] = np.hypot(np.diff(df["x"].to_numpy(np.float64)),
                        np.diff(df["y"].to_numpy(np.float64)))
    sums[f"km_{side}"] = per_ego(np.where(same, step, 0.0)) / 1000.0
    runs_u, first = np.unique(run, return_index=True)
    lc = lane_changes(np.zeros(len(df), dtype=np.int64), run, lane)
    sums[f"lc_{side}"] = _per_ego_runs(ego[first], lc, n)
    off = np.bincount(np.searchsorted(runs_u, run), weights=(lane == 0).astype(float),
                      minlength=runs_u.size) > 0
    sums[f"off_{side}"] = _per_ego_runs(ego[first], off.astype(float), n)
    sums[f"runs_{side}"] = _per_ego_runs(ego[first], np.ones(runs_u.size), n)
    cnt = np.maximum(sums[f"n_{side}"], 1.0)
    sums[f"v_{side}"] = per_ego(np.hypot(vx, vy)) / cnt
    acc = np.hypot(ax, ay)
    sums[f"a_{side}"] = per_ego(np.where(np.isfinite(acc), acc, 0.0)) / cnt
    for q, vals in (("vx", vx), ("vy", vy), ("ax", ax), ("ay", ay), ("thw", _thw(df))):
        hists[f"{q}_{side}"] = _hist(ego, vals, q, n)
    ttc = _ttc_values(df)
    hists[f"ttc_{side}"] = _hist(ego, ttc["ttc"], "ttc", n)
    hists[f"ttc_front_{side}"] = _hist(ego, ttc["ttc_front"], "ttc_front", n)
    hists[f"ttc_lateral_{side}"] = _hist(ego[ttc["ttc_lateral_row"]], ttc["ttc_lateral"],
                                         "ttc_lateral", n)


def _per_ego_runs(ego_of_run: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Per-run values summed per ego."""
    return np.bincount(ego_of_run, weights=np.asarray(values, dtype=np.float64),
                       minlength=n).astype(np.float64)


def _common(reference: pd.DataFrame, candidate: pd.DataFrame
            ) -> tuple[pd.DataFrame, pd.DataFrame, list[str], np.ndarray, np.ndarray]:
    """The frames both tables hold (candidate: its simulated frames), sorted by ego, run, t;
    the ego list and each table's ego index per row."""
    if "simulated" in candidate.columns:
        candidate = candidate.loc[candidate["simulated"].to_numpy(bool)]
    re_, rt = _keys(reference)
    ce, ct = _keys(candidate)
    rk = pd.MultiIndex.from_arrays([re_, rt])
    ck = pd.MultiIndex.from_arrays([ce, ct])
    r_in, c_in = rk.isin(ck), ck.isin(rk)
    reference, candidate = reference.loc[r_in], candidate.loc[c_in]
    re_, rt, ce, ct = re_[r_in], rt[r_in], ce[c_in], ct[c_in]
    egos = sorted(set(ce.tolist()))
    if not egos:
        raise DataFormatError("the reference and candidate drives share no frames (same "
                              "recording_id, track_id and t)")
    ri, ci = np.searchsorted(egos, re_), np.searchsorted(egos, ce)
    ro = np.lexsort((rt, _rollout(reference), ri))
    co = np.lexsort((ct, _rollout(candidate), ci))
    reference = reference.iloc[ro].reset_index(drop=True)
    candidate = candidate.iloc[co].reset_index(drop=True)
    return reference, candidate, egos, ri[ro], ci[co]


def ego_stats(reference: pd.DataFrame, candidate: pd.DataFrame,
              candidate_per_ego: pd.DataFrame,
              reference_per_ego: pd.DataFrame | None = None) -> EgoStats:
    """The per-ego sufficient statistics of a candidate's drives against the logged ones
    (``reference_per_ego``: the replay's per-ego table, whose collisions are the log's own)."""
    ref, cand, egos, ri, ci = _common(reference, candidate)
    n = len(egos)
    sums: dict[str, np.ndarray] = {"one": np.ones(n)}
    hists: dict[str, np.ndarray] = {}
    _side_stats(ref, ri, n, "ref", sums, hists)
    _side_stats(cand, ci, n, "cand", sums, hists)
    # per-frame pairs at the same t: ADE, spacing and speed behind a leader
    re_, rt = _keys(ref)
    ce, ct = _keys(cand)
    pos = pd.Series(np.arange(len(ref)), index=pd.MultiIndex.from_arrays([re_, rt]))
    pos = pos[~pos.index.duplicated()]
    j = pos.reindex(pd.MultiIndex.from_arrays([ce, ct])).to_numpy()
    err = np.hypot(cand["x"].to_numpy(np.float64) - ref["x"].to_numpy(np.float64)[j],
                   cand["y"].to_numpy(np.float64) - ref["y"].to_numpy(np.float64)[j])
    cnt = np.maximum(sums["n_cand"], 1.0)
    sums["ade"] = np.bincount(ci, weights=err, minlength=n) / cnt
    gr, gc = _col(ref, "gap_front")[j], _col(cand, "gap_front")
    both = np.isfinite(gr) & np.isfinite(gc)
    sums["gap_se"] = np.bincount(ci, weights=np.where(both, (gc - gr) ** 2, 0.0), minlength=n)
    sums["gap_n"] = np.bincount(ci, weights=both.astype(float), minlength=n)
    led = np.isfinite(gr)
    dv = cand["vx"].to_numpy(np.float64) - ref["vx"].to_numpy(np.float64)[j]
    sums["spd_se"] = np.bincount(ci, weights=np.where(led, dv ** 2, 0.0), minlength=n)
    sums["spd_n"] = np.bincount(ci, weights=led.astype(float), minlength=n)
    for side, pe in (("", candidate_per_ego), ("_ref", reference_per_ego)):
        if pe is None:  # no replay of the log at hand: the log has no collision
            sums["at_fault" + side] = sums["collided" + side] = np.zeros(n)
            continue
        pe_e, _ = _keys(pe.assign(t=0.0))
        known = np.isin(pe_e, egos)
        idx = np.searchsorted(egos, pe_e[known])
        for key, col in (("at_fault", "collision_ahead"), ("collided", "collided")):
            vals = pe[col].to_numpy()[known] if col in pe.columns else np.zeros(int(known.sum()))
            sums[key + side] = np.bincount(idx, weights=np.asarray(vals, dtype=np.float64),
                                           minlength=n).astype(np.float64)
    return EgoStats(egos=egos, sums={k: sums[k] for k in SUM_KEYS}, hists=hists)


def point_values(stats: EgoStats, target: TargetInfo) -> dict[str, float | None]:
    """Every computable metric that applies to the target, at weights of one."""
    ones = np.ones((1, len(stats.egos)))
    out: dict[str, float | None] = {}
    for m in METRICS:
        if m.compute is None or not m.applies(target):
            continue
        v = float(m.compute(Pooled(stats, ones))[0])
        out[m.name] = v if np.isfinite(v) else None
    return out


def evaluate_run(reference: pd.DataFrame, candidate: pd.DataFrame,
                 candidate_per_ego: pd.DataFrame, *, target: TargetInfo,
                 one_step: dict[str, float] | None,
                 reference_per_ego: pd.DataFrame | None = None) -> dict[str, Any]:
    """A run's metrics against the logged egos and its per-ego statistics (for the bootstrap
    of metrics.json). Metrics that do not apply to the target, or have no data, are None.
    ``reference_per_ego``: the per-ego table of the log replayed in the simulator (its
    collisions are the log's own overlaps); without it the log has none."""
    stats = ego_stats(reference, candidate, candidate_per_ego, reference_per_ego)
    metrics = point_values(stats, target)
    for k, v in (one_step or {}).items():
        name = f"one_step.{k}"
        if name in REGISTRY and REGISTRY[name].applies(target):
            metrics[name] = float(v) if v is not None and np.isfinite(v) else None
    return {"metrics": metrics, "ego_stats": stats.to_json()}


# --------------------------------------------------------------------------- realism
def _loglik(r_ego: np.ndarray, r_val: np.ndarray, c_ego: np.ndarray, c_val: np.ndarray,
            n: int, lo: float, hi: float, nb: int) -> np.ndarray:
    """Per ego: exp(mean log-likelihood) of its logged values under the smoothed histogram of
    its rollouts' values (NaN for an ego with no logged value)."""
    def bins(v: np.ndarray) -> np.ndarray:
        return np.clip(np.floor((v - lo) / (hi - lo) * nb).astype(np.int64), 0, nb - 1)

    ok = np.isfinite(c_val)
    h = np.bincount(c_ego[ok] * nb + bins(c_val[ok]), minlength=n * nb).reshape(n, nb)
    p = (h + REALISM_PSEUDOCOUNT) / (h.sum(axis=1, keepdims=True) + nb * REALISM_PSEUDOCOUNT)
    ok = np.isfinite(r_val)
    ll = np.log(p[r_ego[ok], bins(r_val[ok])])
    s = np.bincount(r_ego[ok], weights=ll, minlength=n)
    k = np.bincount(r_ego[ok], minlength=n)
    return np.where(k > 0, np.exp(s / np.maximum(k, 1)), np.nan)


def realism_score(reference: pd.DataFrame, rollouts: pd.DataFrame,
                  rollouts_per_ego: pd.DataFrame) -> dict[str, float]:
    """Sim Agents Challenge style realism: per feature, the likelihood of each logged ego's
    values under the histogram of its K stochastic rollouts (``rollout`` 0..K-1), averaged over
    egos; the composite weighs the features with the challenge's weights (renormalised over
    the features that have data). Per-frame features pool the ego's simulated frames; the
    collision and off-road outcomes are per run (the log: no collision; off road where it has
    a frame in lane 0)."""
    ref, cand, egos, ri, ci = _common(reference, rollouts)
    n = len(egos)
    out: dict[str, float] = {}
    ttc_r, ttc_c = _ttc_values(ref)["ttc_front"], _ttc_values(cand)["ttc_front"]
    runs_c = _rollout(cand)
    k_runs = int(runs_c.max()) + 1 if len(cand) else 1
    for feat, (col, _) in REALISM_FEATURES.items():
        if col in REALISM_BINS:
            rv = ttc_r if col == "ttc_front" else _col(ref, col)
            cv = ttc_c if col == "ttc_front" else _col(cand, col)
            lo, hi, nb = REALISM_BINS[col]
            score = _loglik(ri, rv, ci, cv, n, lo, hi, nb)
        else:
            # binary per-run outcome: the smoothed share of rollouts with the log's outcome
            if col == "offroad":
                off_c = np.bincount(ci * k_runs + runs_c, weights=(cand["lane_id"] == 0).to_numpy(float),
                                    minlength=n * k_runs).reshape(n, k_runs) > 0
                log_out = np.bincount(ri, weights=(ref["lane_id"] == 0).to_numpy(float),
                                  minlength=n) > 0
                outcome = off_c
            else:
                pe = rollouts_per_ego
                pe_e, _ = _keys(pe.assign(t=0.0))
                known = np.isin(pe_e, egos)
                outcome = np.zeros((n, k_runs), dtype=bool)
                rr = _rollout(pe)[known]
                outcome[np.searchsorted(egos, pe_e[known]), np.minimum(rr, k_runs - 1)] = (
                    pe[col].to_numpy(bool)[known] if col in pe.columns else False)
                log_out = np.zeros(n, dtype=bool)
            same = (outcome == log_out[:, None]).sum(axis=1)
            score = (same + REALISM_PSEUDOCOUNT) / (k_runs + 2 * REALISM_PSEUDOCOUNT)
        if np.isfinite(score).any():
            out[f"realism.{feat}"] = float(np.nanmean(score))
    w = {f: REALISM_FEATURES[f][1] for f in REALISM_FEATURES if f"realism.{f}" in out}
    if w:
        out["realism.composite"] = sum(out[f"realism.{f}"] * wt for f, wt in w.items()) / sum(
            w.values())
    return out
