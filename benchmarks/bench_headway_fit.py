"""How precisely can a closed-loop fit read tau from a few target vehicles? (issue 13)

    PYTHONPATH=src .venv/bin/python benchmarks/bench_headway_fit.py --work DIR [--draws 5]
        [--sizes 2 5 10] [--minutes 8] [--presets TOML ...] [--no-whole] [--json OUT.json]

bench_shift_oracle.py shows that the tau shift is attainable: an estimator that knew each drawn
germany-tau vehicle's own tau would move the headway probe by ~100 % of the truth's shift with
a null spread of 0.10-0.24 s. Every w-only recalibration measured moves it by a few percent,
and the spacing-calibrated IDM of the culture-shift benchmark (five parameters fitted on the
drawn vehicles) finds the shift on average but with a null spread 3-9 x the oracle's. This
script measures the estimator between the two: an IDM calibrated on all of germany's training
vehicles by spacing (the source), then **only its T refitted** on the drawn target vehicles'
car-following episodes, by the same spacing criterion (a bounded scalar search over
``BOUNDS["T"]``). Beside it the five-parameter spacing fit on the same vehicles (the runner's
``idm`` scheme, for reference).

Targets: germany's own (source) recording, germany-null (nothing to find) and germany-tau
(tau x 1.6), the culture-shift benchmark's cultures and draws (``select_vehicles(train keys,
n, draw)``, the runner's draw), plus ``--presets`` (e.g. shift files of germany at other SUMO
seeds: benchmarks/presets/), ``--minutes`` simulated minutes each (default 8, the
benchmark's), their datasets and features cached in ``--work`` as the experiment runner caches
them (``prepare_culture``, ``prepare_features``: a culture-shift ``--work`` folder can be
reused). The same fits on every training vehicle of each recording end the output
(``--no-whole`` skips them), beside each whole recording's own median time headway and mean
speed (every vehicle replayed, dlirl.sim.probes.log_statistics, as bench_shift_presets.py
measures them): how far two recordings of one culture differ, before any fit. The presets
with germany's drivers (germany-null and any other seed of germany) and with germany-tau's are
also pooled: the null spread and the tau move over all their draws. Per estimator, size and target: the headway probe (dlirl.sim.probes.headway, the mean
over the leaders it settles behind) of each draw's fitted IDM; "direct" is the source IDM's
probe. As in bench_culture_shift.py: moved = (fitted - direct) / (the truth's shift), the null
spread = RMS over the null draws of (fitted - direct), and the tau gap counts where
|direct - the target's truth| > 3 x that spread.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar

import bench_culture_shift as bcs
from dlirl.data.dataset import Dataset
from dlirl.experiments.runner import (
    CultureData,
    load_culture_data,
    prepare_culture,
    prepare_features,
)
from dlirl.experiments.schemes import scheme_idm
from dlirl.experiments.workspace import Workspace
from dlirl.features.schema import FeatureSchema
from dlirl.features.splits import select_vehicles
from dlirl.io import write_json
from dlirl.models.idm import BOUNDS, IDMPolicy, calibrate_idm, car_following_episodes, spacing_rmse
from dlirl.sim.drives import reference_drives
from dlirl.sim.probes import headway, log_statistics, preset_truth
from dlirl.synth.preset import load_preset

#: the source's own training vehicles ("own") tell a bias of few-vehicle fits from a
#: difference of the null culture's draw
TARGETS = {"own": "germany", "null": "germany-null", "tau": "germany-tau"}


def probe_headway(policy: IDMPolicy) -> tuple[float | None, int]:
    """The headway probe's summary (mean over the leaders followed) and how many it followed."""
    hw = [r["headway"] for r in headway(policy) if r["headway"] is not None]
    return (float(np.mean(hw)) if hw else None), len(hw)


def cultures(minutes: float, presets: list[str], work: Path) -> dict[str, CultureData]:
    """germany, germany-null, germany-tau and ``presets``, ``minutes`` each: their datasets and
    features as the culture-shift benchmark's experiment makes them (the same cache entries),
    without its archetype and reference drives, which this script does not use."""
    cfg = bcs.experiment(minutes, minutes, ["germany-null", "germany-tau", *presets], [1], 1)
    schema = FeatureSchema.named(cfg.train.feature_schema)
    cache = Workspace(work).cache.root
    out: dict[str, CultureData] = {}
    for spec in cfg.targets:  # germany is the first target (the source's own vehicles)
        ds = prepare_culture(spec, cache)
        feats = prepare_features(ds, cache, schema=schema, split_seed=cfg.split_seed,
                                 test_share=cfg.test_share)
        out[spec.name] = load_culture_data(spec.name, ds, feats, spec.longitudinal_only)
    return out


