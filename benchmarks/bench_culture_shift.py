"""The culture-shift benchmark: SUMO cultures whose truth is known (docs/cultures.md).

    .venv/bin/python benchmarks/bench_culture_shift.py --work DIR [--draws 5] [--sizes 2 5 10]
        [--shifts null speedfactor tau accel lcspeedgain swap] [--source-minutes 8]
        [--lane-changes expected|hazard] [--groups none|driver_type]
        [--cumulants learned|state|rollout|idm] [--json OUT.json]

A germany archetype, trained with the demo's [train] settings (src/dlirl/experiments/configs/
demo.toml: schema, recovery, selection, epochs) on germany (``--source-minutes``, seed 0), is
deployed in closed loop (40 test egos per target, logged other vehicles) on:

* germany itself (its own test vehicles): the faithfulness check. Its probes against the truth
  the preset sets (the cars' desired speed and tau weighted by the driver mix, and the headway
  the probe should read of such IDM drivers) and its rollouts' statistics against the log's,
  with the seed spread of the logs (germany vs germany-null, the same culture drawn anew);
* germany-null and germany with one preference changed (the presets germany-speedfactor, -tau,
  -accel, -lcspeedgain), and usa and china (``swap``: w recalibrated on china driven on usa and
  the reverse, the control that w carries the culture).

Per target, size (2, 5, 10 training vehicles) and draw (seeded): direct deployment, w-only
likelihood recalibration (the runner's "cross" scheme, prior as the demo: auto) and the
calibrated IDM fitted on the same vehicles. Per cell: the shift's statistic (rollout - target
log, both measured by dlirl.sim.probes.log_statistics), the gap recovered = (direct - recalibrated) / (direct - log),
the probe where the issue names one (moved = (recalibrated - direct) / (the truth's shift)),
the headline metrics (ADE, W1 vx, at-fault collisions), and whether the shift counts (its log
moved by more than 3 x the null seed spread). Everything is cached in ``--work``: the
experiment runner's cache (cultures, features, archetype, references, one folder per run) and
the probes, so a second run with more draws or sizes only does the new cells.

``--groups driver_type`` trains the archetype with one w per germany driver type ([train]
groups; it acts with GPI over them, recalibration starts from their mean) and adds, to the
faithfulness check, each group's w alone and the groups' mean w: their probes beside the
type's truth and their closed loop on germany's test egos (BENCHMARKS.md, "One w per driver
type").

``--cumulants`` picks the archetype's cumulant mode (default learned, the demo's): with
``rollout`` (Ψ computed by a rollout of the ego dynamics, dlirl.models.rollout) or ``idm`` (Ψ =
the action times the IDM's terms, dlirl.models.idm_cumulants) the figures also
hold the quantities derived from w (preferred speed and headway, w's scale) of the archetype and
of every recalibrated w, beside the preset's truth.

``--fm`` adds the feature-matching recalibration in closed loop (``FM_MODULE``, started from
each draw's likelihood fit) where that module exists; without it the column is left out and
the JSON says so (``feature_matching``: false).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import time
import tomllib
from pathlib import Path
from typing import Any, get_args

import numpy as np
import pandas as pd

from dlirl.experiments.config import Cumulants, ExperimentConfig, parse_config
from dlirl.experiments.runner import (
    CODE_VERSION,
    Context,
    RunSpec,
    content_hash,
    execute_run,
    prepare,
    run_key,
    tuple_key,
)
from dlirl.io import read_json, write_json
from dlirl.sim.probes import ProbeReport, log_statistics, preset_truth, probe
from dlirl.synth.preset import load_preset

DEMO = Path(__file__).resolve().parents[1] / "src/dlirl/experiments/configs/demo.toml"
#: shift name -> (target preset, the statistic it should move, the probe the issue names,
#: the known direction of both: the presets' comments say what each should move and which way)
SHIFTS: dict[str, tuple[str, str, str | None, float]] = {
    "null": ("germany-null", "all", None, 0.0),
    "speedfactor": ("germany-speedfactor", "mean_speed", "free_road_mean", -1.0),
    "tau": ("germany-tau", "median_time_headway", "time_headway", 1.0),
    "accel": ("germany-accel", "std_ax", None, -1.0),
    "lcspeedgain": ("germany-lcspeedgain", "lane_changes_per_km", None, -1.0),
}
SWAP = ("usa", "china")
#: the statistics of log_statistics, measured alike on the log and on every rollout
STATS = ("mean_speed", "median_time_headway", "std_ax", "lane_changes_per_km")
#: probe summary -> the PresetTruth field it reads. ``free_road_mean`` is the mean of the
#: free-road runs' settled speeds: ProbeReport.free_road_speed is None for a driver whose
#: settled speed depends on its start speed (as the archetype's does), and moved or not, the
#: mean shows where its speeds went
PROBE_TRUTH = {"free_road_mean": "desired_speed", "time_headway": "probe_headway"}
HEADLINE = ("ade", "wasserstein.vx", "at_fault_collisions_per_100km_abs_diff")
#: more of the registry's metrics in the faithfulness rows
EXTRA = ("at_fault_collisions_per_100km",)
FM_MODULE = "dlirl.train.feature_matching"
#: the archetype's cumulant mode, set by --cumulants (the demo's "learned" by default)
CUMULANTS = "learned"
EGOS = 40


def experiment(source_minutes: float, target_minutes: float, targets: list[str],
               sizes: list[int], draws: int, lane_changes: str = "expected",
               groups: str = "none") -> ExperimentConfig:
    """The experiment the benchmark runs: the demo's train settings and test share, the source
    also a target (its own test vehicles), no realism rollouts (not read here);
    ``lane_changes`` the archetype's lateral decision ([train] lane_changes), ``groups`` its
    culture vectors ([train] groups: "driver_type" = one w per germany driver type)."""
    demo = tomllib.loads(DEMO.read_text())
    if lane_changes != "expected":
        demo["train"] = {**demo["train"], "lane_changes": lane_changes}
    if groups != "none":
        demo["train"] = {**demo["train"], "groups": groups}
    return parse_config({
        "name": "culture-shift", "seeds": list(range(draws)), "test_share": demo["test_share"],
        "source": {"preset": "germany", "minutes": float(source_minutes)},
        "targets": [{"preset": "germany", "minutes": float(source_minutes)}]
        + [{"preset": t, "minutes": float(target_minutes)} for t in targets],
        "schemes": {"replay": True, "constant_velocity": False, "direct": True,
                    "cross_cultural": [], "cumulants": [CUMULANTS], "localized": [1.0],
                    "idm": [], "ablations": [], "vehicles": sorted(sizes)},
        "train": demo["train"], "sim": {"egos": EGOS, "agents": "log"},
        "metrics": {"realism_rollouts": 0}})


def spec(target: str, scheme: str, vehicles: int | None = None, seed: int = 0) -> RunSpec:
    cum = CUMULANTS if scheme in ("direct", "cross") else None
    return RunSpec(target, scheme, cum, "w" if scheme == "cross" else None, None, vehicles, seed)


def run(s: RunSpec, ctx: Context) -> dict[str, Any]:
    """A run's result.json (run now, or read from the runner's cache), with ``stats``: the
    log_statistics of its rollouts."""
    doc = execute_run(s, ctx).to_json()
    doc["stats"] = log_statistics(pd.read_parquet(ctx.ws.run(doc["key"]).tracks))
    return doc


def diff(stats: dict[str, float | None], log: dict[str, float | None], k: str) -> float | None:
    """rollout - log of statistic ``k`` (None where either has none)."""
    a, b = stats[k], log[k]
    return None if a is None or b is None else a - b


def probe_of(model_dir: Path, work: Path) -> dict[str, Any]:
    """The probes of a saved model, cached under WORK/probes by the model folder's name."""
    from dlirl.models.checkpoint import load_policy
    from dlirl.torchdevice import single_thread

    path = work / "probes" / f"{content_hash([str(model_dir), CODE_VERSION])}.json"
    if path.is_file():
        doc = read_json(path, what="probe")
    else:
        with single_thread():
            doc = probe(load_policy(model_dir)).to_json()
        write_json(path, doc)
    return {**doc, "free_road_mean": float(np.mean([r["speed"] for r in doc["free_road"]]))}


