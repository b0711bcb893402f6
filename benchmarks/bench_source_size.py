"""Direct deployment on the source's own test split (SUMO germany -> germany) for growing amounts
of source data, against the calibrated IDM: where more source data stops helping.

    .venv/bin/python benchmarks/bench_source_size.py [--minutes 4] [--shares 0.25 0.5 1]
        [--epochs 2] [--egos 40] [--schema driving] [--selection loss|closed-loop]
        [--recovery none] [--cache out/bench-cache] [--seed 0] [--json]

SUMO's germany culture (``--minutes`` observed, seed 0; synthesised once into ``--cache``, the
experiments' culture cache) is split by vehicle as the experiments split it (70 / 10 / 20 ...:
test 30 %, validation 10 %, split seed 0). Per share of the training vehicles (nested: a smaller
share's vehicles are part of a larger one's; the same share of the validation vehicles), the
archetype (learned cumulants, ``--epochs``, its epoch chosen by ``--selection``, trained with
``--recovery``) is deployed directly, and IDM is calibrated on the same vehicles (on spacing,
as the experiments do; one-step where no car-following episode exists). Both drive the same
``--egos`` test egos (a seeded choice) in log replay; the figures are the experiments' metrics
(dlirl.experiments.metric_registry) against the logged drives: ADE (m), the speed
distribution's 1-Wasserstein distance (m/s), at-fault collisions per 100 km (and the count).
Beside them, the archetype's sensitivities (dlirl.train.copycat.sensitivities) on the test
samples.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench_car_following import best_epoch
from dlirl.data.dataset import Dataset
from dlirl.errors import DataFormatError
from dlirl.experiments.config import CultureSpec
from dlirl.experiments.metric_registry import TargetInfo, evaluate_run
from dlirl.experiments.runner import load_culture_data, prepare_culture, prepare_features
from dlirl.experiments.schemes import trainer_options
from dlirl.features.schema import SCHEMA_NAMES, FeatureSchema
from dlirl.features.splits import select_fraction
from dlirl.models.idm import calibrate_idm
from dlirl.models.policy import Policy
from dlirl.sim import simulate
from dlirl.sim.drives import drives_table, reference_drives
from dlirl.train import SELECTIONS, train_archetype
from dlirl.train.choices import RECOVERY_METHODS
from dlirl.train.copycat import sensitivities

FIGURES = ("ade", "wasserstein.vx", "at_fault_collisions_per_100km")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=4.0)
    ap.add_argument("--shares", type=float, nargs="+", default=[0.25, 0.5, 1.0])
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--egos", type=int, default=40)
    ap.add_argument("--schema", choices=SCHEMA_NAMES, default="driving")
    ap.add_argument("--selection", choices=SELECTIONS, default="loss")
    ap.add_argument("--recovery", choices=RECOVERY_METHODS, default="none")
    ap.add_argument("--cache", default="out/bench-cache")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    started = time.perf_counter()
    cache = Path(args.cache)
    schema = FeatureSchema.named(args.schema)
    spec = CultureSpec.model_validate({"preset": "germany", "minutes": args.minutes, "seed": 0})
    ds_path = prepare_culture(spec, cache)
    data = load_culture_data("germany", ds_path, prepare_features(
        ds_path, cache, schema=schema, split_seed=0, test_share=0.3), False)
    ds = Dataset.open(ds_path)
    test_keys = sorted(set(data.test.vehicle_keys().tolist()))
    rng = np.random.default_rng(args.seed)
    egos = sorted(rng.choice(test_keys, size=min(args.egos, len(test_keys)), replace=False).tolist())
    reference, replay = reference_drives(ds, egos, schema)
    lanes = max((max(len(rm.lane_boundaries) - 1, 1) for rm in ds.meta.recordings.values()),
                default=1)
    target = TargetInfo(name="germany", lanes=lanes, lateral=True)

    def drive(policy: Policy) -> dict[str, Any]:
        res = simulate(policy, ds, egos=egos, agents="log", progress=False)
        m = evaluate_run(reference, drives_table(res), res.per_ego, target=target,
                         one_step=None, reference_per_ego=replay.per_ego)["metrics"]
        return {**{k: m.get(k) for k in FIGURES},
                "at_fault": int(res.per_ego["collision_ahead"].sum()),
                "min_speed_mps": float(res.rollouts.tracks["vx"].min())}

    train_keys = data.train_keys()
    rows = []
    for share in sorted(args.shares):
        keys = select_fraction(train_keys, share, args.seed)
        train, val = data.subset(keys), data.val_share(share, args.seed)
        t0 = time.perf_counter()
        options = trainer_options({"selection": args.selection, "recovery": args.recovery},
                                  ds_path, val, longitudinal_only=False, seed=args.seed)
        arch = train_archetype(train, val, epochs=args.epochs, seed=args.seed, progress=False,
                               **options)
        t1 = time.perf_counter()
        try:
            idm = calibrate_idm(train, method="spacing")
        except DataFormatError:  # no leader followed long enough
            idm = calibrate_idm(train)
        t2 = time.perf_counter()
        rows.append({
            "share": share, "vehicles": len(keys), "samples": len(train),
            "km": float(sum(data.vehicle_km.get(k, 0.0) for k in keys)),
            "archetype": {**drive(arch.policy()),
                          "sensitivity": sensitivities(arch.policy(), data.test),
                          "epochs_run": len(arch.meta["history"]),
                          "chosen_epoch": best_epoch(arch.meta)},
            "idm": drive(idm), "train_s": t1 - t0, "idm_s": t2 - t1,
        })
    result = {"source": f"SUMO germany, {args.minutes:g} min, seed 0", "schema": args.schema,
              "selection": args.selection, "recovery": args.recovery, "epochs": args.epochs,
              "test_egos": len(egos), "train_vehicles": len(train_keys), "rows": rows,
              "wall_s": time.perf_counter() - started, "load_avg": os.getloadavg(),
              "cpus": os.cpu_count()}
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        print()
    else:
        print(_table(result))
    return 0


def _f(v: float | None, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def _table(r: dict[str, Any]) -> str:
    lines = [f"{r['source']}, schema {r['schema']}, selection {r['selection']}, recovery "
             f"{r['recovery']}, {r['epochs']} epochs, {r['test_egos']} test egos of germany's "
             f"test split, of {r['train_vehicles']} training vehicles",
             f"{'share':>6}{'veh':>5}{'km':>7} | {'ADE m':>7}{'W vx':>6}{'AF/100km':>9}{'AF':>4}"
             f" | IDM {'ADE m':>7}{'W vx':>6}{'AF/100km':>9}{'AF':>4}"
             f" | {'axp last':>9}{'axp all':>8}{'vx':>7}{'gap/2':>7}"]
    for row in r["rows"]:
        a, i, s = row["archetype"], row["idm"], row["archetype"]["sensitivity"]
        lines.append(
            f"{row['share']:>6.2f}{row['vehicles']:>5d}{row['km']:>7.1f} | "
            f"{_f(a['ade'], '.2f'):>7}{_f(a['wasserstein.vx'], '.2f'):>6}"
            f"{_f(a['at_fault_collisions_per_100km'], '.2f'):>9}{a['at_fault']:>4d} | "
            f"    {_f(i['ade'], '.2f'):>7}{_f(i['wasserstein.vx'], '.2f'):>6}"
            f"{_f(i['at_fault_collisions_per_100km'], '.2f'):>9}{i['at_fault']:>4d} | "
            f"{s['ax_prev_last']:>+9.3f}{s['ax_prev_all']:>+8.3f}{s['vx_all']:>+7.3f}"
            f"{s['gap_half']:>+7.3f}")
    lines.append(f"\nwall {r['wall_s']:.0f} s, load {r['load_avg']}")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
