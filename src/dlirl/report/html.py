"""The experiment report: one self-contained HTML page (figures embedded as PNG) with the
paper's figures, the data-efficiency curve, the culture vectors and plain statements of what
the numbers show, including where cross-cultural deployment does not beat a baseline."""

from __future__ import annotations

import base64
import html
import io
import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from dlirl.experiments.config import ExperimentConfig
from dlirl.features.samples import Samples
from dlirl.io import atomic_file

if TYPE_CHECKING:
    from dlirl.experiments.runner import Context

#: Figure ids, in page order; the tests check the report for every one.
FIGURES = ("sample_case", "densities", "lane_change", "styles", "ttc", "data_efficiency",
           "culture_vectors")

FigureMaker = Callable[["Context", dict[str, Any], str, list[dict[str, Any]]], Figure | None]

EFFICIENCY_METRICS = ("one_step.rmse_ax", "density_mse.vx", "density_mse.ax", "ttc.rmse")


def _png(fig: Figure) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _figure(fid: str, title: str, fig: Figure | None, caption: str) -> str:
    if fig is None:
        body = f"<p class='missing'>Not available: {html.escape(caption)}</p>"
    else:
        body = (f"<img alt='{html.escape(title)}' src='data:image/png;base64,{_png(fig)}'/>"
                f"<p class='caption'>{html.escape(caption)}</p>")
    return f"<section class='figure' id='fig-{fid}'><h3>{html.escape(title)}</h3>{body}</section>"