def group_models(archetype: Path, work: Path) -> dict[str, Path]:
    """A grouped archetype's single-w copies (dlirl.train.dlirl.single_w), saved under
    WORK/groups/<archetype folder>: one per driver group (its name) and ``mean`` (the groups'
    mean w, where recalibration starts); empty for an archetype with one w."""
    from dlirl.experiments.workspace import is_model
    from dlirl.models.checkpoint import load_model
    from dlirl.train.dlirl import single_w

    model = load_model(archetype, kind="dlirl")
    if model.config.n_groups == 1:
        return {}
    groups = model.meta.get("groups", {}).get("names") or [
        f"group {k}" for k in range(model.config.n_groups)]  # trained outside the runner
    names = [*groups, "mean"]
    out = {n: work / "groups" / archetype.name / n for n in names}
    for g, n in enumerate(names):
        if not is_model(out[n]):
            single_w(model, None if n == "mean" else g).save(out[n])
    return out


def group_truth(preset_name: str) -> dict[str, dict[str, float]]:
    """preset_truth of each driver type of a preset alone (its cars' desired speed, tau and
    the headway the probe should read of them)."""
    from dataclasses import replace

    pr = load_preset(preset_name)
    return {d.name: preset_truth(replace(pr, drivers=(d,))).to_json() for d in pr.drivers}


