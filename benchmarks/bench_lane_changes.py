"""Lane changes per km of the germany archetype on its own source (issue 13, docs/models.md
"Lane-change starts"): the expected-action archetype against the hazard decision.

    .venv/bin/python benchmarks/bench_lane_changes.py --work DIR [--train-seeds 0 1 2]
        [--sim-seeds 0 1 2 3 4] [--log-seeds 0 1 2 3 4] [--json OUT.json]

Per training seed, the culture-shift benchmark's archetype (bench_culture_shift.experiment: the
demo's [train] settings, germany 8 min) is trained twice through the experiment runner, with
``[train] lane_changes`` "expected" and "hazard" (the same weights: the hazard only adds the
scale, fitted in closed loop on the training vehicles), and both drive germany's 40 test egos
in closed loop (logged other vehicles) once per simulator seed (the hazard's draws; the
expected action ignores it). Per model and seed: lane changes per km, ADE, W1 vx and at-fault
collisions per 100 km (as the runner measures a run), and the probes. The log's lane changes
per km are measured on the same 40 test egos of germany drawn with each SUMO seed of
``--log-seeds``: their spread is the seed spread. The cache is ``--work`` (the culture-shift
benchmark's can be shared).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_culture_shift import DEMO, EGOS
from dlirl.experiments.config import parse_config
from dlirl.experiments.runner import Context, prepare, tuple_key
from dlirl.io import write_json
from dlirl.sim.probes import log_statistics

MODES = ("expected", "hazard")


def config(seed: int, lane_changes: str, log_seeds: list[int] | None = None) -> Any:
    """The culture-shift experiment with the archetype's seed and lateral decision; with
    ``log_seeds``, germany drawn with those SUMO seeds as extra targets."""
    demo = tomllib.loads(DEMO.read_text())
    train = dict(demo["train"])
    if lane_changes != "expected":
        train["lane_changes"] = lane_changes
    if seed:
        train["archetype_seed"] = seed
    targets = [{"preset": "germany", "minutes": 8.0}] + [
        {"preset": "germany", "minutes": 8.0, "seed": s, "name": f"germany-seed{s}"}
        for s in (log_seeds or []) if s != 0]
    return parse_config({
        "name": "lane-changes", "seeds": [0], "test_share": demo["test_share"],
        "source": {"preset": "germany", "minutes": 8.0}, "targets": targets,
        "schemes": {"replay": True, "constant_velocity": False, "direct": True,
                    "cross_cultural": [], "cumulants": ["learned"], "localized": [1.0],
                    "idm": [], "ablations": [], "vehicles": [2]},
        "train": train, "sim": {"egos": EGOS, "agents": "log"},
        "metrics": {"realism_rollouts": 0}})


def drive(model_dir: Path, ctx: Context, seed: int) -> dict[str, Any]:
    """The closed-loop figures of the saved model on germany's test egos at simulator ``seed``."""
    from dlirl.data.dataset import Dataset
    from dlirl.experiments.metric_registry import TargetInfo, evaluate_run
    from dlirl.models.checkpoint import load_policy
    from dlirl.sim import simulate
    from dlirl.sim.drives import drives_table
    from dlirl.torchdevice import single_thread

    ref = ctx.ws.cache.reference("germany")
    with single_thread():
        res = simulate(load_policy(model_dir), Dataset.open(ctx.cultures["germany"][0]),
                       egos=[tuple_key(k) for k in ctx.egos["germany"]], agents="log",
                       seed=seed, progress=False)
        ev = evaluate_run(pd.read_parquet(ref.drives), drives_table(res), res.per_ego,
                          target=TargetInfo(**ctx.targets["germany"]), one_step=None,
                          reference_per_ego=pd.read_parquet(ref.per_ego))
    m = ev["metrics"]
    return {"seed": seed,
            "lane_changes_per_km": log_statistics(drives_table(res))["lane_changes_per_km"],
            "ade": m.get("ade"), "w1_vx": m.get("wasserstein.vx"),
            "at_fault_per_100km": m.get("at_fault_collisions_per_100km")}


def probes(model_dir: Path) -> dict[str, float | None]:
    from dlirl.models.checkpoint import load_policy
    from dlirl.sim.probes import probe
    from dlirl.torchdevice import single_thread

    with single_thread():
        p = probe(load_policy(model_dir)).to_json()
    return {"free_road_mean": float(np.mean([r["speed"] for r in p["free_road"]])),
            "time_headway": p.get("time_headway")}


def mean_sd(xs: list[float | None]) -> str:
    v = np.array([x for x in xs if x is not None], np.float64)
    if not v.size:
        return "n/a"
    return f"{v.mean():.3f} ± {v.std(ddof=1) if v.size > 1 else 0.0:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="cache folder (reused)")
    ap.add_argument("--train-seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--sim-seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--log-seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    wall0, cpu0 = time.perf_counter(), time.process_time()
    ctx = prepare(config(0, "expected", args.log_seeds), args.work, progress=False)
    logs = {s: log_statistics(pd.read_parquet(ctx.ws.cache.reference(
        "germany" if s == 0 else f"germany-seed{s}").drives))["lane_changes_per_km"]
        for s in args.log_seeds}
    out: dict[str, Any] = {"log_lane_changes_per_km": logs, "models": []}
    print(f"log lane changes per km by SUMO seed: {logs}; mean ± sd {mean_sd(list(logs.values()))}",
          flush=True)
    for seed in args.train_seeds:
        for mode in MODES:
            c = prepare(config(seed, mode), args.work, progress=False)
            path = Path(c.archetypes["learned"])
            scale = json.loads((path / "model.json").read_text())["config"].get("lane_change_scale")
            runs = [drive(path, c, s) for s in (args.sim_seeds if mode == "hazard"
                                                else args.sim_seeds[:1])]
            row = {"train_seed": seed, "lane_changes": mode, "scale": scale, "runs": runs,
                   "probes": probes(path)}
            out["models"].append(row)
            print(f"seed {seed} {mode:8s} c={scale} | " + " | ".join(
                f"{k} {mean_sd([r[k] for r in runs])}"
                for k in ("lane_changes_per_km", "ade", "w1_vx", "at_fault_per_100km"))
                + f" | probes {row['probes']}", flush=True)
    out["seconds"] = {"wall": time.perf_counter() - wall0, "cpu": time.process_time() - cpu0,
                      "load": os.getloadavg()[0]}
    if args.json:
        write_json(args.json, out)
    print(json.dumps(out["seconds"]))


if __name__ == "__main__":
    main()
