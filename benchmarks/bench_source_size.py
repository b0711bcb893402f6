"""Direct deployment on the source's own test split (SUMO germany -> germany) for growing amounts
of source data, against the calibrated IDM: where more source data stops helping.

    .venv/bin/python benchmarks/bench_source_size.py [--minutes 4] [--shares 0.25 0.5 1]
        [--epochs N] [--egos 40] [--schema S] [--selection loss|closed-loop] [--recovery R]
        [--cache out/bench-cache] [--seed 0] [--out partial.json] [--json]

SUMO's germany culture (``--minutes`` observed, seed 0; synthesised once into ``--cache``, the
experiments' culture cache) is split by vehicle as the experiments split it (test 30 %,
validation 10 %, split seed 0). The training settings default to the demo's ``[train]`` table
(src/dlirl/experiments/configs/demo.toml: its archetype epochs, state, batch size and encoder;
selection by driving; the recovery method dlirl.train.choices.default_recovery picks for the
state), each overridable. Per share of the training vehicles (nested: a smaller share's
vehicles are part of a larger one's; the same share of the validation vehicles), the archetype
(learned cumulants) is deployed directly, and IDM is calibrated on the same vehicles twice: on
spacing, as the experiments do (started from the one-step fit and from the default guess, the
better kept; the one-step fit where no car-following episode exists), and on the one-step
error alone. All drive the same ``--egos`` test egos (a seeded choice) in log replay; the
figures are the experiments' metrics (dlirl.experiments.metric_registry) against the logged
drives: ADE (m), the speed distribution's 1-Wasserstein distance (m/s), at-fault collisions
per 100 km (and the count), with the experiments' 90 % intervals (dlirl.experiments.metrics:
a bootstrap over the test egos; the exact Poisson interval of the at-fault count) and the
paired interval of archetype minus IDM on the same resampled egos (negative: the archetype is
better). Beside them, the archetype's sensitivities (dlirl.train.copycat.sensitivities) on
the test samples. ``--out`` is rewritten (atomically) after every share, so a long run keeps
the shares it finished.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from bench_car_following import best_epoch
from dlirl.data.dataset import Dataset
from dlirl.errors import DataFormatError
from dlirl.experiments.commands import DEMO_CONFIG
from dlirl.experiments.config import CultureSpec, load_config
from dlirl.experiments.metric_registry import REGISTRY, TargetInfo, evaluate_run
from dlirl.experiments.metrics import Bootstrap, GroupKey
from dlirl.experiments.runner import load_culture_data, prepare_culture, prepare_features
from dlirl.experiments.schemes import trainer_options
from dlirl.features.schema import SCHEMA_NAMES, FeatureSchema
from dlirl.features.splits import select_fraction
from dlirl.io import write_json
from dlirl.models.dlirl import DlirlConfig
from dlirl.models.idm import calibrate_idm
from dlirl.models.policy import Policy
from dlirl.sim import simulate
from dlirl.sim.drives import drives_table, reference_drives
from dlirl.train import SELECTIONS, train_archetype
from dlirl.train.choices import RECOVERY_METHODS, default_recovery
from dlirl.train.copycat import sensitivities

FIGURES = ("ade", "wasserstein.vx", "at_fault_collisions_per_100km")
MODELS = ("archetype", "idm", "idm_one_step")  # idm: the experiments' (spacing) calibration
BOOTSTRAP, CONFIDENCE = 1000, 0.9  # the experiments' [metrics] defaults


def demo_train() -> Any:
    """The demo config's [train] table (validated, with its defaults)."""
    with resources.as_file(resources.files("dlirl.experiments") / "configs" / DEMO_CONFIG) as p:
        return load_config(Path(p), check_paths=False).train