def groups_section(archetype: Path, own: dict[str, Any], ctx: Context, work: Path
                   ) -> dict[str, Any] | None:
    """Per driver group of a grouped archetype, its w alone (and the groups' mean w, and GPI
    over them: the archetype as deployed): the probes beside the type's truth, and the
    closed-loop statistics and headline metrics on germany's test egos."""
    models = group_models(archetype, work)
    if not models:
        return None
    truth = group_truth("germany")
    rows: dict[str, Any] = {}
    for name, m in models.items():
        p = probe_of(m, work)
        cl = swap_run(m, "germany", ctx, 0, work)
        rows[name] = {"probes": {k: p[k] for k in PROBE_TRUTH},
                      "free_road": [r["speed"] for r in p["free_road"]],
                      "truth": truth.get(name), "stats": cl["stats"],
                      "headline": {k: cl["metrics"].get(k) for k in (*HEADLINE, *EXTRA)}}
    p = probe_of(archetype, work)
    rows["gpi"] = {"probes": {k: p[k] for k in PROBE_TRUTH},
                   "free_road": [r["speed"] for r in p["free_road"]], "truth": None,
                   "stats": own["stats"],
                   "headline": {k: own["metrics"].get(k) for k in (*HEADLINE, *EXTRA)}}
    return rows


def swap_run(model_dir: Path, target: str, ctx: Context, seed: int, work: Path
             ) -> dict[str, Any]:
    """The metrics of a saved model driven on ``target``'s test egos (cached under WORK/swap),
    measured as the runner measures a run."""
    from dlirl.data.dataset import Dataset
    from dlirl.experiments.metric_registry import TargetInfo, evaluate_run
    from dlirl.models.checkpoint import load_policy
    from dlirl.sim import simulate
    from dlirl.sim.drives import drives_table
    from dlirl.torchdevice import single_thread

    path = work / "swap" / f"{content_hash([str(model_dir), target, CODE_VERSION])}.json"
    if path.is_file():
        return read_json(path, what="swap run")
    ref = ctx.ws.cache.reference(target)
    with single_thread():
        res = simulate(load_policy(model_dir), Dataset.open(ctx.cultures[target][0]),
                       egos=[tuple_key(k) for k in ctx.egos[target]], agents="log", seed=seed,
                       progress=False)
        ev = evaluate_run(pd.read_parquet(ref.drives), drives_table(res), res.per_ego,
                          target=TargetInfo(**ctx.targets[target]), one_step=None,
                          reference_per_ego=pd.read_parquet(ref.per_ego))
    doc = {"metrics": ev["metrics"], "stats": log_statistics(drives_table(res))}
    write_json(path, doc)
    return doc


def fm_model(ctx: Context, target: str, n: int, draw: int, work: Path) -> Path:
    """The feature-matching recalibration (FM_MODULE) of the archetype on the draw's training
    vehicles, started from that draw's likelihood fit; cached under WORK/fm."""
    from dlirl.experiments.runner import load_culture_data
    from dlirl.features.splits import select_vehicles
    from dlirl.models.checkpoint import load_model

    spec_ = importlib.util.find_spec(FM_MODULE)
    assert spec_ is not None and spec_.origin is not None
    code = Path(spec_.origin).read_text()  # a changed fit is a new cache entry
    path = work / "fm" / content_hash([target, n, draw, ctx.archetypes[CUMULANTS],
                                       CODE_VERSION, code]) / "model"
    if path.is_dir():
        return path
    ds_path, feat_path, lon_only = ctx.cultures[target]
    data = load_culture_data(target, Path(ds_path), Path(feat_path), lon_only)
    keys = select_vehicles(data.train_keys(), n, draw)  # the runner's draw (same seed)
    start = ctx.ws.run(run_key(spec(target, "cross", n, draw), ctx)).model
    model = importlib.import_module(FM_MODULE).recalibrate_closed_loop(
        load_model(Path(ctx.archetypes[CUMULANTS]), kind="dlirl"), ds_path, keys,
        samples=data.subset(keys), start=load_model(start, kind="dlirl"), seed=draw)
    model.save(path)
    return path


def derived_of(model_dir: Path) -> dict[str, Any] | None:
    """The quantities a computed mode's w says (DlirlModel.derived_quantities: the rollout
    mode's preferred speed and headway, the idm mode's IDM parameters), None for the learned and
    state modes."""
    from dlirl.models.checkpoint import load_model

    return load_model(model_dir, kind="dlirl").derived_quantities()


def mean_sd(xs: list[float | None]) -> tuple[float | None, float | None]:
    v = np.array([x for x in xs if x is not None], np.float64)
    if not v.size:
        return None, None
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def rms(xs: list[float | None]) -> float | None:
    v = np.array([x for x in xs if x is not None], np.float64)
    return float(np.sqrt(np.mean(v ** 2))) if v.size else None


def fmt(x: float | None, spec_: str = ".3f") -> str:
    return "n/a" if x is None else f"{x:{spec_}}"


