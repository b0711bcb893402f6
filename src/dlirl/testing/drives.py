"""Hand-built drives tables and run results for the metric tests:
no simulator, every value chosen so that the right answer is known by hand."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from dlirl.experiments.metric_registry import TargetInfo, evaluate_run
from dlirl.features.schema import DIRECTIONS

DT = 0.2  # s, the decision rate of 5 Hz
MULTI = TargetInfo("multi", lanes=3, lateral=True)
ONE_LANE = TargetInfo("one-lane", lanes=1, lateral=False)


def drive(speeds: list[float] | np.ndarray, *, frames: int = 25, track0: int = 0,
          rec: str = "r1", y: float = 3.5, lane: int = 1, gap: float | None = 30.0,
          ttc: dict[str, float] | None = None, lanes: np.ndarray | None = None,
          noise: float = 0.0, seed: int = 0) -> pd.DataFrame:
    """One row per ego frame: ego k drives at ``speeds[k]`` (plus seeded noise) along x."""
    rng = np.random.default_rng(seed)
    parts = []
    for k, v in enumerate(speeds):
        vx = np.full(frames, float(v)) + noise * rng.standard_normal(frames)
        d = pd.DataFrame({
            "recording_id": rec, "track_id": track0 + k, "rollout": 0,
            "t": np.arange(frames) * DT, "x": np.concatenate([[0.0], np.cumsum(vx[:-1] * DT)]),
            "y": y, "vx": vx, "vy": 0.0, "ax": np.append(np.diff(vx) / DT, 0.0), "ay": 0.0,
            "lane_id": lane if lanes is None else lanes, "simulated": True,
            "gap_front": np.nan if gap is None else gap, "dv_front": 0.0,
        })
        with np.errstate(invalid="ignore", divide="ignore"):
            d["thw"] = np.where(d["vx"] > 1.0, d["gap_front"] / d["vx"], np.nan)
        for direction in DIRECTIONS:
            d[f"ttc_{direction}"] = (ttc or {}).get(direction, -1.0)
        parts.append(d)
    return pd.concat(parts, ignore_index=True)


def per_ego(table: pd.DataFrame, at_fault: list[bool] | None = None,
            collided: list[bool] | None = None) -> pd.DataFrame:
    egos = table[["recording_id", "track_id"]].drop_duplicates().reset_index(drop=True)
    n = len(egos)
    return egos.assign(rollout=0, collision_ahead=at_fault or [False] * n,
                       collided=collided or at_fault or [False] * n)


def result(target: str, scheme: str, label: str, seed: int, run: dict[str, Any], *,
           fraction: float | None = None, vehicles: float = 0.0, km: float = 0.0,
           cumulants: str | None = None, one_step: dict[str, float] | None = None
           ) -> dict[str, Any]:
    """A run result as the runner writes it: ``run`` is evaluate_run's answer."""
    return {"run": {"target": target, "scheme": scheme, "cumulants": cumulants, "mode": None,
                    "fraction": fraction, "vehicles": None, "seed": seed, "agents": "log"},
            "label": label, "key": f"{label}/{fraction}/{seed}",
            "amount": {"fraction": fraction, "vehicles": vehicles, "km": km, "samples": 10},
            "metrics": run["metrics"], "ego_stats": run["ego_stats"]}


def evaluate(reference: pd.DataFrame, candidate: pd.DataFrame,
             target: TargetInfo = MULTI) -> dict[str, Any]:
    return evaluate_run(reference, candidate, per_ego(candidate), target=target, one_step=None)
