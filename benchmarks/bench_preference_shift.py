"""What w-only recalibration buys on SUMO cultures that differ only in driver preferences (issue 5).

    .venv/bin/python benchmarks/bench_preference_shift.py [--draws 5] [--json OUT.json]

A germany archetype (learned cumulants, 8 simulated minutes, seed 0, 8 epochs) is moved to four
16-minute targets (seed 1): germany itself (no shift), and germany with every driver type's
desired speed x 0.8 ("slower"), desired time headway x 1.6 ("longer headway") and all of
accel x 0.6, decel x 0.7, tau x 1.5, speedFactor x 0.8 ("calm"). For each target: the
one-step action error (RMSE of the (ax, ay) vector, m/s²) on its test split (30 % of its
vehicles) of direct deployment, of w recalibrated on 2 % of its training vehicles (``--draws``
seeded draws) without the prior (the paper's plain fit), with a fixed prior of 0.03 and with
the default cross-validated prior ("auto"), and of w recalibrated (auto) on all its training
vehicles. Accuracy, not speed: the figures do not depend on
the machine's load.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from dlirl.features.extract import extract_samples
from dlirl.features.samples import Samples
from dlirl.features.splits import make_split, select_fraction
from dlirl.io import write_json
from dlirl.synth import synthesize
from dlirl.synth.preset import load_preset, shift_preferences
from dlirl.train import one_step_error, recalibrate, train_archetype

SHIFTS: dict[str, dict[str, float]] = {
    "none": {},
    "slower": {"speedFactor": 0.8},
    "longer headway": {"tau": 1.6},
    "calm": {"accel": 0.6, "decel": 0.7, "tau": 1.5, "speedFactor": 0.8},
}
PRIORS: tuple[float | str, ...] = (0.0, 0.03, "auto")


def action_error(model: Any, samples: Samples) -> float:
    e = one_step_error(model, samples)
    return math.hypot(e["rmse_ax"], e["rmse_ay"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=5, help="seeded 2 %% draws per target")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()
    started = time.perf_counter()
    germany = load_preset("germany")
    source = extract_samples(synthesize(germany, 8, 0, progress=False))
    ss = make_split(source, test=0.2, val=0.1, seed=0)
    archetype = train_archetype(ss.samples(source, "train"), ss.samples(source, "val"),
                                epochs=8, seed=0, progress=False)
    rows = []
    for label, factors in SHIFTS.items():
        preset = shift_preferences(germany, factors, name="germany-shifted") if factors else germany
        target = extract_samples(synthesize(preset, 16, 1, progress=False))
        ts = make_split(target, test=0.3, val=0.1, seed=0)
        train, test = ts.samples(target, "train"), ts.samples(target, "test")
        keys = np.unique(train.vehicle_keys())
        draws = [train.select(np.isin(train.vehicle_keys(), select_fraction(keys, 0.02, seed)))
                 for seed in range(args.draws)]
        row: dict[str, Any] = {"shift": label, "factors": factors, "train_vehicles": len(keys),
                               "vehicles_2pct": len(np.unique(draws[0].vehicle_keys())),
                               "direct": action_error(archetype, test)}
        for prior in PRIORS:
            row[f"recal_2pct_prior_{prior}"] = [
                action_error(recalibrate(archetype, few, seed=seed, prior=prior), test)
                for seed, few in enumerate(draws)]
        row["recal_100pct"] = action_error(recalibrate(archetype, train, seed=0), test)
        rows.append(row)
        print(f"{label:15s} direct {row['direct']:.4f}  2 % ({row['vehicles_2pct']} vehicles): "
              + "  ".join(f"prior {p}: mean {np.mean(row[f'recal_2pct_prior_{p}']):.4f}, "
                          f"better than direct in "
                          f"{sum(e < row['direct'] for e in row[f'recal_2pct_prior_{p}'])}"
                          f"/{args.draws}" for p in PRIORS)
              + f"  100 %: {row['recal_100pct']:.4f}", flush=True)
    out = {"benchmark": "preference_shift", "metric": "one-step RMSE of (ax, ay), m/s²",
           "priors": list(PRIORS), "draws": args.draws, "targets": rows,
           "seconds": round(time.perf_counter() - started, 1)}
    if args.json:
        write_json(args.json, out)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
