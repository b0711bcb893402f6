"""``dlirl experiment CONFIG --plan``: the runs, samples, kilometres and an estimated wall time
of an experiment, without running anything (docs/experiments.md, "Planning").

The estimate multiplies the size of each stage by a rate measured on a finished experiment
(``plan_rates.json`` beside this file: the demo's ``OUT/timing.json`` and
``OUT/runs/*/timing.json``, with the date and machine; ``benchmarks/plan_rates.py`` refits it).
Sizes come from the data where it exists (Parquet metadata of a dataset folder, the size of a
raw file), from the measured yield of a synthetic preset per simulated minute, or from the
nominal size of the format's public dataset where a path does not exist yet.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from dlirl.data.dataset import META_FILE, TRACKS_FILE
from dlirl.experiments.config import CultureSpec, ExperimentConfig
from dlirl.features.schema import DECISION_RATE_HZ

#: Share of the vehicles in the validation split (dlirl.experiments.runner.prepare_features).
VAL_SHARE = 0.1


def load_rates() -> dict[str, Any]:
    """The measured per-stage rates (``plan_rates.json``)."""
    text = resources.files("dlirl.experiments").joinpath("plan_rates.json").read_text()
    return dict(json.loads(text))


@dataclass(frozen=True)
class CultureSize:
    """How much data a culture holds: rows of tracks at ``frame_rate``, vehicles, km driven."""

    rows: float
    frame_rate: float
    vehicles: float
    km: float
    basis: str  # where the figures come from: measured, file size, preset yield, nominal
    missing: str | None = None  # the path that does not exist yet

    def samples(self, rates: dict[str, Any]) -> float:
        """Decision-rate samples (s, a, s', a') the features stage makes of the rows."""
        return self.rows * DECISION_RATE_HZ / self.frame_rate * rates["sample_yield"]


def _dataset_size(path: Path) -> CultureSize:
    import numpy as np
    import pyarrow.parquet as pq

    meta = json.loads((path / META_FILE).read_text())
    rates = [float(r["frame_rate"]) for r in meta["recordings"].values()] or [25.0]
    table = pq.read_table(path / TRACKS_FILE, columns=["recording_id", "track_id", "vx"])
    keys = np.char.add(table["recording_id"].to_numpy().astype(str),
                       table["track_id"].to_numpy().astype(str))
    fr = float(np.mean(rates))
    km = float(np.abs(table["vx"].to_numpy()).sum() / fr / 1000.0)
    return CultureSize(table.num_rows, fr, len(np.unique(keys)), km, "measured")


def _preset(spec: CultureSpec, rates: dict[str, Any]) -> dict[str, float]:
    """The measured yield of a synthetic preset; a preset TOML of one's own gets the largest."""
    assert spec.preset is not None
    return dict(rates["presets"].get(spec.preset, rates["presets"]["default"]))


def culture_size(spec: CultureSpec, rates: dict[str, Any]) -> CultureSize:
    """The size of one culture of a config, without synthesising or ingesting it."""
    if spec.preset is not None:
        y = _preset(spec, rates)
        m = spec.minutes
        return CultureSize(y["rows_per_min"] * m, y["frame_rate"], y["vehicles_per_min"] * m,
                           y["km_per_min"] * m, "preset yield")
    if spec.builtin is not None:
        b = rates["builtin"][spec.builtin]
        return CultureSize(b["rows"], b["frame_rate"], b["vehicles"], b["km"], "measured")
    if spec.dataset is not None:
        p = Path(spec.dataset)
        if (p / TRACKS_FILE).is_file():
            return _dataset_size(p)
        n = rates["nominal"]["highd"]  # a canonical folder of unknown origin: highD-like
        return CultureSize(n["rows"], n["frame_rate"], n["vehicles"], n["km"], "nominal highd",
                           missing=str(p))
    assert spec.raw is not None and spec.format is not None
    n = rates["nominal"][spec.format]
    p = Path(spec.raw)
    if not p.exists():
        return CultureSize(n["rows"], n["frame_rate"], n["vehicles"], n["km"],
                           f"nominal {spec.format}", missing=str(p))
    size = p.stat().st_size if p.is_file() else sum(
        f.stat().st_size for f in p.rglob("*") if f.is_file())
    rows = size / n["bytes_per_row"]
    scale = rows / n["rows"]
    return CultureSize(rows, n["frame_rate"], n["vehicles"] * scale, n["km"] * scale,
                       "file size")


def _prepare_s(spec: CultureSpec, size: CultureSize, rates: dict[str, Any]) -> float:
    """Seconds to make the culture's canonical dataset and its features."""
    if spec.preset is not None:
        make = _preset(spec, rates)["synth_s_per_min"] * spec.minutes
    elif spec.builtin is not None:
        make = rates["builtin"][spec.builtin]["s"]
    elif spec.dataset is not None:
        make = 0.0
    else:
        make = size.rows / rates["ingest_rows_per_s"]
    return make + size.rows / rates["features_rows_per_s"]