def recovered(direct: float | None, recal: float | None) -> float | None:
    """(direct - recalibrated) / (direct - log) in %, from signed differences to the log."""
    if direct is None or recal is None or direct == 0:
        return None
    return 100.0 * (direct - recal) / direct


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=None, help="cache folder (reused)")
    ap.add_argument("--draws", type=int, default=5, help="seeded draws of the vehicles")
    ap.add_argument("--sizes", type=int, nargs="+", default=[2, 5, 10],
                    help="target training vehicles")
    ap.add_argument("--shifts", nargs="+", default=[*SHIFTS, "swap"],
                    choices=[*SHIFTS, "swap"], help="targets (null is always run)")
    ap.add_argument("--source-minutes", type=float, default=8.0)
    ap.add_argument("--target-minutes", type=float, default=8.0)
    ap.add_argument("--lane-changes", choices=["expected", "hazard"], default="expected",
                    help="the archetype's lateral decision ([train] lane_changes)")
    ap.add_argument("--groups", choices=["none", "driver_type"], default="none",
                    help="the archetype's culture vectors ([train] groups): one w for all "
                         "(none) or one per germany driver type")
    ap.add_argument("--fm", action="store_true",
                    help=f"also recalibrate by feature matching in closed loop ({FM_MODULE})")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    ap.add_argument("--tables", type=Path, default=None, metavar="JSON",
                    help="only print the tables of a --json file (of a finished or stopped run)")
    ap.add_argument("--cumulants", choices=get_args(Cumulants), default="learned",
                    help="the archetype's cumulant mode (rollout: Ψ by a rollout of the ego "
                         "dynamics, idm: the action times the IDM's terms; with these two the "
                         "figures hold the quantities w says)")
    args = ap.parse_args()
    global CUMULANTS
    CUMULANTS = args.cumulants
    if args.tables is not None:
        print(markdown(read_json(args.tables, what="benchmark figures")))
        return
    if args.work is None:
        ap.error("--work DIR is required (the cache of cultures, models and runs)")
    if args.fm and importlib.util.find_spec(FM_MODULE) is None:
        ap.error(f"--fm: there is no {FM_MODULE} in this checkout")
    shifts = ["null", *[s for s in args.shifts if s in SHIFTS and s != "null"]]
    targets = [SHIFTS[s][0] for s in shifts] + (list(SWAP) if "swap" in args.shifts else [])
    wall0, cpu0 = time.perf_counter(), time.process_time()
    cfg = experiment(args.source_minutes, args.target_minutes, targets, args.sizes, args.draws,
                     args.lane_changes, args.groups)
    ctx = prepare(cfg, args.work, progress=False)
    print(f"prepared in {time.perf_counter() - wall0:.0f} s wall, "
          f"{time.process_time() - cpu0:.0f} s CPU (load {os.getloadavg()[0]:.1f})", flush=True)
    archetype = Path(ctx.archetypes[CUMULANTS])
    truth = {t: preset_truth(load_preset(t)).to_json() for t in ["germany", *targets]}
    logs = {t: log_statistics(pd.read_parquet(ctx.ws.cache.reference(t).drives))
            for t in ["germany", *targets]}
    spread = {k: abs(logs["germany"][k] - logs["germany-null"][k])  # type: ignore[operator]
              for k in STATS}
    direct_probe = probe_of(archetype, args.work)
    fm = args.fm and importlib.util.find_spec(FM_MODULE) is not None

    # ---- faithfulness: the archetype on germany's own test vehicles
    own = run(spec("germany", "direct"), ctx)
    faithful = {
        "probes": {k: {"archetype": direct_probe[k], "truth": truth["germany"][PROBE_TRUTH[k]]}
                   for k in PROBE_TRUTH},
        "log": {k: {"log": logs["germany"][k], "archetype": own["stats"][k],
                    "null_log": logs["germany-null"][k], "seed_spread": spread[k]}
                for k in STATS},
        "headline": {m: own["metrics"].get(m) for m in (*HEADLINE, *EXTRA)},
        "groups": groups_section(archetype, own, ctx, args.work),
        "derived": derived_of(archetype)}
    if faithful["derived"] is not None:
        dq = faithful["derived"]
        print(f"archetype w says: preferred speed {fmt(dq['preferred_speed'], '.2f')} m/s "
              f"(truth {truth['germany']['desired_speed']:.2f}), preferred headway "
              f"{fmt(dq['preferred_headway'], '.2f')} s (truth tau "
              f"{truth['germany']['tau']:.2f}), |w| lon {dq['lon_norm']:.2f} lat "
              f"{dq['lat_norm']:.2f}", flush=True)
    for k, v in faithful["probes"].items():
        print(f"faithful probe {k}: archetype {fmt(v['archetype'], '.2f')} vs truth "
              f"{v['truth']:.2f}", flush=True)
    for k, v in faithful["log"].items():
        print(f"faithful {k}: log {fmt(v['log'])}, archetype {fmt(v['archetype'])}, "
              f"seed spread {fmt(v['seed_spread'])}", flush=True)

    # ---- cells: target x size, each over the draws
    cells: list[dict[str, Any]] = []
    def figures(done: bool) -> dict[str, Any]:
        return {"benchmark": "culture_shift", "complete": done,
                "source": {"preset": "germany", "minutes": args.source_minutes},
                "target_minutes": args.target_minutes, "egos": EGOS,
                "sizes": sorted(args.sizes), "draws": args.draws,
                "train": cfg.train.model_dump(mode="json"), "truth": truth, "logs": logs,
                "null_spread": spread, "faithful": faithful, "direct_probe": direct_probe,
                "cells": cells, "feature_matching": bool(fm),
                "seconds": {"wall": time.perf_counter() - wall0,
                            "cpu": time.process_time() - cpu0},
                "load": os.getloadavg()}

    null_probe: dict[int, dict[str, float | None]] = {}
    # sizes outermost: a run stopped early has every shift at the smaller sizes
    for n in sorted(args.sizes):
        for shift in [*shifts, *(SWAP if "swap" in args.shifts else ())]:
            target, stat, probe_key, sign = SHIFTS.get(shift, (shift, "all", None, np.nan))
            direct = run(spec(target, "direct"), ctx)
            run(spec(target, "replay"), ctx)  # the floor, in the runner's cache
            stats = list(STATS) if stat == "all" else [stat]
            moved = {k: logs[target][k] - logs["germany"][k]  # type: ignore[operator]
                     for k in STATS}
            t0, c0 = time.perf_counter(), time.process_time()
            rec = [run(spec(target, "cross", n, d), ctx) for d in range(args.draws)]
            idm = [run(spec(target, "idm", n, d), ctx) for d in range(args.draws)]
            cell: dict[str, Any] = {"target": target, "shift": shift, "vehicles": n,
                                    "draws": args.draws, "statistics": {}}
            for k in stats:
                d = diff(direct["stats"], logs[target], k)
                r = [diff(x["stats"], logs[target], k) for x in rec]
                i = [diff(x["stats"], logs[target], k) for x in idm]
                counts = shift != "null" and d is not None and abs(d) > 3 * spread[k]
                cell["statistics"][k] = {
                    "log": logs[target][k], "source_log": logs["germany"][k],
                    "direct_diff": d, "recal_diff": r, "idm_diff": i,
                    "recovered_pct": [recovered(d, x) for x in r],
                    "idm_recovered_pct": [recovered(d, x) for x in i],
                    "log_shift": moved[k], "null_spread": spread[k], "counts": counts}
            models = [ctx.ws.run(run_key(spec(target, "cross", n, d), ctx)).model
                      for d in range(args.draws)]
            probes = [probe_of(m, args.work) for m in models]
            cell["probes"] = {
                k: {"direct": direct_probe[k], "recal": [p[k] for p in probes],
                    "truth_source": truth["germany"][PROBE_TRUTH[k]],
                    "truth_target": truth[target][PROBE_TRUTH[k]] if target in truth else None}
                for k in PROBE_TRUTH}
            cell["probe_changes"] = [describe(direct_probe, p) for p in probes]
            cell["derived"] = [derived_of(m) for m in models]
            # the direction of change: does recalibration move the way the truth moved?
            known = {k: truth[target][PROBE_TRUTH[k]] - truth["germany"][PROBE_TRUTH[k]]
                     for k in PROBE_TRUTH} if target in truth else {}
            cell["direction"] = {
                **{f"probe.{k}": same_way([None if p[k] is None or direct_probe[k] is None
                                           else p[k] - direct_probe[k] for p in probes], v)
                   for k, v in known.items()},
                # the preset's direction for the shift's statistic; usa, china: the logs'
                **{k: same_way([diff(x["stats"], direct["stats"], k) for x in rec],
                               moved[k] if np.isnan(sign) else sign) for k in stats}}
            if shift == "null":  # how far recalibration moves the probes with nothing to find
                null_probe[n] = {k: rms([None if p[k] is None or direct_probe[k] is None
                                         else p[k] - direct_probe[k] for p in probes])
                                 for k in PROBE_TRUTH}
            if probe_key is not None:
                pk = cell["probes"][probe_key]
                known = pk["truth_target"] - pk["truth_source"]
                gap = None if pk["direct"] is None else pk["direct"] - pk["truth_target"]
                sp = null_probe.get(n, {}).get(probe_key)
                cell["probe_gap"] = {"direct_minus_truth": gap, "null_spread": sp,
                                     "counts": gap is not None and sp is not None
                                     and abs(gap) > 3 * sp}
                cell["probe_moved_pct"] = [
                    None if r is None or pk["direct"] is None else
                    100.0 * (r - pk["direct"]) / known for r in pk["recal"]]
            cell["headline"] = {m: {"direct": direct["metrics"].get(m),
                                    "recal": [x["metrics"].get(m) for x in rec],
                                    "idm": [x["metrics"].get(m) for x in idm]}
                                for m in HEADLINE}
            cell["w_change"] = [w_change(direct, x) for x in rec]
            if shift in SWAP:
                other = SWAP[1 - SWAP.index(shift)]
                sw = [swap_run(ctx.ws.run(run(spec(other, "cross", n, d), ctx)["key"]).model,
                               target, ctx, d, args.work) for d in range(args.draws)]
                cell["swap"] = {"w_from": other,
                                "headline": {m: [x["metrics"].get(m) for x in sw]
                                             for m in HEADLINE},
                                "diffs": {k: [diff(x["stats"], logs[target], k) for x in sw]
                                          for k in stats}}
            if fm:  # feature matching in closed loop, from each draw's likelihood fit
                fms = [fm_model(ctx, target, n, d, args.work) for d in range(args.draws)]
                ev = [swap_run(m, target, ctx, d, args.work) for d, m in enumerate(fms)]
                fp = [probe_of(m, args.work) for m in fms]
                cell["fm"] = {
                    "diffs": {k: [diff(x["stats"], logs[target], k) for x in ev] for k in stats},
                    "recovered_pct": {k: [recovered(diff(direct["stats"], logs[target], k),
                                                    diff(x["stats"], logs[target], k))
                                          for x in ev] for k in stats},
                    "headline": {m: [x["metrics"].get(m) for x in ev] for m in HEADLINE},
                    "probes": {k: [p[k] for p in fp] for k in PROBE_TRUTH}}
            cell["seconds"] = {"wall": time.perf_counter() - t0, "cpu": time.process_time() - c0,
                               "load": os.getloadavg()[0]}
            cells.append(cell)
            print(progress_line(cell), flush=True)
            if args.json:  # after every cell: a run stopped early keeps what it measured
                write_json(args.json, figures(False))
    out = figures(True)
    if args.json:
        write_json(args.json, out)
    print(markdown(out))
    print(json.dumps({"cells": len(cells), "seconds": out["seconds"]}))


