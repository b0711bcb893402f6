"""metrics.json: every scheme x amount x seed x metric, their means and spreads, crossovers
and the data-dependence reduction. All metrics are errors against the target's logs: lower is
better."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dlirl import __version__
from dlirl.experiments.config import ExperimentConfig

if TYPE_CHECKING:
    from dlirl.experiments.runner import Context

METRICS_VERSION = 1


def amount_key(run: dict[str, Any]) -> str:
    """'f=0.022', 'n=5' or 'none' (direct deployment)."""
    r = run["run"]
    if r["fraction"] is not None:
        return f"f={r['fraction']:g}"
    if r["vehicles"] is not None:
        return f"n={r['vehicles']}"
    return "none"


def aggregate(results: list[dict[str, Any]]) -> dict[str, Any]:
    """target -> label -> amount -> {amount: mean amounts, metrics: {m: mean, std, n, values}}."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for res in results:
        groups[(res["run"]["target"], res["label"], amount_key(res))].append(res)
    out: dict[str, Any] = {}
    for (target, label, akey), runs in sorted(groups.items()):
        names = sorted(set().union(*(r["metrics"] for r in runs)))
        metrics = {}
        for m in names:
            vals = [r["metrics"][m] for r in runs if m in r["metrics"]]
            metrics[m] = {"mean": float(np.mean(vals)), "std": float(np.std(vals)),
                          "n": len(vals), "values": [float(v) for v in vals]}
        out.setdefault(target, {}).setdefault(label, {})[akey] = {
            "fraction": runs[0]["run"]["fraction"],
            "vehicles": float(np.mean([r["amount"]["vehicles"] for r in runs])),
            "km": float(np.mean([r["amount"]["km"] for r in runs])),
            "samples": float(np.mean([r["amount"]["samples"] for r in runs])),
            "seeds": [r["run"]["seed"] for r in runs],
            "metrics": metrics,
        }
    return out


def data_dependence_reduction(agg: dict[str, Any], cumulants: tuple[str, ...]) -> dict[str, Any]:
    """Per target, cumulant mode and metric: the smallest fraction at which cross-cultural
    deployment is within the seed spread of localized deployment with 100 % of the data
    (mean error <= reference mean + reference std), and one minus it; or not reached."""
    out: dict[str, Any] = {}
    for target, by_label in agg.items():
        ref = by_label.get("localized LSTM", {}).get("f=1")
        if ref is None:
            continue
        for mode in cumulants:
            cross = by_label.get(f"cross-cultural ({mode})", {})
            fractions = sorted((v["fraction"], v) for v in cross.values() if v["fraction"] is not None)
            per_metric: dict[str, Any] = {}
            for m, rstat in ref["metrics"].items():
                threshold = rstat["mean"] + rstat["std"]
                hit = next(((f, v) for f, v in fractions
                            if m in v["metrics"] and v["metrics"][m]["mean"] <= threshold), None)
                if hit is None:
                    per_metric[m] = {"reached": False, "reference_mean": rstat["mean"],
                                     "reference_std": rstat["std"],
                                     "tested_fractions": [f for f, _ in fractions]}
                else:
                    f, v = hit
                    per_metric[m] = {"reached": True, "fraction": f, "reduction": 1.0 - f,
                                     "km": v["km"], "vehicles": v["vehicles"],
                                     "reference_mean": rstat["mean"],
                                     "reference_std": rstat["std"],
                                     "cross_mean": v["metrics"][m]["mean"]}
            out.setdefault(target, {})[mode] = per_metric
    return out


def crossovers(agg: dict[str, Any], metric: str) -> dict[str, Any]:
    """Per target, where (in km of target data) the localized LSTM overtakes each
    cross-cultural mode on ``metric``: the first amount at which it is better."""
    out: dict[str, Any] = {}
    for target, by_label in agg.items():
        loc = sorted((v["km"], v["metrics"][metric]["mean"]) for v in
                     by_label.get("localized LSTM", {}).values() if metric in v["metrics"])
        for label, by_amount in by_label.items():
            if not label.startswith("cross-cultural"):
                continue
            cross = sorted((v["km"], v["metrics"][metric]["mean"]) for v in by_amount.values()
                           if metric in v["metrics"])
            if not cross or not loc:
                continue
            best_cross = min(c for _, c in cross)
            first = next((km for km, e in loc if e < best_cross), None)
            out.setdefault(target, {})[label] = {
                "metric": metric, "best_cross_error": best_cross,
                "localized_overtakes_at_km": first,
                "note": ("localized never beats the best cross-cultural error in the tested range"
                         if first is None else
                         f"localized is better from {first:.2f} km of target data"),
            }
    return out


def culture_vectors(ctx: Context, results: list[dict[str, Any]]) -> dict[str, Any]:
    """The archetype's (source) w per cumulant mode and each target's recalibrated w
    (mean over seeds at the largest cross-cultural fraction)."""
    out: dict[str, Any] = {"source": {}, "targets": {}}
    from dlirl.experiments.runner import culture_vector
    from dlirl.models.checkpoint import load_model

    for mode, path in ctx.archetypes.items():
        out["source"][mode] = culture_vector(load_model(Path(path), kind="dlirl"))
    by: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in results:
        if r["run"]["scheme"] == "cross" and r["run"]["fraction"] is not None and "w" in r:
            by[(r["run"]["target"], r["run"]["cumulants"])].append(r)
    for (target, mode), runs in sorted(by.items()):
        fmax = max(r["run"]["fraction"] for r in runs)
        sel = [r["w"] for r in runs if r["run"]["fraction"] == fmax]
        axes = sel[0].keys()
        out["targets"].setdefault(target, {})[mode] = {
            ax: np.mean([np.asarray(w[ax], dtype=float) for w in sel], axis=0).tolist()
            for ax in axes
        }
    return out


HEADLINE_METRIC = "one_step.rmse_ax"


def build_metrics(cfg: ExperimentConfig, ctx: Context,
                  results: list[dict[str, Any]]) -> dict[str, Any]:
    agg = aggregate(results)
    return {
        "metrics_version": METRICS_VERSION,
        "dlirl_version": __version__,
        "config": cfg.to_json(),
        "targets": [t.name for t in cfg.targets],
        "runs": [{"key": r["key"], "run": r["run"], "label": r["label"], "amount": r["amount"],
                  "metrics": r["metrics"], "sim_totals": r.get("sim_totals", {})}
                 for r in results],
        "aggregates": agg,
        "data_dependence_reduction": data_dependence_reduction(agg, cfg.schemes.cumulants),
        "crossovers": crossovers(agg, HEADLINE_METRIC),
        "culture_vectors": culture_vectors(ctx, results),
    }
