"""Likelihood fit vs feature matching in closed loop, per amount of target data (issue 13).

    .venv/bin/python benchmarks/bench_feature_matching.py [--vehicles 2 5 10] [--draws 2]
        [--targets germany-speedfactor germany-tau usa] [--budget 32] [--directions 4]
        [--prior 0.02] [--json OUT.json] [--cache DIR]

A germany archetype (learned cumulants, ``--source-minutes`` simulated minutes of SUMO's
germany preset, seed 0, ``--epochs`` epochs, the small encoder) is moved to SUMO targets
(``--target-minutes``, seed 1; split by vehicle: 30 % test, 10 % validation). For each target,
amount (``--vehicles`` training vehicles, nested draws: draw d's first n of a seeded
permutation) and draw: w recalibrated by the likelihood (``recalibrate``, prior "auto", the
default), and by feature matching started from it (``recalibrate_closed_loop``,
``--budget`` simulations); beside them direct deployment and IDM calibrated (one-step, the
fast fit) on the same vehicles. Every model drives the same ``--test-egos`` test vehicles in
log replay, deterministic; the figures are the registry's closed-loop metrics
(dlirl.experiments.metric_registry) against their logged drives: ADE, W1 of vx, the shift's
own statistic, at-fault collisions per 100 km. Accuracy, not speed: the figures do not depend
on the machine's load; the CPU seconds of each fit are reported beside their wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dlirl.data.dataset import Dataset
from dlirl.experiments.metric_registry import TargetInfo, evaluate_run
from dlirl.features.extract import extract_samples
from dlirl.features.samples import Samples
from dlirl.features.splits import make_split
from dlirl.io import write_json
from dlirl.models.checkpoint import load_model
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.models.idm import calibrate_idm
from dlirl.sim import simulate
from dlirl.sim.drives import drives_table, reference_drives
from dlirl.synth import synthesize
from dlirl.synth.preset import load_preset
from dlirl.train import recalibrate, train_archetype
from dlirl.train.feature_matching import DEFAULT_PRIOR, recalibrate_closed_loop

#: The statistic each target's preference shift moves (metric_registry names).
SHIFT_STATISTIC = {"germany-speedfactor": "speed.mean_diff",
                   "germany-tau": "time_headway.median_diff",
                   "usa": "speed.mean_diff"}
METRICS = ("ade", "wasserstein.vx", "at_fault_collisions_per_100km")


def _dataset(name: str, minutes: float, seed: int, cache: Path) -> Dataset:
    path = cache / f"{name}-{minutes:g}min-s{seed}"
    if not path.is_dir():
        synthesize(load_preset(name), minutes, seed, progress=False).write(path)
    return Dataset.open(path)


def _archetype(args: argparse.Namespace) -> DlirlModel:
    path = args.cache / f"germany-archetype-{args.source_minutes:g}min-{args.epochs}ep"
    if path.is_dir():
        return load_model(path, kind="dlirl")  # type: ignore[return-value]
    source = extract_samples(_dataset("germany", args.source_minutes, 0, args.cache))
    ss = make_split(source, test=0.2, val=0.1, seed=0)
    model = train_archetype(ss.samples(source, "train"), ss.samples(source, "val"),
                            epochs=args.epochs, seed=0, config=DlirlConfig(encoder="small"),
                            progress=False)
    model.save(path)
    return model


def _drive(policy: Any, ds: Dataset, egos: list[str], reference: Any, replay: Any,
           info: TargetInfo, statistic: str) -> dict[str, float | None]:
    res = simulate(policy, ds, egos=egos, progress=False)
    m = evaluate_run(reference, drives_table(res), res.per_ego, target=info, one_step=None,
                     reference_per_ego=replay.per_ego)["metrics"]
    return {k: m.get(k) for k in (*METRICS, statistic)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", nargs="+", default=list(SHIFT_STATISTIC))
    ap.add_argument("--vehicles", nargs="+", type=int, default=[2, 5, 10])
    ap.add_argument("--draws", type=int, default=2)
    ap.add_argument("--budget", type=int, default=32, help="feature matching: simulations")
    ap.add_argument("--directions", type=int, default=4,
                    help="feature matching: search directions (24: every number of w)")
    ap.add_argument("--prior", type=float, default=DEFAULT_PRIOR,
                    help=f"feature matching: prior strength (default {DEFAULT_PRIOR})")
    ap.add_argument("--test-egos", type=int, default=30)
    ap.add_argument("--source-minutes", type=float, default=6.0)
    ap.add_argument("--target-minutes", type=float, default=6.0)
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/dlirl-bench-fm"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    args.cache.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    archetype = _archetype(args)
    rows = []
    for name in args.targets:
        statistic = SHIFT_STATISTIC.get(name, "speed.mean_diff")
        ds = _dataset(name, args.target_minutes, 1, args.cache)
        samples = extract_samples(ds, archetype.schema)
        split = make_split(samples, test=0.3, val=0.1, seed=0)
        train = split.samples(samples, "train")
        train_keys = np.unique(train.vehicle_keys())
        test_keys = sorted(split.keys("test"))
        rng = np.random.default_rng(0)
        egos = sorted(rng.choice(test_keys, min(args.test_egos, len(test_keys)),
                                 replace=False).tolist())
        reference, replay = reference_drives(ds, egos, archetype.schema)
        lanes = max(m.n_lanes for m in ds.meta.recordings.values())
        info = TargetInfo(name=name, lanes=lanes, lateral=True)

        def drive(policy: Any, info: TargetInfo = info, ds: Dataset = ds,
                  egos: list[str] = egos, reference: Any = reference, replay: Any = replay,
                  statistic: str = statistic) -> dict[str, float | None]:
            return _drive(policy, ds, egos, reference, replay, info, statistic)

        direct = drive(archetype.policy())
        print(f"{name}: {len(train_keys)} training vehicles, {len(egos)} test egos; direct "
              f"{direct}", flush=True)
        for draw in range(args.draws):
            order = np.random.default_rng([draw, 13]).permutation(train_keys)
            for n in args.vehicles:
                few_keys = sorted(order[:n].tolist())
                few: Samples = train.select(np.isin(train.vehicle_keys(), few_keys))
                t, c = time.perf_counter(), time.process_time()
                lik = recalibrate(archetype, few, seed=draw)
                lik_wall, lik_cpu = time.perf_counter() - t, time.process_time() - c
                t, c = time.perf_counter(), time.process_time()
                fm = recalibrate_closed_loop(archetype, ds, few_keys, samples=few, start=lik,
                                             seed=draw, budget=args.budget,
                                             directions=args.directions, prior=args.prior)
                fm_wall, fm_cpu = time.perf_counter() - t, time.process_time() - c
                idm = calibrate_idm(few)
                row = {"target": name, "vehicles": n, "draw": draw, "samples": len(few),
                       "direct": direct, "likelihood": drive(lik.policy()),
                       "feature_matching": drive(fm.policy()), "idm": drive(idm),
                       "fm_fit": {k: fm.meta["feature_matching"][k] for k in
                                  ("mismatch_start", "mismatch", "simulations", "step")},
                       "likelihood_s": {"wall": lik_wall, "cpu": lik_cpu},
                       "feature_matching_s": {"wall": fm_wall, "cpu": fm_cpu},
                       "load": os.getloadavg()[0]}
                rows.append(row)
                print(json.dumps(row), flush=True)
    out = {"benchmark": "feature_matching", "settings": {k: str(v) for k, v in vars(args).items()},
           "rows": rows, "seconds": round(time.perf_counter() - started, 1)}
    if args.json:
        write_json(args.json, out)
    print(json.dumps({"seconds": out["seconds"]}))


if __name__ == "__main__":
    main()
