"""metrics.json: every run's metrics, their aggregates with intervals over seeds and test egos,
verdicts against the reference schemes, the data-dependence reduction and plain findings
(docs/experiments.md, "Metrics" and "Results").

Intervals: a two-level bootstrap. Per target, ego weights W [B, E] are drawn once
(multinomial) and shared by every scheme and seed (every run drives the same test egos), so
that two schemes are compared on the same resampled egos (paired); a scheme's seeds are
resampled on top with weights V [B, S]. A run's metric under W comes from its per-ego
statistics with one matrix product (``metric_registry.Pooled``). A scheme with one run
(direct, replay, constant velocity) gets intervals over egos alone.
"""

from __future__ import annotations

import zlib
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dlirl import __version__
from dlirl.experiments.config import ExperimentConfig
from dlirl.experiments.metric_registry import (
    DEFAULT_HEADLINE,
    REGISTRY,
    EgoStats,
    Metric,
    Pooled,
    metric_info,
    poisson_interval,
)
from dlirl.experiments.schemes import AGENTS_SUFFIX

if TYPE_CHECKING:
    from dlirl.experiments.runner import Context

METRICS_VERSION = 2
REPLAY_FLOOR = 0.1  # replay must stay within this share of the calibrated IDM's value


@dataclass(frozen=True)
class Settings:
    """The [metrics] table of the config (defaults where a config has none)."""

    headline: tuple[str, ...] = DEFAULT_HEADLINE
    margin: float = 0.1
    bootstrap: int = 1000
    confidence: float = 0.9


def settings(cfg: ExperimentConfig) -> Settings:
    m = cfg.metrics  # validated, with its defaults (dlirl.experiments.config)
    return Settings(headline=tuple(m.headline), margin=m.margin, bootstrap=m.bootstrap,
                    confidence=m.confidence)


def amount_key(run: dict[str, Any]) -> str:
    """'f=0.022', 'n=5' or 'none' (direct deployment and the reference schemes)."""
    r = run["run"]
    if r.get("fraction") is not None:
        return f"f={r['fraction']:g}"
    if r.get("vehicles") is not None:
        return f"n={r['vehicles']}"
    return "none"


def _agents_suffix(label: str) -> str:
    """The agents suffix of a run label (dlirl.experiments.schemes.AGENTS_SUFFIX), "" for log."""
    return next((s for s in AGENTS_SUFFIX.values() if s and label.endswith(s)), "")


def _value(run: dict[str, Any], name: str) -> float | None:
    v = run.get("metrics", {}).get(name)
    return None if v is None or not np.isfinite(v) else float(v)


# -------------------------------------------------------------------------- bootstrap
GroupKey = tuple[str, str, str]  # target, label, amount key