def cosine(a: dict[str, Any], b: dict[str, Any]) -> float:
    """Cosine of two derived_quantities' longitudinal directions (1: only the scale moved)."""
    x = np.array(list(a["lon_direction"].values()))
    y = np.array(list(b["lon_direction"].values()))
    return float(x @ y / max(np.linalg.norm(x) * np.linalg.norm(y), 1e-12))


def same_way(changes: list[float | None], truth: float) -> dict[str, Any]:
    """How many draws changed in the direction of the known change ``truth`` (a change within
    1e-9 of none, or a known change of none, counts as no direction)."""
    known = [c for c in changes if c is not None]
    return {"known": float(np.sign(truth)) if abs(truth) > 1e-9 else 0.0,
            "same": sum(bool(np.sign(c) == np.sign(truth)) and abs(c) > 1e-9
                        and abs(truth) > 1e-9 for c in known),
            "of": len(known), "mean_change": mean_sd(changes)[0]}


def describe(before: dict[str, Any], after: dict[str, Any]) -> str:
    from dlirl.sim.probes import describe_change

    def report(d: dict[str, Any]) -> ProbeReport:
        return ProbeReport(**{k: v for k, v in d.items() if k != "free_road_mean"})

    return describe_change(report(before), report(after))


def w_change(direct: dict[str, Any], rec: dict[str, Any]) -> dict[str, float]:
    """How far recalibration moved w per axis: the relative norm of the change. The learned
    cumulants (the demo's) have no readable terms, so no entry of w is a named preference."""
    out = {}
    for axis in ("ax", "ay"):
        w0, w1 = np.asarray(direct["w"][axis]), np.asarray(rec["w"][axis])
        out[axis] = float(np.linalg.norm(w1 - w0)) / max(float(np.linalg.norm(w0)), 1e-12)
    return out


