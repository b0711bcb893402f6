"""Copycat sensitivities and closed-loop ADE per state schema and previous-action option.

Usage: .venv/bin/python benchmarks/bench_copycat.py [--minutes 4] [--epochs 4] [--egos 20]
           [--data germany,i80] [--models localized,archetype] [--schemas S,..] [--json OUT]

For each dataset (SUMO germany synthesised for ``--minutes``, seed 0; the built-in NGSIM I-80
lane 1), each state schema that fits it (germany: paper, driving; I-80, no lateral motion:
car-following, paper), each model (the localized LSTM at 100 % and the DLIRL archetype,
learned cumulants) and each previous-action option (plain, ax_prev dropout 0.5, ax_prev
removed), it trains on the train split (by vehicle, seed 0) for ``--epochs`` and prints:
the change of the mean predicted ax on the test samples when ax_prev gets -1 m/s² in the last
frame / in all frames, vx -1 m/s in all frames, the front gap halved (gap, headway and TTC
where closing); and the closed-loop ADE (m), at-fault collision rate and lowest speed (m/s) of
``--egos`` test egos driven deterministically in log replay (dlirl.sim.simulate). The
calibrated IDM (one-step fit on the same train split) is the reference row.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from dlirl.data.builtin import load_builtin
from dlirl.data.dataset import Dataset
from dlirl.features.extract import extract_samples
from dlirl.features.schema import FeatureSchema
from dlirl.features.splits import make_split
from dlirl.models.idm import calibrate_idm
from dlirl.sim import simulate
from dlirl.train.copycat import sensitivities
from dlirl.train.dlirl import train_archetype
from dlirl.train.localized import train_localized

SCHEMAS = {"germany": ("paper", "driving"), "i80": ("car-following", "paper")}
OPTIONS: dict[str, dict[str, Any]] = {
    "plain": {}, "dropout 0.5": {"ax_prev_dropout": 0.5}, "removed": {"drop_prev_action": True},
}


def load(name: str, minutes: float) -> Dataset:
    if name == "germany":
        from dlirl.synth import synthesize

        return synthesize("germany", minutes, 0, progress=False)
    return load_builtin("ngsim-i80-lane1")


def closed_loop(policy: Any, ds: Dataset, test_keys: list[str], egos: int) -> dict[str, float]:
    res = simulate(policy, ds, egos=egos, vehicles=test_keys, seed=0, progress=False)
    tr = res.rollouts.tracks
    return {"ade_m": float(res.totals["ade_mean"]),
            "at_fault": float(res.totals["at_fault_collision_rate"]),
            "min_vx": float(tr.loc[tr["simulated"], "vx"].min())}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--minutes", type=float, default=4.0)
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--egos", type=int, default=20)
    p.add_argument("--data", default="germany,i80")
    p.add_argument("--models", default="localized,archetype")
    p.add_argument("--schemas", default=None,
                   help="comma list of schemas to run where they fit the data (default all)")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    a = p.parse_args()
    rows: list[dict[str, Any]] = []
    head = (f"{'data':8} {'schema':14} {'model':10} {'option':12} {'ax_prev last':>12} "
            f"{'ax_prev all':>11} {'vx -1':>7} {'gap /2':>7} {'ADE m':>7} {'at-fault':>8} "
            f"{'min vx':>7} {'s':>5}")
    print(head)
    for name in a.data.split(","):
        ds = load(name, a.minutes)
        for sname in SCHEMAS[name]:
            if a.schemas and sname not in a.schemas.split(","):
                continue
            schema = FeatureSchema.named(sname)
            samples = extract_samples(ds, schema)
            split = make_split(samples, "vehicle", seed=0)
            train, val, test = (split.samples(samples, s) for s in ("train", "val", "test"))
            keys = split.keys("test")
            runs: list[tuple[str, str, Any, float]] = []
            if "vy" in schema.columns:  # the IDM policy reads vy (once per dataset suffices)
                t0 = time.perf_counter()
                idm = calibrate_idm(train, lateral="lane_offset" in schema.columns)
                runs.append(("IDM", "one-step fit", idm, time.perf_counter() - t0))
            for model in a.models.split(","):
                for opt, kw in OPTIONS.items():
                    t0 = time.perf_counter()
                    if model == "localized":
                        m = train_localized(train, val, epochs=a.epochs, seed=0, progress=False, **kw)
                    else:
                        m = train_archetype(train, val, epochs=a.epochs, seed=0, progress=False, **kw)
                    runs.append((model, opt, m.policy(), time.perf_counter() - t0))
            for model, opt, pol, secs in runs:
                sens = sensitivities(pol, test)
                cl = closed_loop(pol, ds, keys, a.egos)
                row = {"data": name, "schema": sname, "model": model, "option": opt,
                       "train_samples": len(train), "test_samples": len(test),
                       **sens, **cl, "train_s": secs}
                rows.append(row)
                print(f"{name:8} {sname:14} {model:10} {opt:12} {sens['ax_prev_last']:12.3f} "
                      f"{sens['ax_prev_all']:11.3f} {sens['vx_all']:7.3f} {sens['gap_half']:7.3f} "
                      f"{cl['ade_m']:7.1f} {cl['at_fault']:8.2f} {cl['min_vx']:7.1f} "
                      f"{secs:5.0f}", flush=True)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1, default=float)
    n = sum(1 for r in rows if np.isfinite(r["ade_m"]))
    print(f"{n} rows")


if __name__ == "__main__":
    main()