class Bootstrap:
    """Paired bootstrap draws of every metric of every (target, label, amount) group."""

    def __init__(self, results: list[dict[str, Any]], *, n: int, confidence: float) -> None:
        self.n, self.confidence = n, confidence
        self.groups: dict[GroupKey, list[dict[str, Any]]] = defaultdict(list)
        for r in results:
            self.groups[(r["run"]["target"], r["label"], amount_key(r))].append(r)
        self._stats: dict[int, EgoStats | None] = {}
        egos: dict[str, set[str]] = defaultdict(set)
        for r in results:
            st = self.stats(r)
            if st is not None:
                egos[r["run"]["target"]].update(st.egos)
        self._egos: dict[str, list[str]] = defaultdict(list, {t: sorted(e) for t, e in egos.items()})
        self._w: dict[str, np.ndarray] = {}
        self._v: dict[int, np.ndarray] = {}
        self._cache: dict[tuple[GroupKey, str], tuple[np.ndarray, bool] | None] = {}

    def stats(self, run: dict[str, Any]) -> EgoStats | None:
        if id(run) not in self._stats:
            es = run.get("ego_stats")
            self._stats[id(run)] = EgoStats.from_json(es) if es else None
        return self._stats[id(run)]

    def ego_weights(self, target: str) -> np.ndarray:
        """W [B, E] over the target's egos: the same for every scheme and seed of the target,
        since every run drives the same test egos."""
        if target not in self._w:
            e = len(self._egos[target])
            rng = np.random.default_rng([zlib.crc32(target.encode()), 11])
            self._w[target] = rng.multinomial(e, np.full(e, 1.0 / e), size=self.n).astype(
                np.float64) if e else np.zeros((self.n, 0))
        return self._w[target]

    def seed_weights(self, s: int) -> np.ndarray:
        """V [B, s]: the same for every group with s seeds (paired)."""
        if s not in self._v:
            rng = np.random.default_rng([s, 7])
            self._v[s] = (np.ones((self.n, 1)) if s == 1 else rng.multinomial(
                s, np.full(s, 1.0 / s), size=self.n).astype(np.float64))
        return self._v[s]

    def plan(self, key: GroupKey) -> list[dict[str, Any]]:
        """The group's runs by seed."""
        return sorted(self.groups[key], key=lambda r: r["run"]["seed"])

    def draws(self, key: GroupKey, m: Metric) -> tuple[np.ndarray, bool] | None:
        """B resampled values of metric m for a group, and whether they carry a spread (egos
        or several seeds); None where the group has no value."""
        ck = (key, m.name)
        if ck in self._cache:
            return self._cache[ck]
        runs = self.plan(key)
        out: tuple[np.ndarray, bool] | None = None
        stats = [self.stats(r) for r in runs]
        if m.compute is not None and all(st is not None for st in stats) and any(
                _value(r, m.name) is not None for r in runs):
            universe, w = self._egos[key[0]], self.ego_weights(key[0])
            rows = []
            for st in stats:
                assert st is not None
                rows.append(m.compute(Pooled(st, w[:, np.searchsorted(universe, st.egos)])))
            v = self.seed_weights(len(runs))
            out = ((v * np.stack(rows, axis=1)).sum(axis=1) / len(runs), True)
        else:
            vals = [_value(r, m.name) for r in runs]
            if all(x is not None for x in vals):
                arr = np.asarray(vals, dtype=np.float64)
                out = (self.seed_weights(len(runs)) @ arr / len(runs), len(runs) > 1)
        self._cache[ck] = out
        return out

    def interval(self, key: GroupKey, m: Metric) -> tuple[float, float] | None:
        if m.poisson is not None:
            ev, expo, scale = m.poisson
            st = [self.stats(r) for r in self.groups[key]]
            if all(s is not None for s in st):
                k = sum(float(s.sums[ev].sum()) for s in st if s is not None)
                km = sum(float(s.sums[expo].sum()) for s in st if s is not None)
                if km > 0:
                    lo, hi = (scale * x / km for x in poisson_interval(k, self.confidence))
                    if m.poisson_ref is None:
                        return lo, hi
                    # |rate - log rate| over the rate's interval, the log's rate held fixed
                    ev_r, expo_r = m.poisson_ref
                    km_r = sum(float(s.sums[expo_r].sum()) for s in st if s is not None)
                    k_r = sum(float(s.sums[ev_r].sum()) for s in st if s is not None)
                    r = scale * k_r / km_r if km_r > 0 else 0.0
                    far = max(abs(lo - r), abs(hi - r))
                    return (0.0 if lo <= r <= hi else min(abs(lo - r), abs(hi - r))), far
        d = self.draws(key, m)
        if d is None or not np.isfinite(d[0]).any():
            return None
        a = (1.0 - self.confidence) / 2
        lo, hi = np.nanquantile(d[0], [a, 1.0 - a])
        return float(lo), float(hi)

    def paired(self, a: GroupKey, b: GroupKey, m: Metric) -> tuple[float, float] | None:
        """Interval of badness(a) - badness(b) (negative: a is better), None if either side
        has no value or neither carries a spread."""
        da, db = self.draws(a, m), self.draws(b, m)
        if da is None or db is None:
            return None
        d = m.badness(da[0]) - m.badness(db[0])
        ok = np.isfinite(d)
        if not ok.any():
            return None
        if not (da[1] or db[1]):
            return (0.0, 0.0) if np.all(d[ok] == 0) else (-np.inf, np.inf)
        q = (1.0 - self.confidence) / 2
        lo, hi = np.quantile(d[ok], [q, 1.0 - q])
        return float(lo), float(hi)

    def verdict(self, a: GroupKey, b: GroupKey | None, m: Metric) -> str | None:
        """'better' / 'worse' only where the interval of the paired difference excludes 0;
        equal values are never a win."""
        if b is None or b not in self.groups or a == b:
            return None
        iv = self.paired(a, b, m)
        if iv is None:
            return None
        lo, hi = iv
        if hi < 0:
            return "better"
        if lo > 0:
            return "worse"
        return "indistinguishable"