def _finite(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def _pair(v: tuple[float, float] | None) -> list[float | None] | None:
    return None if v is None else [_finite(v[0]), _finite(v[1])]


def with_intervals(runs: dict[str, dict[str, Any]], share: float,
                   previous: tuple[float, dict[str, Any]] | None) -> dict[str, dict[str, Any]]:
    """Per model: each figure's 90 % interval; for every model but the archetype, the paired
    interval and verdict of archetype minus it; for the archetype, the same against the
    archetype of the ``previous`` (share, run) (the experiments' Bootstrap: the same resampled
    egos for every run, so the differences are paired)."""
    def result(label: str, f: float, r: dict[str, Any]) -> dict[str, Any]:
        return {"run": {"target": "germany", "seed": 0, "fraction": f}, "label": label,
                "metrics": r["metrics"], "ego_stats": r["ego_stats"]}

    results = [result(name, share, r) for name, r in runs.items()]
    if previous is not None:
        results.append(result("archetype", previous[0], previous[1]))
    boot = Bootstrap(results, n=BOOTSTRAP, confidence=CONFIDENCE)
    arch = ("germany", "archetype", f"f={share:g}")
    out: dict[str, dict[str, Any]] = {}
    for name in runs:
        key = ("germany", name, f"f={share:g}")
        out[name] = {"interval": {m: _pair(boot.interval(key, REGISTRY[m])) for m in FIGURES}}
        ref: GroupKey | None = key
        if name == "archetype":
            ref = None if previous is None else ("germany", "archetype", f"f={previous[0]:g}")
        if ref is not None:
            tag = "minus_previous_share" if name == "archetype" else "archetype_minus"
            out[name][tag] = {m: _pair(boot.paired(arch, ref, REGISTRY[m])) for m in FIGURES}
            out[name][f"{tag}_verdict"] = {m: boot.verdict(arch, ref, REGISTRY[m])
                                           for m in FIGURES}
    return out


def main() -> int:
    train_cfg = demo_train()
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=4.0)
    ap.add_argument("--shares", type=float, nargs="+", default=[0.25, 0.5, 1.0])
    ap.add_argument("--epochs", type=int, default=train_cfg.archetype_epochs)
    ap.add_argument("--egos", type=int, default=40)
    ap.add_argument("--schema", choices=SCHEMA_NAMES, default=train_cfg.feature_schema)
    ap.add_argument("--selection", choices=SELECTIONS, default=train_cfg.selection)
    ap.add_argument("--recovery", choices=RECOVERY_METHODS, default=None,
                    help="default: the state's (dlirl.train.choices.default_recovery)")
    ap.add_argument("--cache", default="out/bench-cache")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="JSON rewritten after every share")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    started = time.perf_counter()
    cache = Path(args.cache)
    schema = FeatureSchema.named(args.schema)
    recovery = args.recovery or default_recovery(schema.columns)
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
    prep_s = time.perf_counter() - started

    def drive(policy: Policy) -> dict[str, Any]:
        res = simulate(policy, ds, egos=egos, agents="log", progress=False)
        run = evaluate_run(reference, drives_table(res), res.per_ego, target=target,
                           one_step=None, reference_per_ego=replay.per_ego)
        return {"metrics": {k: run["metrics"].get(k) for k in FIGURES},
                "ego_stats": run["ego_stats"],
                "at_fault": int(res.per_ego["collision_ahead"].sum()),
                "min_speed_mps": float(res.rollouts.tracks["vx"].min())}

    train_keys = data.train_keys()
    result: dict[str, Any] = {
        "source": f"SUMO germany, {args.minutes:g} min, synthesis seed 0", "schema": args.schema,
        "selection": args.selection, "recovery": recovery, "epochs": args.epochs,
        "seed": args.seed, "test_egos": len(egos), "train_vehicles": len(train_keys),
        "prep_s": prep_s, "rows": []}
    previous: tuple[float, dict[str, Any]] | None = None  # the archetype of the last share
    for share in sorted(args.shares):
        keys = select_fraction(train_keys, share, args.seed)
        train, val = data.subset(keys), data.val_share(share, args.seed)
        t0 = time.perf_counter()
        options = trainer_options({"selection": args.selection, "recovery": recovery},
                                  ds_path, val, longitudinal_only=False, seed=args.seed)
        arch = train_archetype(train, val, epochs=args.epochs, batch_size=train_cfg.batch_size,
                               config=DlirlConfig(encoder=train_cfg.encoder), seed=args.seed,
                               progress=False, **options)
        t1 = time.perf_counter()
        try:
            idm = calibrate_idm(train, method="spacing")
        except DataFormatError:  # no leader followed long enough
            idm = calibrate_idm(train)
        t2 = time.perf_counter()
        runs = {"archetype": drive(arch.policy()), "idm": drive(idm),
                "idm_one_step": drive(calibrate_idm(train))}
        ivs = with_intervals(runs, share, previous)
        previous = (share, runs["archetype"])
        models = {name: {**{k: v for k, v in r.items() if k != "ego_stats"}, **ivs[name]}
                  for name, r in runs.items()}
        models["archetype"].update(sensitivity=sensitivities(arch.policy(), data.test),
                                   epochs_run=len(arch.meta["history"]),
                                   chosen_epoch=best_epoch(arch.meta))
        result["rows"].append({
            "share": share, "vehicles": len(keys), "samples": len(train),
            "km": float(sum(data.vehicle_km.get(k, 0.0) for k in keys)),
            **models, "idm_calibration": idm.meta["calibration"],
            "train_s": t1 - t0, "idm_s": t2 - t1, "share_s": time.perf_counter() - t0,
            "load_avg": os.getloadavg()})
        result["wall_s"] = time.perf_counter() - started
        if args.out:
            write_json(args.out, result)
    result.update(load_avg=os.getloadavg(), cpus=os.cpu_count())
    if args.out:
        write_json(args.out, result)
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        print()
    else:
        print(_table(result))
    return 0