def _runs_by(ctx: Context, metrics: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    by: dict[str, list[dict[str, Any]]] = {}
    for r in metrics["runs"]:
        by.setdefault(r["run"]["target"], []).append(r)
    return by


def _pick(runs: list[dict[str, Any]], scheme: str, *, prefer_fraction: float | None = None,
          cumulants: str | None = None) -> dict[str, Any] | None:
    cand = [r for r in runs if r["run"]["scheme"] == scheme and r["run"]["vehicles"] is None
            and (cumulants is None or r["run"]["cumulants"] == cumulants)]
    if not cand:
        return None
    if prefer_fraction is None:
        return min(cand, key=lambda r: (r["run"]["fraction"] or 0.0, r["run"]["seed"]))
    return min(cand, key=lambda r: (abs((r["run"]["fraction"] or 0) - prefer_fraction),
                                    r["run"]["seed"]))


def _rollouts(ctx: Context, run: dict[str, Any]) -> pd.DataFrame:
    return pd.read_parquet(ctx.out / "runs" / run["key"] / "rollouts" / "tracks.parquet")


def _profile(ctx: Context, run: dict[str, Any]) -> dict[str, Any]:
    return dict(json.loads((ctx.out / "runs" / run["key"] / "profile.json").read_text()))


def _reference(ctx: Context, target: str) -> dict[str, Any]:
    return dict(json.loads((ctx.out / "cache" / "reference" / f"{target}.json").read_text()))


# ------------------------------------------------------------------------------ figures
def fig_sample_case(ctx: Context, metrics: dict[str, Any], target: str,
                    runs: list[dict[str, Any]]) -> Figure | None:
    """Paths of the original, cross-cultural and localized drives of one ego, with TTC ahead,
    ax and ay over time (the paper's sample case)."""
    from dlirl.data.dataset import Dataset
    from dlirl.experiments.runner import logged_egos

    cross = _pick(runs, "cross")
    loc = _pick(runs, "localized", prefer_fraction=0.3)
    if cross is None or loc is None:
        return None
    dfc, dfl = _rollouts(ctx, cross), _rollouts(ctx, loc)
    lengths = dfc.groupby(["recording_id", "track_id"]).size()
    rec, track = (str(lengths.idxmax()[0]), int(lengths.idxmax()[1]))  # type: ignore[index]
    ds = Dataset.open(ctx.cultures[target][0])
    log = logged_egos(ds, [f"{rec}/{track}"], 5.0).tracks
    # As for the rollouts: ax/ay = the action a_t, TTC ahead from the features of the logs.
    log = log.assign(ax=log["action_ax"].fillna(log["ax_prev"]),
                     ay=log["action_ay"].fillna(log["ay_prev"]))
    test = Samples.load(Path(ctx.cultures[target][1]) / "test.npz")
    mine = (test.recording_id == rec) & (test.track_id == track)
    ttc = pd.Series(test.states[mine, -1, test.schema.index("ttc_front")], index=test.t[mine])
    log["ttc_front"] = log["t"].map(ttc)
    drives = {"original": log,
              f"cross-cultural ({cross['run']['cumulants']}, {100 * cross['run']['fraction']:.3g} %)":
                  dfc, f"localized ({100 * loc['run']['fraction']:.3g} %)": dfl}
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=False)
    for name, df in drives.items():
        d = df[(df["recording_id"] == rec) & (df["track_id"] == track)].sort_values("t")
        axes[0].plot(d["x"], d["y"], label=name)
        if "ttc_front" in d:
            ttc = d["ttc_front"].where(d["ttc_front"] >= 0)
            axes[1].plot(d["t"], ttc, label=name)
        axes[2].plot(d["t"], d["ax"], label=name)
        axes[3].plot(d["t"], d["ay"], label=name)
    axes[0].set(xlabel="x (m)", ylabel="y (m)", title=f"{target}: vehicle {rec}/{track}")
    axes[1].set(xlabel="t (s)", ylabel="TTC ahead (s)", yscale="log")
    axes[2].set(xlabel="t (s)", ylabel="ax (m/s²)")
    axes[3].set(xlabel="t (s)", ylabel="ay (m/s²)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    return fig


def _compare_profiles(ctx: Context, target: str, runs: list[dict[str, Any]]
                      ) -> tuple[list[dict[str, Any]], list[str]]:
    profiles, labels = [_reference(ctx, target)], ["logs (test)"]
    for scheme, pref in (("direct", None), ("cross", None), ("localized", 1.0)):
        r = _pick(runs, scheme, prefer_fraction=pref)
        if r is not None:
            profiles.append(_profile(ctx, r))
            frac = r["run"]["fraction"]
            labels.append(r["label"] + (f" {100 * frac:.3g} %" if frac else ""))
    return profiles, labels


def _profile_figure(plot_name: str) -> FigureMaker:
    """A per-target figure overlaying the logs' and the main schemes' profiles with one of
    dlirl.culture.plots' functions (densities, styles, TTC)."""

    def make(ctx: Context, metrics: dict[str, Any], target: str,
             runs: list[dict[str, Any]]) -> Figure | None:
        from dlirl.culture import plots

        profiles, labels = _compare_profiles(ctx, target, runs)
        fig: Figure | None = getattr(plots, plot_name)(profiles, labels)
        return fig

    return make


fig_densities = _profile_figure("plot_densities")
fig_styles = _profile_figure("plot_styles")
fig_ttc = _profile_figure("plot_ttc")


def fig_lane_change(ctx: Context, metrics: dict[str, Any], target: str,
                    runs: list[dict[str, Any]]) -> Figure | None:
    """Lane-change frequency of the rollouts over seeds, per scheme and fraction (box plots),
    with the logs' frequency as a line."""
    from dlirl.culture.profile import CultureProfile

    groups: dict[str, list[float]] = {}
    for r in runs:
        if r["run"]["vehicles"] is not None:
            continue
        frac = r["run"]["fraction"]
        key = r["label"] + (f"\n{100 * frac:.3g} %" if frac else "")
        prof = CultureProfile.from_json(_profile(ctx, r))
        groups.setdefault(key, []).append(float(prof.lane_change_frequency))
    if not groups:
        return None
    ref = CultureProfile.from_json(_reference(ctx, target)).lane_change_frequency
    fig, ax = plt.subplots(figsize=(max(8, 0.55 * len(groups)), 4))
    ax.boxplot(list(groups.values()), tick_labels=list(groups.keys()))
    ax.axhline(ref, color="k", ls="--", label=f"logs: {ref:.3f}")
    ax.set(ylabel="lane-change frequency N_c/N_t", title=target)
    ax.tick_params(axis="x", labelrotation=90, labelsize=7)
    ax.legend()
    fig.tight_layout()
    return fig


def fig_data_efficiency(ctx: Context, metrics: dict[str, Any], target: str,
                        runs: list[dict[str, Any]]) -> Figure | None:
    """Error against the amount of target data (km; vehicles on the top axis) per scheme, with
    the direct deployment as a horizontal line and crossovers marked."""
    agg = metrics["aggregates"].get(target, {})
    names = [m for m in EFFICIENCY_METRICS
             if any(m in v["metrics"] for by in agg.values() for v in by.values())]
    if not names:
        return None
    fig, axes = plt.subplots(1, len(names), figsize=(4.6 * len(names), 3.8), squeeze=False)
    for ax, m in zip(axes[0], names, strict=False):
        for label, by_amount in sorted(agg.items()):
            pts = sorted((v["km"], v["vehicles"], v["metrics"][m]["mean"], v["metrics"][m]["std"])
                         for v in by_amount.values() if m in v["metrics"])
            if not pts:
                continue
            km, _, mean, std = (np.array(c) for c in zip(*pts, strict=True))
            if label.startswith("direct"):
                ax.axhline(mean[0], ls=":", label=label)
                continue
            km = np.maximum(km, 1e-3)
            ax.errorbar(km, mean, yerr=std, marker="o", ms=3, capsize=2, label=label)
        ax.set(xscale="log", xlabel="target data (km driven by the training vehicles)",
               ylabel=m, title=target)
        cr = metrics.get("crossovers", {}).get(target, {})
        for info in cr.values():
            if info.get("metric") == m and info.get("localized_overtakes_at_km"):
                ax.axvline(info["localized_overtakes_at_km"], color="grey", alpha=0.5)
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    return fig


def fig_culture_vectors(metrics: dict[str, Any]) -> Figure | None:
    """The source's and each target's culture vector w, side by side, per cumulant mode/axis."""
    cv = metrics.get("culture_vectors", {})
    panels: list[tuple[str, dict[str, list[float]]]] = []
    for mode in sorted({*cv.get("source", {}), *(m for t in cv.get("targets", {}).values()
                                                  for m in t)}):
        src = cv.get("source", {}).get(mode, {})
        for axis in sorted({*src, *(a for t in cv.get("targets", {}).values()
                                    for a in t.get(mode, {}))}):
            series = {}
            if axis in src:
                series["source"] = src[axis]
            for tname, t in cv.get("targets", {}).items():
                if axis in t.get(mode, {}):
                    series[tname] = t[mode][axis]
            panels.append((f"{mode} / {axis}", series))
    if not panels:
        return None
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 2.6 * len(panels)), squeeze=False)
    for ax, (title, series) in zip(axes[:, 0], panels, strict=True):
        width = 0.8 / max(len(series), 1)
        for i, (name, w) in enumerate(series.items()):
            w_arr = np.asarray(w, dtype=float).reshape(-1)
            ax.bar(np.arange(w_arr.size) + i * width, w_arr, width=width, label=name)
        ax.set(title=f"culture vector w: {title}", xlabel="component", ylabel="w")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