# ------------------------------------------------------------------------- aggregates
def aggregate(boot: Bootstrap) -> dict[str, Any]:
    """target -> label -> amount -> {amounts, seeds, metrics: {m: mean, std, n, values, lo, hi}}."""
    out: dict[str, Any] = {}
    for key in sorted(boot.groups):
        target, label, akey = key
        runs = boot.groups[key]
        metrics: dict[str, Any] = {}
        names = sorted(set().union(*(r.get("metrics", {}) for r in runs)))
        for name in names:
            vals = [v for v in (_value(r, name) for r in runs) if v is not None]
            if not vals:
                continue
            mean = float(np.mean(vals))
            iv = boot.interval(key, REGISTRY[name]) if name in REGISTRY else None
            lo, hi = iv if iv is not None else (mean, mean)
            metrics[name] = {"mean": mean, "std": float(np.std(vals)), "n": len(vals),
                             "values": vals, "lo": lo, "hi": hi}
        out.setdefault(target, {}).setdefault(label, {})[akey] = {
            "fraction": runs[0]["run"].get("fraction"),
            "vehicles": float(np.mean([r["amount"]["vehicles"] for r in runs])),
            "km": float(np.mean([r["amount"]["km"] for r in runs])),
            "samples": float(np.mean([r["amount"]["samples"] for r in runs])),
            "seeds": sorted(r["run"]["seed"] for r in runs),
            "metrics": metrics,
        }
    return out


def constant_metrics(agg: dict[str, Any], target: str, names: tuple[str, ...]) -> list[str]:
    """Metrics whose mean is the same for every scheme and amount of the target (they cannot
    tell schemes apart); a metric with fewer than two values counts as constant."""
    out = []
    for m in names:
        vals = [v["metrics"][m]["mean"] for by in agg.get(target, {}).values()
                for v in by.values() if m in v["metrics"]]
        if vals and (len(vals) < 2 or max(vals) - min(vals) <= 1e-9 * max(1.0, max(map(abs, vals)))):
            out.append(m)
    return out


def applicable_metrics(agg: dict[str, Any], headline: tuple[str, ...]) -> dict[str, list[str]]:
    """Per target: the headline metrics it has values for and that differ between schemes."""
    out = {}
    for target, by_label in agg.items():
        present = [m for m in headline if any(m in v["metrics"] for by in by_label.values()
                                              for v in by.values())]
        const = set(constant_metrics(agg, target, tuple(present)))
        out[target] = [m for m in present if m not in const]
    return out


# --------------------------------------------------------------------------- verdicts
def _scheme(boot: Bootstrap, key: GroupKey) -> dict[str, Any]:
    return dict(boot.groups[key][0]["run"])


def _find(boot: Bootstrap, target: str, suffix: str, scheme: str, akey: str | None = None,
          cumulants: str | None = None) -> GroupKey | None:
    keys = sorted(k for k in boot.groups if k[0] == target and _agents_suffix(k[1]) == suffix
                  and _scheme(boot, k)["scheme"] == scheme and (akey is None or k[2] == akey))
    if cumulants is not None:
        same = [k for k in keys if _scheme(boot, k).get("cumulants") == cumulants]
        keys = same or keys
    return keys[0] if keys else None


def references(boot: Bootstrap, key: GroupKey) -> dict[str, GroupKey | None]:
    """The groups a scheme is judged against: direct deployment (same cumulant mode), the
    calibrated IDM at the same amount and the localized LSTM at 100 %, same agents."""
    target, label, akey = key
    suffix, run = _agents_suffix(label), _scheme(boot, key)
    return {"vs_direct": _find(boot, target, suffix, "direct", cumulants=run.get("cumulants")),
            "vs_idm": _find(boot, target, suffix, "idm", akey=akey),
            "vs_localized_full": _find(boot, target, suffix, "localized", akey="f=1")}