def plan_experiment(cfg: ExperimentConfig, *, workers: int = 2,
                    rates: dict[str, Any] | None = None) -> dict[str, Any]:
    """The experiment's runs per target and scheme, their data and an estimated wall time."""
    from dlirl.experiments.runner import plan_runs

    rates = rates or load_rates()
    run_rates = rates["runs"]
    train_share = 1.0 - cfg.test_share - VAL_SHARE
    sizes = {"__source__": culture_size(cfg.source, rates),
             **{t.name: culture_size(t, rates) for t in cfg.targets}}
    prepare = sum(_prepare_s(s, sizes["__source__" if s is cfg.source else s.name], rates)
                  for s in (cfg.source, *cfg.targets))
    src_train = sizes["__source__"].samples(rates) * train_share
    enc = rates["archetype_sample_epochs_per_s"]
    archetype = (len(cfg.schemes.cumulants) * src_train * cfg.train.archetype_epochs
                 / enc[cfg.train.encoder])
    specs = plan_runs(cfg)
    by: Counter[tuple[str, str]] = Counter()
    most: dict[tuple[str, str], tuple[float, float]] = {}  # largest samples, km of a group
    run_s = 0.0
    reference_s = 0.0
    steps_of: dict[str, float] = {}  # ego-steps of one run per target (its test egos)
    sim_km = {}
    for tgt in cfg.targets:
        size = sizes[tgt.name]
        test_veh = max(size.vehicles * cfg.test_share, 1.0)
        share = 1.0 if cfg.sim.egos == 0 else min(cfg.sim.egos / test_veh, 1.0)
        steps_of[tgt.name] = size.samples(rates) * cfg.test_share * share
        sim_km[tgt.name] = size.km * cfg.test_share * share
        reference_s += steps_of[tgt.name] * rates["reference_s_per_ego_step"]
    for spec in specs:
        size = sizes[spec.target]
        if spec.fraction is not None:
            share = spec.fraction
        elif spec.vehicles is not None:
            share = min(spec.vehicles / max(size.vehicles * train_share, 1.0), 1.0)
        else:
            share = 0.0
        samples = size.samples(rates) * train_share * share
        km = size.km * train_share * share
        steps = steps_of[spec.target]
        r = run_rates.get(spec.scheme, run_rates["cross"])  # ablations: as recalibration
        localized = spec.scheme == "localized"
        # a localized seed ensemble trains K members and runs K models at every step
        members = cfg.train.localized_ensemble if localized else 1
        epochs = cfg.train.localized_epochs if localized else 1
        per_sample = r["fit_s_per_sample"] * members * epochs
        k = cfg.metrics.realism_rollouts if spec.seed == cfg.seeds[0] else 0
        run_s += (r["fit_s"] + per_sample * samples
                  + members * (r["simulate_s_per_ego_step"] + r["realism_s_per_ego_step"] * k)
                  * steps + r["other_s"])
        key = (spec.target, spec.label)
        by[key] += 1
        old = most.get(key, (0.0, 0.0))
        most[key] = (max(old[0], samples), max(old[1], km))
    finish = rates["finish_s_per_run"] * len(specs)
    runs_wall = run_s / max(workers, 1)
    total = prepare + archetype + reference_s + runs_wall + finish
    groups = [{"target": t, "scheme": label, "runs": n, "samples": round(most[(t, label)][0]),
               "km": round(most[(t, label)][1], 2)} for (t, label), n in by.items()]
    cultures = [{"name": cfg.source.name if name == "__source__" else name,
                 "role": "source" if name == "__source__" else "target",
                 "rows": round(s.rows), "vehicles": round(s.vehicles), "km": round(s.km, 1),
                 "samples": round(s.samples(rates)), "basis": s.basis,
                 **({"missing": s.missing} if s.missing else {})}
                for name, s in sizes.items()]
    return {
        "name": cfg.name, "runs": len(specs), "seeds": len(cfg.seeds), "workers": workers,
        "groups": groups, "cultures": cultures,
        "simulated_km_per_run": {k: round(v, 1) for k, v in sim_km.items()},
        "missing": [c["missing"] for c in cultures if "missing" in c],
        "estimate_s": {"prepare": round(prepare, 1), "archetypes": round(archetype, 1),
                       "references": round(reference_s, 1), "runs": round(runs_wall, 1),
                       "metrics_report": round(finish, 1), "total": round(total, 1)},
        "rates": {"measured": rates["measured"], "machine": rates["machine"],
                  "device": "cpu"},
    }


def _duration(s: float) -> str:
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    if s < 3 * 86400:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.1f} days"


def human(plan: dict[str, Any]) -> str:
    """The plan as the CLI prints it."""
    lines = [f"{plan['name']}: {plan['runs']} runs ({plan['seeds']} seeds), "
             f"{plan['workers']} workers", "",
             f"{'culture':<16} {'role':<7} {'rows':>12} {'vehicles':>9} {'km':>9} "
             f"{'samples':>11}  basis"]
    for c in plan["cultures"]:
        lines.append(f"{c['name']:<16} {c['role']:<7} {c['rows']:>12,} {c['vehicles']:>9,} "
                     f"{c['km']:>9,.0f} {c['samples']:>11,}  {c['basis']}")
    lines += ["", f"{'target':<16} {'scheme':<30} {'runs':>5} {'max samples':>12} {'max km':>9}"]
    for g in plan["groups"]:
        lines.append(f"{g['target']:<16} {g['scheme']:<30} {g['runs']:>5} {g['samples']:>12,} "
                     f"{g['km']:>9,.1f}")
    e = plan["estimate_s"]
    lines += ["", "simulated km per run: " + ", ".join(
        f"{k} {v:,.1f}" for k, v in plan["simulated_km_per_run"].items()),
        f"estimated wall time: {_duration(e['total'])} (cultures + features "
        f"{_duration(e['prepare'])}, archetypes {_duration(e['archetypes'])}, references "
        f"{_duration(e['references'])}, runs {_duration(e['runs'])}, metrics + report "
        f"{_duration(e['metrics_report'])})",
        f"rates measured {plan['rates']['measured']} on {plan['rates']['machine']} (CPU)"]
    for m in plan["missing"]:
        lines.append(f"missing: {m} (sized as the format's public dataset; edit the path)")
    return "\n".join(lines)