# -------------------------------------------------------------------------------- text
def _reduction_text(metrics: dict[str, Any], target: str) -> str:
    ddr = metrics.get("data_dependence_reduction", {}).get(target, {})
    if not ddr:
        return "<p>No data-dependence reduction: the localized reference (100 %) is missing.</p>"
    rows = []
    for mode, per_metric in ddr.items():
        for m, v in sorted(per_metric.items()):
            if m not in EFFICIENCY_METRICS and not m.startswith(("density_mse", "lane_change",
                                                                 "style", "ttc")):
                continue
            if v["reached"]:
                txt = (f"reached at {100 * v['fraction']:.3g} % ({v['vehicles']:.0f} vehicles, "
                       f"{v['km']:.2f} km): reduction {100 * v['reduction']:.1f} %")
            else:
                txt = ("<b>not reached</b> at the tested fractions "
                       f"({', '.join(f'{100 * f:.3g} %' for f in v['tested_fractions'])})")
            rows.append(f"<tr><td>{html.escape(mode)}</td><td>{html.escape(m)}</td>"
                        f"<td>{v['reference_mean']:.4g} ± {v['reference_std']:.2g}</td>"
                        f"<td>{txt}</td></tr>")
    return ("<table><tr><th>cumulants</th><th>metric</th><th>localized 100 % (mean ± std)</th>"
            "<th>cross-cultural within its seed spread</th></tr>" + "".join(rows) + "</table>")