def recording_statistics(data: CultureData) -> dict[str, float | None]:
    """The whole recording's log statistics, every vehicle replayed as a rollout is measured."""
    ds = Dataset.open(data.dataset_path)
    keys = ds.tracks[["recording_id", "track_id"]].drop_duplicates()
    drives, _ = reference_drives(ds, list(keys.itertuples(index=False, name=None)))
    return log_statistics(drives)


def refit_t(source: IDMPolicy, samples: Any) -> IDMPolicy:
    """The source IDM with T alone refitted on ``samples``' car-following episodes by spacing
    RMSE; the source itself where they hold no episode."""
    ep = car_following_episodes(samples)
    if len(ep) == 0:
        return source
    lo, hi = BOUNDS["T"]
    fit = minimize_scalar(lambda t: spacing_rmse(ep, dataclasses.replace(source.params, T=t)),
                          bounds=(lo, hi), method="bounded", options={"xatol": 1e-3})
    params = dataclasses.replace(source.params, T=float(fit.x))
    return IDMPolicy(params, source.schema, {**source.meta, "calibration": "spacing, T only"})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="cache folder (reused)")
    ap.add_argument("--draws", type=int, default=5)
    ap.add_argument("--sizes", type=int, nargs="+", default=[2, 5, 10])
    ap.add_argument("--presets", nargs="*", default=[], metavar="TOML",
                    help="more target cultures (preset names or files), fitted and probed alike "
                         "(e.g. germany-tau at another SUMO seed: the tau shift paired with the "
                         "null by seed)")
    ap.add_argument("--minutes", type=float, default=8.0,
                    help="simulated minutes of every recording (default 8, the benchmark's)")
    ap.add_argument("--no-whole", action="store_true",
                    help="skip the fits on every training vehicle of each recording (the "
                         "same for any --sizes)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    wall0 = time.perf_counter()
    extra = {pr.name: pr for pr in map(load_preset, args.presets)}
    targets = {**TARGETS, **{name: name for name in extra}}
    data = cultures(args.minutes, args.presets, args.work)
    print(f"{len(data)} recordings of {args.minutes:g} min ready in "
          f"{time.perf_counter() - wall0:.0f} s", flush=True)
    truth = {t: preset_truth(load_preset(t)).probe_headway for t in ["germany", "germany-tau"]}
    shift = truth["germany-tau"] - truth["germany"]
    source = calibrate_idm(data["germany"].train, lateral=False, method="spacing")
    direct, _ = probe_headway(source)
    assert direct is not None, "the source IDM follows no probe leader"
    print(f"source IDM (spacing, {len(data['germany'].train)} samples): "
          f"{ {k: round(v, 3) for k, v in dataclasses.asdict(source.params).items() if k in BOUNDS} }, "
          f"headway probe {direct:.3f} s; truth germany {truth['germany']:.3f} -> "
          f"germany-tau {truth['germany-tau']:.3f} s", flush=True)

    # the recordings of germany's drivers other than the source (germany-null and any preset
    # with germany's truth), and of germany-tau's: their draws pooled give the null spread and
    # the tau move over more than one recording
    kin: dict[str, list[str]] = {"null": [], "tau": []}
    for key, target in targets.items():
        t = preset_truth(extra.get(target) or load_preset(target)).probe_headway
        if key != "own" and t == truth["germany"]:
            kin["null"].append(key)
        elif t == truth["germany-tau"]:
            kin["tau"].append(key)
    fits = {"T only": lambda s: refit_t(source, s),  # the runner's idm scheme beside it
            "5 parameters": lambda s: scheme_idm(s, lateral=False)}
    gap = direct - truth["germany-tau"]

    def summary(per: dict[str, list[dict[str, Any]]], nulls: list[str], taus: list[str]
                ) -> dict[str, Any]:
        """The null spread of the probe over the draws of the recordings ``nulls``, whether the
        tau gap counts against it, and the move of the draws of ``taus``."""
        null = [r["probe"] - direct for k in nulls for r in per[k] if r["probe"] is not None]
        moved = [(r["probe"] - direct) / shift for k in taus for r in per[k]
                 if r["probe"] is not None]
        spread = bcs.rms(null)  # None where no null draw settled
        return {"null_spread": spread,
                "counts": spread is not None and bool(abs(gap) > 3 * spread),
                "moved_mean": float(np.mean(moved)) if moved else None,
                "moved_sd": float(np.std(moved)) if moved else None}

    rows: list[dict[str, Any]] = []
    for n in sorted(args.sizes):
        for est, fit in fits.items():
            per: dict[str, list[dict[str, Any]]] = {}
            for key, target in targets.items():
                d = data[target]
                per[key] = []
                for draw in range(args.draws):
                    keys = select_vehicles(d.train_keys(), n, draw)  # the runner's draw
                    pol = fit(d.subset(keys))
                    hw, followed = probe_headway(pol)
                    per[key].append({"draw": draw, "T": pol.params.T, "probe": hw,
                                     "followed": followed})
            # germany-null and germany-tau alone, then every recording of their drivers pooled
            row = {"n": n, "estimator": est, "draws": per, "gap": gap,
                   **summary(per, ["null"], ["tau"]),
                   "pooled": {"null_recordings": kin["null"], "tau_recordings": kin["tau"],
                              **summary(per, kin["null"], kin["tau"])},
                   "T_mean": {k: float(np.mean([r["T"] for r in v])) for k, v in per.items()},
                   "probe_mean": {k: bcs.mean_sd([r["probe"] for r in v])[0]
                                  for k, v in per.items()},
                   "unsettled": sum(r["probe"] is None for k in per for r in per[k])}
            rows.append(row)
            print(f"n={n:2d} {est:12s} T / probe: " + ", ".join(
                f"{k} {row['T_mean'][k]:.2f} / {bcs.fmt(row['probe_mean'][k], '.2f')}" for k in per)
                + f" s | probe null spread {bcs.fmt(row['null_spread'])} s, tau moved "
                  f"{100 * row['moved_mean']:.0f} ± {100 * row['moved_sd']:.0f} % | gap {gap:.2f} "
                  f"(3 x spread {bcs.fmt(row['null_spread'] and 3 * row['null_spread'], '.2f')}) "
                  f"counts {row['counts']} | unsettled "
                  f"{row['unsettled']}", flush=True)
            pl = row["pooled"]
            print(f"      pooled over {len(kin['null'])} null / {len(kin['tau'])} tau recordings: "
                  f"null spread {bcs.fmt(pl['null_spread'])} s, tau moved "
                  f"{bcs.fmt(pl['moved_mean'] and 100 * pl['moved_mean'], '.0f')} ± "
                  f"{bcs.fmt(pl['moved_sd'] and 100 * pl['moved_sd'], '.0f')} %, counts "
                  f"{pl['counts']}", flush=True)
    # every training vehicle of each recording: the large-n limit, where only the recording
    # (its traffic and its drivers) is left to differ
    whole: dict[str, dict[str, Any]] = {}
    for key, target in ({} if args.no_whole else targets).items():
        log = recording_statistics(data[target])
        whole[key] = {"log": {k: log[k] for k in ("median_time_headway", "mean_speed")}}
        for est, fit in fits.items():
            pol = fit(data[target].train)
            hw, _ = probe_headway(pol)
            whole[key][est] = {"T": pol.params.T, "probe": hw}
        print(f"all {len(data[target].train_keys())} training vehicles of {key}: " + ", ".join(
            f"{est} T {whole[key][est]['T']:.2f} probe {bcs.fmt(whole[key][est]['probe'], '.2f')} s"
            for est in fits) + f" | whole log: median THW "
            f"{bcs.fmt(log['median_time_headway'])} s, mean speed {bcs.fmt(log['mean_speed'], '.2f')} m/s",
            flush=True)
    out = {"benchmark": "headway_fit", "minutes": args.minutes, "truth": truth,
           "direct_probe": direct, "whole": whole,
           "source_params": dataclasses.asdict(source.params), "rows": rows,
           "seconds": time.perf_counter() - wall0, "load": os.getloadavg()}
    print(f"wall {out['seconds']:.0f} s")
    if args.json is not None:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
