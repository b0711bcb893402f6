"""Comparison of two culture profiles: every number is 0 for identical profiles and grows as
they part (the JSON of ``COMPARISON_SCHEMA``, documented in docs/profile.md).

* ``density_mse``: mean over bins of the squared density difference, for ax, ay, vx, vy;
* ``wasserstein``: the 1-Wasserstein distance between the binned densities (bin centres
  weighted by density, ``scipy.stats.wasserstein_distance``) in the quantity's unit; None where
  one side has no values;
* ``lane_change``: |N_c/N_t (a) - N_c/N_t (b)| and the difference of lane changes per vehicle;
* ``styles``: |centroid a - centroid b| per style and the RMSE over the three styles (paper);
* ``ttc``: RMSE between the TTC densities per direction and over all directions, the RMSE and
  mean difference of the averaged TTC, the Wasserstein distance of the paper's averaged TTC;
* ``time_headway``: density MSE and Wasserstein distance; ``lane_share``: total variation;
* ``safety``: collision/off-road rate differences where both profiles carry them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.stats import wasserstein_distance

from dlirl.culture.profile import STYLES, CultureProfile, as_profile, bin_centres
from dlirl.errors import DataFormatError
from dlirl.features.schema import DIRECTIONS

COMPARISON_VERSION = 1


def _dens(a: dict[str, Any], b: dict[str, Any], what: str) -> tuple[np.ndarray, np.ndarray]:
    if (a["lo"], a["hi"], a["width"]) != (b["lo"], b["hi"], b["width"]) or len(
            a["density"]) != len(b["density"]):
        raise DataFormatError(f"the two profiles bin {what} differently: "
                              f"[{a['lo']}, {a['hi']}) by {a['width']} vs "
                              f"[{b['lo']}, {b['hi']}) by {b['width']}")
    return np.asarray(a["density"], dtype=np.float64), np.asarray(b["density"], dtype=np.float64)


def density_mse(a: dict[str, Any], b: dict[str, Any], what: str = "a quantity") -> float:
    da, db = _dens(a, b, what)
    return float(np.mean((da - db) ** 2)) if da.size else 0.0


def density_rmse(a: dict[str, Any], b: dict[str, Any], what: str = "a quantity") -> float:
    return math.sqrt(density_mse(a, b, what))


def density_wasserstein(a: dict[str, Any], b: dict[str, Any],
                        what: str = "a quantity") -> float | None:
    """W1 between two binned densities (None if either is empty)."""
    da, db = _dens(a, b, what)
    if da.sum() <= 0 or db.sum() <= 0:
        return None
    c = bin_centres(a)
    return float(wasserstein_distance(c, c, u_weights=da, v_weights=db))


def _abs(x: float | None, y: float | None) -> float | None:
    return None if x is None or y is None else abs(float(x) - float(y))


def compare(a: CultureProfile | dict[str, Any], b: CultureProfile | dict[str, Any]
            ) -> dict[str, Any]:
    """Compare profile ``a`` (e.g. the logs) with ``b`` (e.g. rollouts)."""
    pa, pb = as_profile(a), as_profile(b)
    qs = ("ax", "ay", "vx", "vy")
    out: dict[str, Any] = {"comparison_version": COMPARISON_VERSION, "a": pa.label,
                           "b": pb.label}
    out["density_mse"] = {q: density_mse(pa.densities[q], pb.densities[q], q) for q in qs}
    w = {q: density_wasserstein(pa.densities[q], pb.densities[q], q) for q in qs}
    w["ttc_avg"] = density_wasserstein(pa.ttc_avg, pb.ttc_avg, "ttc_avg")
    w["time_headway"] = density_wasserstein(pa.time_headway, pb.time_headway, "time_headway")
    out["wasserstein"] = w
    out["lane_change"] = {
        "abs_diff": abs(pa.lane_change_frequency - pb.lane_change_frequency),
        "per_vehicle_abs_diff": abs(pa.lane_changes_per_vehicle - pb.lane_changes_per_vehicle),
    }
    ca, cb = pa.styles["centroids"], pb.styles["centroids"]
    diffs = {s: {"v": _abs(ca[s]["v"], cb[s]["v"]), "a": _abs(ca[s]["a"], cb[s]["a"])}
             for s in STYLES}
    rmse: dict[str, float | None] = {}
    for k in ("v", "a"):
        vals = [diffs[s][k] for s in STYLES]
        rmse[k] = (math.sqrt(sum(float(v) ** 2 for v in vals if v is not None) / len(vals))
                   if all(v is not None for v in vals) else None)
    out["styles"] = {"centroid_abs_diff": diffs, "rmse": rmse}
    by_dir = {d: density_rmse(pa.ttc[d], pb.ttc[d], f"ttc_{d}") for d in DIRECTIONS}
    out["ttc"] = {
        "rmse": math.sqrt(float(np.mean([r ** 2 for r in by_dir.values()]))),
        "rmse_by_direction": by_dir,
        "avg_rmse": density_rmse(pa.ttc_avg, pb.ttc_avg, "ttc_avg"),
        "avg_mean_abs_diff": _abs(pa.ttc_avg["mean"], pb.ttc_avg["mean"]),
        "paper_wasserstein": (density_wasserstein(pa.ttc_paper, pb.ttc_paper, "ttc_paper")
                              if pa.ttc_paper is not None and pb.ttc_paper is not None
                              else None),
    }
    out["time_headway"] = {
        "density_mse": density_mse(pa.time_headway, pb.time_headway, "time_headway"),
        "wasserstein": w["time_headway"],
    }
    lanes = sorted(set(pa.lane_share) | set(pb.lane_share), key=int)
    out["lane_share"] = {"total_variation": 0.5 * sum(
        abs(pa.lane_share.get(k, 0.0) - pb.lane_share.get(k, 0.0)) for k in lanes)}
    safety = None
    if pa.safety is not None and pb.safety is not None:
        safety = {f"{k}_abs_diff": abs(float(pa.safety[k]) - float(pb.safety[k]))
                  for k in ("collision_rate", "offroad_rate")
                  if k in pa.safety and k in pb.safety}
    out["safety"] = safety or None
    return out