def _f(v: float | None, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def _iv(m: dict[str, Any], key: str, spec: str) -> str:
    """'value [lo, hi]' of one figure."""
    iv = m["interval"].get(key)
    tail = "" if iv is None else f" [{_f(iv[0], spec)}, {_f(iv[1], spec)}]"
    return _f(m["metrics"][key], spec) + tail


def _table(r: dict[str, Any]) -> str:
    lines = [f"{r['source']}, schema {r['schema']}, selection {r['selection']}, recovery "
             f"{r['recovery']}, {r['epochs']} epochs, seed {r['seed']}, {r['test_egos']} test "
             f"egos of germany's test split, of {r['train_vehicles']} training vehicles; "
             f"90 % intervals"]
    for row in r["rows"]:
        lines.append(f"\nshare {row['share']:g}: {row['vehicles']} vehicles, {row['km']:.1f} km, "
                     f"{row['samples']} samples; archetype epoch {row['archetype']['chosen_epoch']}"
                     f" of {row['archetype']['epochs_run']}, train {row['train_s']:.0f} s")
        for name in MODELS:
            m = row[name]
            lines.append(f"  {name:<13} ADE {_iv(m, 'ade', '.2f'):<22} W vx "
                         f"{_iv(m, 'wasserstein.vx', '.2f'):<20} AF/100km "
                         f"{_iv(m, 'at_fault_collisions_per_100km', '.1f'):<20} AF {m['at_fault']}")
            tag = "minus_previous_share" if name == "archetype" else "archetype_minus"
            what = "archetype - the previous share's" if name == "archetype" else (
                f"archetype - {name}")
            for key in FIGURES if tag in m else ():
                d = m[tag][key]
                if d is not None:
                    lines.append(f"    {what} {key}: [{_f(d[0], '+.2f')}, "
                                 f"{_f(d[1], '+.2f')}] {m[tag + '_verdict'][key]}")
        s = row["archetype"]["sensitivity"]
        lines.append(f"  sensitivity ax_prev last {s['ax_prev_last']:+.3f} all "
                     f"{s['ax_prev_all']:+.3f} vx {s['vx_all']:+.3f} gap/2 {s['gap_half']:+.3f}")
    lines.append(f"\nwall {r['wall_s']:.0f} s, load {r['load_avg']}")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