def verdicts(boot: Bootstrap, names: tuple[str, ...]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in sorted(boot.groups):
        refs = references(boot, key)
        out.setdefault(key[0], {}).setdefault(key[1], {})[key[2]] = {
            m: {k: boot.verdict(key, ref, REGISTRY[m]) for k, ref in refs.items()}
            for m in names if m in REGISTRY}
    return out


# -------------------------------------------------------------------------- reduction
def _upper(boot: Bootstrap, a: GroupKey, ref: GroupKey, m: Metric, margin: float,
           ref_level: float) -> float:
    """Upper bound of badness(a) - badness(ref) minus the margin; <= 0: a is not inferior."""
    iv = boot.paired(a, ref, m)
    return np.inf if iv is None else iv[1] - margin * abs(ref_level)


def _curve_point(boot: Bootstrap, agg: dict[str, Any], k: GroupKey, loc: GroupKey, m: Metric,
                 margin: float, level: float, side: bool
                 ) -> tuple[float, float, float, float, bool]:
    """(fraction, vehicles, km, upper bound minus margin, side condition) of one amount."""
    a = agg[k[0]][k[1]][k[2]]
    return (a["fraction"], a["vehicles"], a["km"], _upper(boot, k, loc, m, margin, level), side)


def _first_crossing(points: list[tuple[float, float, float, float, bool]]
                    ) -> tuple[float, float, float] | None:
    """(fraction, vehicles, km) where u (the upper bound minus margin) first reaches 0 with the
    side condition met, linearly interpolated from the previous tested amount; points are
    (fraction, vehicles, km, u, side) sorted by fraction."""
    for i, (f, veh, km, u, side) in enumerate(points):
        if u <= 0 and side:
            if i > 0:
                f0, veh0, km0, u0, side0 = points[i - 1]
                if side0 and np.isfinite(u0) and u0 > 0:
                    t = u0 / (u0 - u)
                    return (f0 + t * (f - f0), veh0 + t * (veh - veh0), km0 + t * (km - km0))
            return f, veh, km
    return None


def data_dependence_reduction(boot: Bootstrap, agg: dict[str, Any],
                              applicable: dict[str, list[str]], margin: float
                              ) -> dict[str, Any]:
    """Per target, cumulant mode (and agents setting) and applicable headline metric: the
    smallest amount of target data at which cross-cultural deployment is not worse than the
    localized LSTM at 100 % (upper bound of the paired difference within ``margin`` of the
    localized level) and better than direct deployment; the amount the localized LSTM itself
    needs for the same level; or ``reached: false`` with the reason."""
    out: dict[str, Any] = {}
    for target in sorted({k[0] for k in boot.groups}):
        for key in sorted(k for k in boot.groups if k[0] == target):
            run = _scheme(boot, key)
            if run["scheme"] != "cross":
                continue
            suffix = _agents_suffix(key[1])
            mode = f"{run.get('cumulants')}{suffix}"
            if mode in out.get(target, {}):
                continue
            loc = _find(boot, target, suffix, "localized", akey="f=1")
            direct = _find(boot, target, suffix, "direct", cumulants=run.get("cumulants"))
            if loc is None:
                continue
            cross = sorted((k for k in boot.groups if k[:2] == key[:2]
                            and boot.groups[k][0]["run"].get("fraction") is not None),
                           key=lambda k: boot.groups[k][0]["run"]["fraction"])
            locs = sorted((k for k in boot.groups if k[0] == target and k[1] == loc[1]
                           and boot.groups[k][0]["run"].get("fraction") is not None),
                          key=lambda k: boot.groups[k][0]["run"]["fraction"])
            per_metric: dict[str, Any] = {}
            for name in applicable.get(target, []):
                m = REGISTRY[name]
                if name not in agg[target][loc[1]][loc[2]]["metrics"]:
                    continue
                level = float(m.badness(np.asarray(
                    agg[target][loc[1]][loc[2]]["metrics"][name]["mean"])))

                better = {k: direct is not None and boot.verdict(k, direct, m) == "better"
                          for k in cross}
                pts = [_curve_point(boot, agg, k, loc, m, margin, level, better[k])
                       for k in cross]
                hit = _first_crossing(pts)
                need = _first_crossing([_curve_point(boot, agg, k, loc, m, margin, level, True)
                                        for k in locs])
                entry: dict[str, Any] = {
                    "reached": hit is not None, "fraction": None, "percent": None,
                    "vehicles": None, "km": None, "margin": margin,
                    "localized_needed": (None if need is None else
                                         {"fraction": need[0], "vehicles": need[1],
                                          "km": need[2]}),
                    "reference_mean": agg[target][loc[1]][loc[2]]["metrics"][name]["mean"],
                    "tested_fractions": [p[0] for p in pts],
                }
                if hit is not None:
                    base = need[0] if need is not None else 1.0
                    entry.update(fraction=hit[0], vehicles=hit[1], km=hit[2],
                                 percent=100.0 * (1.0 - hit[0] / base))
                    entry["note"] = (
                        f"{key[1]} is within {100 * margin:g} % of {loc[1]} at 100 % and better "
                        f"than direct deployment from {100 * hit[0]:.3g} % of the target data "
                        f"({hit[1]:.1f} vehicles, {hit[2]:.2f} km); the localized LSTM needs "
                        f"{100 * base:.3g} % for the same level")
                elif not any(p[3] <= 0 for p in pts):
                    entry["note"] = (f"{key[1]} is not within {100 * margin:g} % of {loc[1]} at "
                                     "100 % at any tested amount")
                else:
                    entry["note"] = (f"{key[1]} is never better than direct deployment where it "
                                     f"is within {100 * margin:g} % of {loc[1]} at 100 %: no "
                                     "reduction is claimed")
                per_metric[name] = entry
            out.setdefault(target, {})[mode] = per_metric
    return out


# --------------------------------------------------------------------------- findings
def _verdict_words(v: str | None) -> str:
    return {"better": "better than", "worse": "worse than",
            "indistinguishable": "not distinguishable from"}.get(str(v), "not compared with")


def findings(boot: Bootstrap, agg: dict[str, Any], applicable: dict[str, list[str]],
             verdict_doc: dict[str, Any], ddr: dict[str, Any]) -> dict[str, list[str]]:
    """A few plain sentences per target."""
    out: dict[str, list[str]] = {}
    for target, by_label in agg.items():
        lines: list[str] = []
        names = applicable.get(target, [])
        if not names:
            lines.append("No headline metric differs between the schemes on this target.")
        # the groups by scheme name (dlirl.experiments.schemes), the logged traffic; the labels
        # are the registry's
        replay_key = _find(boot, target, "", "replay", akey="none")
        replay = None if replay_key is None else by_label[replay_key[1]][replay_key[2]]
        idm_key, idm = _find(boot, target, "", "idm"), None
        if idm_key is not None:
            idm_label = by_label[idm_key[1]]
            idm = idm_label.get("f=1") or idm_label[sorted(idm_label)[-1]]
        if replay is not None and idm is not None:
            bad = [m for m in names if m in replay["metrics"] and m in idm["metrics"]
                   and REGISTRY[m].kind in ("distance", "rate", "signed")
                   and abs(replay["metrics"][m]["mean"])
                   > REPLAY_FLOOR * abs(idm["metrics"][m]["mean"]) + 1e-12]
            lines.append(
                "Replay (the logs driven back) stays within "
                f"{100 * REPLAY_FLOOR:g} % of the calibrated IDM on every headline metric."
                if not bad else
                "Replay exceeds " f"{100 * REPLAY_FLOOR:g} % of the calibrated IDM on "
                + ", ".join(bad) + ": part of these errors is measurement, not driving.")
        cross = {k[1] for k in boot.groups if k[0] == target
                 and _scheme(boot, k)["scheme"] == "cross"}
        for label in sorted(lab for lab in verdict_doc.get(target, {}) if lab in cross):
            by_amount = verdict_doc[target][label]
            fr = [(by_label[label][a]["fraction"], a) for a in by_amount
                  if by_label[label][a]["fraction"] is not None]
            if not fr:
                continue
            # the paper's claim at its smallest amount: better than direct deployment and the
            # calibrated IDM with the same data, on the log distance and the speed distribution
            f0, a0 = min(fr)
            said = []
            for m in ("ade", "wasserstein.vx"):
                v = by_amount[a0].get(m, {})
                if m in names:
                    said.append(f"{m}: {_verdict_words(v.get('vs_direct'))} direct deployment, "
                                f"{_verdict_words(v.get('vs_idm'))} the calibrated IDM")
            if said:
                wins = all(by_amount[a0].get(m, {}).get(k) == "better"
                           for m in ("ade", "wasserstein.vx") if m in names
                           for k in ("vs_direct", "vs_idm"))
                lines.append(f"At {100 * f0:.3g} % of the target data, {label} "
                             + ("beats" if wins else "does not beat")
                             + " both direct deployment and the calibrated IDM with the same data "
                             "on ADE and the speed distribution (" + "; ".join(said) + ").")
            f, akey = max(fr)
            tally: dict[str, list[str]] = defaultdict(list)
            for m in names:
                tally[str(by_amount[akey].get(m, {}).get("vs_direct"))].append(m)
            lines.append(
                f"At {100 * f:.3g} % of the target data, {label} is better than direct "
                f"deployment on {len(tally['better'])} of {len(names)} headline metrics"
                + (f" ({', '.join(tally['better'])})" if tally["better"] else "")
                + f", worse on {len(tally['worse'])}"
                + (f" ({', '.join(tally['worse'])})" if tally["worse"] else "")
                + f" and not distinguishable on {len(tally['indistinguishable'])}.")
        for mode, per_metric in ddr.get(target, {}).items():
            reached = [m for m, v in per_metric.items() if v["reached"]]
            lines.append(
                f"Data-dependence reduction ({mode}): reached on {len(reached)} of "
                f"{len(per_metric)} metrics" + (f" ({', '.join(reached)})" if reached else "")
                + "; " + ("not reached elsewhere." if len(reached) < len(per_metric)
                          else "reached everywhere."))
        out[target] = lines
    return out


# ----------------------------------------------------------------------------- vectors
def culture_vector(model: Any) -> dict[str, list[float]]:
    """w of a DLIRL model per axis (the first driver group's where there are several)."""
    lon, lat = model.axes()
    return {"ax": lon.w.detach()[0].tolist(), "ay": lat.w.detach()[0].tolist()}


def culture_vectors(ctx: Context, results: list[dict[str, Any]]) -> dict[str, Any]:
    """The archetype's (source) w per cumulant mode and each target's recalibrated w
    (mean over seeds at the largest cross-cultural fraction)."""
    out: dict[str, Any] = {"source": {}, "targets": {}}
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


def assemble(results: list[dict[str, Any]], s: Settings) -> dict[str, Any]:
    """Everything of metrics.json that comes from the results alone."""
    boot = Bootstrap(results, n=s.bootstrap, confidence=s.confidence)
    agg = aggregate(boot)
    app = applicable_metrics(agg, s.headline)
    names = tuple(dict.fromkeys((*s.headline, *sorted(
        {m for r in results for m in r.get("metrics", {}) if m in REGISTRY}))))
    ver = verdicts(boot, names)
    ddr = data_dependence_reduction(boot, agg, app, s.margin)
    return {
        "headline_metrics": list(s.headline),
        "metric_info": metric_info(),
        "runs": [{"key": r["key"], "run": r["run"], "label": r["label"], "amount": r["amount"],
                  "metrics": {k: v for k, v in r.get("metrics", {}).items()
                              if v is not None and np.isfinite(v)},
                  "sim_totals": r.get("sim_totals", {})}
                 for r in results],
        "aggregates": agg,
        "verdicts": ver,
        "applicable_metrics": app,
        "data_dependence_reduction": ddr,
        "findings": findings(boot, agg, app, ver, ddr),
    }


def build_metrics(cfg: ExperimentConfig, ctx: Context,
                  results: list[dict[str, Any]]) -> dict[str, Any]:
    doc = {"metrics_version": METRICS_VERSION, "dlirl_version": __version__,
           "config": cfg.to_json(), "targets": [t.name for t in cfg.targets]}
    doc.update(assemble(results, settings(cfg)))
    doc["culture_vectors"] = culture_vectors(ctx, results)
    return doc
