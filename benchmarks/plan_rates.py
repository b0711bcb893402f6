"""Fit the per-stage rates behind ``dlirl experiment --plan`` from a finished experiment folder
(the demo's): ``OUT/runs/*/timing.json`` + ``result.json`` give each scheme's fit seconds (a
constant plus seconds per training sample, per sample-epoch for the localized LSTM), its
simulation and realism seconds per ego-step and its other seconds; ``OUT/timing.json`` (written
by the runner, in a fresh folder) gives the features and archetype rates and the metrics +
report seconds per run. Prints the table; ``--write`` stores it in
src/dlirl/experiments/plan_rates.json with the date and machine given.

    .venv/bin/python benchmarks/plan_rates.py demo-out --measured "2026-12-15 07:28 UTC" \
        --machine "the 2-core development machine" --write
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

RATES = Path(__file__).resolve().parents[1] / "src" / "dlirl" / "experiments" / "plan_rates.json"


def fit_runs(out: Path) -> dict[str, dict[str, float]]:
    cfg = json.loads((out / "config.json").read_text())
    k = cfg["metrics"]["realism_rollouts"]
    first_seed = cfg["seeds"][0]
    rows: dict[str, list[tuple[float, ...]]] = {}
    for res in sorted((out / "runs").glob("*/result.json")):
        doc = json.loads(res.read_text())
        t = json.loads((res.parent / "timing.json").read_text())
        n = doc["amount"]["samples"] * (cfg["train"]["localized_epochs"]
                                        if doc["run"]["scheme"] == "localized" else 1)
        rows.setdefault(doc["run"]["scheme"], []).append(
            (n, doc["sim_totals"]["ego_steps"], t["fit_s"], t["simulate_s"], t["realism_s"],
             t["run_wall_s"], doc["run"]["seed"] == first_seed))
    rates = {}
    for name, r in rows.items():
        a = np.array(r, dtype=float)
        n, steps, fit, sim, real, wall, first = a.T
        if np.ptp(n) > 0:  # seconds = base + per sample (least squares), neither below 0
            base, per = np.linalg.lstsq(np.c_[np.ones(len(n)), n], fit, rcond=None)[0]
        else:
            base, per = fit.mean(), 0.0
        f = first.astype(bool) & (real > 0)
        rates[name] = {
            "runs": len(a), "fit_s": round(max(float(base), 0.0), 4),
            "fit_s_per_sample": float(f"{max(float(per), 0.0):.4g}"),
            "simulate_s_per_ego_step": float(f"{sim.sum() / steps.sum():.4g}"),
            "realism_s_per_ego_step": float(f"{real[f].sum() / (k * steps[f].sum()):.4g}")
            if f.any() and k else 0.0,
            "other_s": round(float((wall - fit - sim - real).mean()), 4)}
    return rates


def fit_prepare(out: Path) -> dict[str, float]:
    """Rates of the stages before the runs, from OUT/timing.json (empty if it is missing)."""
    path = out / "timing.json"
    if not path.is_file():
        return {}
    import pyarrow.parquet as pq

    t = json.loads(path.read_text())
    arch = [s for s in t["stages"] if s["stage"] == "archetype"]
    if not arch:  # the archetypes came from the cache: a resumed folder times nothing useful
        print(f"{path}: not a fresh experiment (no archetype trained); stage rates kept")
        return {}
    encoder = json.loads((out / "config.json").read_text())["train"].get("encoder", "small")
    got: dict[str, float] = {"finish_s_per_run": round(t["finish_s"] / max(t["runs"], 1), 4)}
    got[f"archetype_sample_epochs_per_s.{encoder}"] = round(
        sum(s["samples"] * s["epochs"] for s in arch) / sum(s["s"] for s in arch))
    feats = [s for s in t["stages"] if s["stage"] == "features"]
    rows = 0
    for cult in (out / "cache" / "cultures").glob("*/tracks.parquet"):
        rows += pq.ParquetFile(cult).metadata.num_rows
    if feats and rows:
        got["features_rows_per_s"] = round(rows / sum(s["s"] for s in feats))
    return got


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="a finished experiment folder")
    ap.add_argument("--write", action="store_true", help="store in plan_rates.json")
    ap.add_argument("--measured", default=None, help="date and time of the experiment")
    ap.add_argument("--machine", default=None, help="the machine it ran on")
    args = ap.parse_args()
    table = json.loads(RATES.read_text())
    table["runs"] = fit_runs(args.out)
    for key, value in fit_prepare(args.out).items():
        head, _, sub = key.partition(".")
        if sub:
            table[head][sub] = value
        else:
            table[head] = value
    for key in ("measured", "machine"):
        if getattr(args, key):
            table[key] = getattr(args, key)
    text = json.dumps(table, indent=2) + "\n"
    if args.write:
        RATES.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