def progress_line(cell: dict[str, Any]) -> str:
    parts = [f"{cell['shift']:11s} n={cell['vehicles']:2d}"]
    for k, s in cell["statistics"].items():
        m, sd = mean_sd(s["recovered_pct"])
        parts.append(f"{k}: direct {fmt(s['direct_diff'])} recal {fmt(mean_sd(s['recal_diff'])[0])}"
                     f" recovered {fmt(m, '.0f')}±{fmt(sd, '.0f')} %"
                     f"{'' if s['counts'] else ' (does not count)'}")
    if "probe_moved_pct" in cell:
        m, sd = mean_sd(cell["probe_moved_pct"])
        parts.append(f"probe moved {fmt(m, '.0f')}±{fmt(sd, '.0f')} % of the truth's shift")
    ade = cell["headline"]["ade"]
    parts.append(f"ADE direct {fmt(ade['direct'], '.1f')} recal "
                 f"{fmt(mean_sd(ade['recal'])[0], '.1f')} idm {fmt(mean_sd(ade['idm'])[0], '.1f')}")
    sec = cell["seconds"]
    parts.append(f"[{sec['wall']:.0f} s wall, {sec['cpu']:.0f} s CPU, load {sec['load']:.1f}]")
    return " | ".join(parts)


def pm(xs: list[float | None], spec_: str = ".2f") -> str:
    m, sd = mean_sd(xs)
    return "n/a" if m is None else f"{m:{spec_}} ± {sd:{spec_}}"