def _verdicts(metrics: dict[str, Any], target: str) -> str:
    """Plain sentences: does cross-cultural deployment at its smallest fraction beat direct
    deployment, the calibrated IDM at the same fraction, and the localized LSTM at its
    smallest fraction and at 100 %?"""
    agg = metrics["aggregates"].get(target, {})

    def at(label: str, fraction: float | None) -> dict[str, Any] | None:
        by = agg.get(label, {})
        if fraction is None:
            return by.get("none")
        return next((v for v in by.values()
                     if v["fraction"] is not None and abs(v["fraction"] - fraction) < 1e-9), None)

    def pct(f: float | None) -> str:
        return "" if f is None else f" at {100 * f:.3g} %"

    out = []
    loc_fracs = sorted(v["fraction"] for v in agg.get("localized LSTM", {}).values()
                       if v["fraction"] is not None)
    for label in sorted(lab for lab in agg if lab.startswith("cross-cultural")):
        mode = label[label.index("(") + 1:-1]
        fracs = sorted(v["fraction"] for v in agg[label].values() if v["fraction"] is not None)
        if not fracs:
            continue
        f = fracs[0]
        cross = at(label, f)
        assert cross is not None
        baselines = [(f"direct ({mode})", None), ("calibrated IDM", f)]
        baselines += [("localized LSTM", lf) for lf in sorted({*loc_fracs[:1], *loc_fracs[-1:]})]
        for m in EFFICIENCY_METRICS:
            if m not in cross["metrics"]:
                continue
            err = cross["metrics"][m]["mean"]
            for base, bf in baselines:
                b = at(base, bf)
                if b is None or m not in b["metrics"]:
                    continue
                ref = b["metrics"][m]["mean"]
                word = "beats" if err < ref else "does <b>not</b> beat"
                out.append(f"<li>{html.escape(m)}: {html.escape(label)}{pct(f)} ({err:.4g}) "
                           f"{word} {html.escape(base)}{pct(bf)} ({ref:.4g}).</li>")
    return "<ul>" + "".join(out) + "</ul>" if out else ""


CSS = """body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}
img{max-width:100%}table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;
padding:3px 6px}.caption{color:#555;font-size:13px}.missing{color:#a00}"""


def write_report(out: Path, cfg: ExperimentConfig, ctx: Context, metrics: dict[str, Any]) -> Path:
    """Write OUT/report.html (self-contained) and return its path."""
    by_target = _runs_by(ctx, metrics)
    parts = [f"<h1>dlirl experiment: {html.escape(cfg.name)}</h1>",
             f"<p>Source culture: <b>{html.escape(cfg.source.name)}</b>. Targets: "
             f"{', '.join(html.escape(t.name) for t in cfg.targets)}. Seeds: {list(cfg.seeds)}. "
             f"{len(metrics['runs'])} runs, every one driven in closed loop on the target's "
             "test vehicles and compared with their logs. All metrics are errors: lower is "
             "better.</p>"]
    for target in metrics["targets"]:
        runs = by_target.get(target, [])
        figs: list[tuple[str, str, FigureMaker, str]]
        parts.append(f"<h2>Target: {html.escape(target)}</h2>")
        parts.append("<h3>What the numbers show</h3>" + _verdicts(metrics, target))
        parts.append("<h3>Data-dependence reduction</h3>" + _reduction_text(metrics, target))
        figs = [
            ("sample_case", "Sample case", fig_sample_case,
             "paths of the original, cross-cultural and localized drives of one test vehicle, "
             "with TTC ahead, ax and ay"),
            ("densities", "Behaviour distributions", fig_densities,
             "ax, ay, vx, vy densities of the logs and of the rollouts"),
            ("lane_change", "Lane-change frequency", fig_lane_change,
             "per scheme and fraction over seeds; dashed: the logs"),
            ("styles", "Driving styles", fig_styles,
             "per-vehicle speed and acceleration, three equal groups, centroids"),
            ("ttc", "TTC densities", fig_ttc,
             "TTC per direction, logs and rollouts"),
            ("data_efficiency", "Data efficiency", fig_data_efficiency,
             "error against target data in km (mean ± std over seeds); grey lines: where the "
             "localized model overtakes the best cross-cultural error"),
        ]
        for fid, title, make, caption in figs:
            try:
                fig = make(ctx, metrics, target, runs)
            except (KeyError, ValueError, FileNotFoundError) as exc:
                fig, caption = None, f"{caption} ({exc})"
            parts.append(_figure(f"{fid}-{target}", title, fig, caption))
    parts.append("<h2>Culture vectors</h2>")
    parts.append(_figure("culture_vectors", "Culture vectors w", fig_culture_vectors(metrics),
                         "the archetype's w (source) and each target's recalibrated w"))
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>dlirl report: "
            f"{html.escape(cfg.name)}</title><style>{CSS}</style></head><body>"
            + "\n".join(parts) + "</body></html>")
    path = out / "report.html"
    with atomic_file(path) as fh:
        fh.write(page)
    return path