def way(d: dict[str, Any]) -> str:
    """'same/of' draws that moved the known way; '-' where no way is known (the null)."""
    return "-" if not d or d["known"] == 0 else f"{d['same']}/{d['of']}"


def yes_no(x: bool | None) -> str:
    return "-" if x is None else "yes" if x else "no"


def three(h: dict[str, Any], m: str, spec_: str) -> str:
    """direct / recalibrated (mean) / IDM (mean) of headline metric ``m``."""
    return (f"{fmt(h[m]['direct'], spec_)} / {fmt(mean_sd(h[m]['recal'])[0], spec_)} "
            f"/ {fmt(mean_sd(h[m]['idm'])[0], spec_)}")


def markdown(out: dict[str, Any]) -> str:
    """The benchmark's tables (BENCHMARKS.md) from its figures."""
    f = out["faithful"]
    lines = ["| germany's own test vehicles | truth (preset) | log | germany-null log | "
             "seed spread | archetype | within the spread |", "|---|---|---|---|---|---|---|"]
    for k, v in f["probes"].items():
        lines.append(f"| probe {k} | {v['truth']:.2f} | | | | {fmt(v['archetype'], '.2f')} | |")
    for k, v in f["log"].items():
        ok = (v["archetype"] is not None and v["log"] is not None
              and abs(v["archetype"] - v["log"]) <= v["seed_spread"])
        lines.append(f"| {k} | | {fmt(v['log'])} | {fmt(v['null_log'])} | "
                     f"{fmt(v['seed_spread'])} | {fmt(v['archetype'])} | "
                     f"{'yes' if ok else 'no'} |")
    if f.get("groups"):
        lines += ["", "| the archetype's w | free-road probe m/s (starts 15, 27, 40) | truth | "
                  "headway probe s | truth (tau) | germany closed loop: mean speed | "
                  "median THW s | std ax | LC/km | ADE m | W1 vx | at-fault /100 km |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for name, g in f["groups"].items():
            t = g["truth"] or {}
            st, h = g["stats"], g["headline"]
            lines.append(
                f"| {name} | {fmt(g['probes']['free_road_mean'], '.2f')} ("
                f"{', '.join(f'{x:.1f}' for x in g['free_road'])}) | "
                f"{fmt(t.get('desired_speed'), '.2f')} | "
                f"{fmt(g['probes']['time_headway'], '.2f')} | "
                f"{fmt(t.get('probe_headway'), '.2f')} ({fmt(t.get('tau'), '.1f')}) | "
                f"{fmt(st['mean_speed'], '.2f')} | {fmt(st['median_time_headway'])} | "
                f"{fmt(st['std_ax'])} | {fmt(st['lane_changes_per_km'])} | "
                f"{fmt(h['ade'], '.2f')} | {fmt(h['wasserstein.vx'], '.3f')} | "
                f"{fmt(h['at_fault_collisions_per_100km'], '.1f')} |")
    lines += ["", "| shift | n | statistic | target log | direct - log | recal - log | "
              "recovered % | IDM recovered % | counts | recal moves the known way | "
              "ADE m direct / recal / IDM | W1 vx m/s direct / recal / IDM | "
              "at-fault /100 km err direct / recal / IDM |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in out["cells"]:
        h = c["headline"]

        for k, st in c["statistics"].items():
            dr = c.get("direction", {}).get(k, {})
            lines.append(
                f"| {c['shift']} | {c['vehicles']} | {k} | {fmt(st['log'])} | "
                f"{fmt(st['direct_diff'])} | {pm(st['recal_diff'], '.3f')} | "
                f"{pm(st['recovered_pct'], '.0f')} | {pm(st['idm_recovered_pct'], '.0f')} | "
                f"{'yes' if st['counts'] else 'no'} | "
                f"{way(dr)} | {three(h, 'ade', '.1f')} | "
                f"{three(h, 'wasserstein.vx', '.2f')} | "
                f"{three(h, 'at_fault_collisions_per_100km_abs_diff', '.1f')} |")
    lines += ["", "| shift | n | probe | truth germany -> target | direct | recal | moved % of "
              "the truth's shift | direct - truth | null spread | counts | recal moves the "
              "known way |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in out["cells"]:
        for k, pr in c["probes"].items():
            if pr["truth_target"] is None:
                continue
            known = pr["truth_target"] - pr["truth_source"]
            moved = [None if r is None or pr["direct"] is None or abs(known) < 1e-9
                     else 100.0 * (r - pr["direct"]) / known for r in pr["recal"]]
            gap = c.get("probe_gap", {}) if k == SHIFTS.get(c["shift"], ("", "", None, 0.0))[2] \
                else {}
            dr = c.get("direction", {}).get(f"probe.{k}", {})
            lines.append(
                f"| {c['shift']} | {c['vehicles']} | {k} | {pr['truth_source']:.2f} -> "
                f"{pr['truth_target']:.2f} | {fmt(pr['direct'], '.2f')} | "
                f"{pm(pr['recal'], '.2f')} | {pm(moved, '.0f') if abs(known) > 1e-9 else '-'} | "
                f"{fmt(gap.get('direct_minus_truth'), '.2f')} | "
                f"{fmt(gap.get('null_spread'), '.2f')} | "
                f"{yes_no(gap.get('counts'))} | "
                f"{way(dr)} |")
    derived = [c for c in out["cells"] if any(c.get("derived") or [])]
    if derived and f.get("derived"):
        src = f["derived"]
        lines += ["", "| shift | n | preferred speed m/s: archetype -> recal per draw "
                  "(truth germany -> target) | preferred headway s: archetype -> recal "
                  "(truth tau) | ‖w‖ lon: archetype -> recal | cosine lon w to the archetype's |",
                  "|---|---|---|---|---|---|"]
        for c in derived:
            t0, t1 = out["truth"]["germany"], out["truth"].get(c["target"], {})
            ds = [d for d in c["derived"] if d]
            norms = ", ".join(f"{d['lon_norm']:.1f}" for d in ds)
            lines.append(
                f"| {c['shift']} | {c['vehicles']} | {fmt(src['preferred_speed'], '.1f')} -> "
                f"{', '.join(fmt(d['preferred_speed'], '.1f') for d in ds)} "
                f"({t0['desired_speed']:.1f} -> {fmt(t1.get('desired_speed'), '.1f')}) | "
                f"{fmt(src['preferred_headway'], '.2f')} -> "
                f"{', '.join(fmt(d['preferred_headway'], '.2f') for d in ds)} "
                f"({t0['tau']:.2f} -> {fmt(t1.get('tau'), '.2f')}) | "
                f"{src['lon_norm']:.1f} -> {norms} | "
                f"{', '.join(f'{cosine(src, d):.3f}' for d in ds)} |")
    fms = [c for c in out["cells"] if c.get("fm")]
    if fms:
        lines += ["", "| shift | n | statistic | direct - log | likelihood recal - log | "
                  "feature matching - log | recovered % likelihood / FM | ADE m direct / "
                  "likelihood / FM | W1 vx m/s direct / likelihood / FM |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for c in fms:
            h, fh = c["headline"], c["fm"]["headline"]
            for k, st in c["statistics"].items():
                lines.append(
                    f"| {c['shift']} | {c['vehicles']} | {k} | {fmt(st['direct_diff'])} | "
                    f"{pm(st['recal_diff'], '.3f')} | {pm(c['fm']['diffs'][k], '.3f')} | "
                    f"{pm(st['recovered_pct'], '.0f')} / "
                    f"{pm(c['fm']['recovered_pct'][k], '.0f')} | "
                    f"{fmt(h['ade']['direct'], '.1f')} / {pm(h['ade']['recal'], '.1f')} / "
                    f"{pm(fh['ade'], '.1f')} | {fmt(h['wasserstein.vx']['direct'])} / "
                    f"{pm(h['wasserstein.vx']['recal'])} / {pm(fh['wasserstein.vx'])} |")
    swaps = [c for c in out["cells"] if "swap" in c]
    if swaps:
        lines += ["", "| driven on | n | w from | ADE m own w / swapped w | W1 vx m/s own / "
                  "swapped | mean speed - log own / swapped | median THW - log own / swapped |",
                  "|---|---|---|---|---|---|---|"]
        for c in swaps:
            sw, h, st = c["swap"], c["headline"], c["statistics"]
            lines.append(
                f"| {c['shift']} | {c['vehicles']} | {sw['w_from']} | "
                f"{pm(h['ade']['recal'], '.1f')} / {pm(sw['headline']['ade'], '.1f')} | "
                f"{pm(h['wasserstein.vx']['recal'])} / {pm(sw['headline']['wasserstein.vx'])} | "
                f"{pm(st['mean_speed']['recal_diff'])} / {pm(sw['diffs']['mean_speed'])} | "
                f"{pm(st['median_time_headway']['recal_diff'])} / "
                f"{pm(sw['diffs']['median_time_headway'])} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
