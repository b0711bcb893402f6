"""The report's figures (matplotlib, Agg), each drawn from metrics.json and the files of an
experiment folder (see docs/experiments.md). A figure whose inputs are missing raises
``Missing`` with what is missing; the page then says "Not available: ..." instead."""

from __future__ import annotations

import base64
import io
import json
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter

from dlirl.experiments.schemes import AGENTS_SUFFIX
from dlirl.experiments.workspace import FeaturesDir, Workspace

#: Label suffix of the runs whose surrounding traffic are reactive IDM followers.
IDM_AGENTS_SUFFIX = AGENTS_SUFFIX["idm"]


class Missing(Exception):
    """An input of a figure is not in the experiment folder (or not in metrics.json)."""


@dataclass(frozen=True)
class Sources:
    """Where the figures read from: the experiment folder and, when the runner calls, each
    target's dataset and features folders (``Context.cultures``)."""

    ws: Workspace
    cultures: Mapping[str, tuple[str, str, bool]] = field(default_factory=dict)

    def name(self, p: Path) -> str:
        """``p`` as OUT/...; run keys and target names come from metrics.json, so none may
        lead outside OUT."""
        rel = Path(os.path.relpath(p, self.ws.out)).as_posix()
        if not p.resolve().is_relative_to(self.ws.out.resolve()):
            raise Missing(f"{rel!r} is not a path inside the experiment folder")
        return f"OUT/{rel}"

    def existing(self, p: Path) -> Path:
        """``p`` where it is a file inside OUT; else Missing saying which."""
        shown = self.name(p)
        if not p.is_file():
            raise Missing(f"{shown} is missing")
        return p

    def read_json(self, p: Path) -> dict[str, Any]:
        return dict(json.loads(self.existing(p).read_text()))

    def read_parquet(self, p: Path) -> pd.DataFrame:
        return pd.read_parquet(self.existing(p))


FigureMaker = Callable[[Sources, dict[str, Any], str, list[dict[str, Any]]], Figure]


def png(fig: Figure) -> str:
    """The figure as base64 PNG (closed afterwards)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def split_label(label: str) -> tuple[str, str]:
    """('cross-cultural (state)', 'idm') for 'cross-cultural (state) | idm agents'."""
    if label.endswith(IDM_AGENTS_SUFFIX):
        return label[: -len(IDM_AGENTS_SUFFIX)], "idm"
    return label, "log"


def interval(stat: Mapping[str, Any]) -> tuple[float, float]:
    """The stat's interval (lo, hi); mean ± std where metrics.json has none."""
    mean, std = float(stat["mean"]), float(stat.get("std") or 0.0)
    lo, hi = stat.get("lo"), stat.get("hi")
    return (mean - std if lo is None else float(lo)), (mean + std if hi is None else float(hi))


def _agents(run: dict[str, Any]) -> str:
    return str(run["run"].get("agents") or "log")


def _pick(runs: list[dict[str, Any]], scheme: str, *, prefer_fraction: float | None = None
          ) -> dict[str, Any]:
    """The run of ``scheme`` at a fraction (the smallest, or the one nearest
    ``prefer_fraction``), the first seed, with the logged traffic where the experiment has it."""
    cand = [r for r in runs if r["run"]["scheme"] == scheme and r["run"]["vehicles"] is None]
    logged = [r for r in cand if _agents(r) == "log"]
    cand = logged or cand
    if not cand:
        raise Missing(f"no {scheme!r} run")
    target = 0.0 if prefer_fraction is None else prefer_fraction
    return min(cand, key=lambda r: (abs((r["run"]["fraction"] or 0.0) - target),
                                    r["run"]["seed"]))


def _rollouts(src: Sources, run: dict[str, Any]) -> pd.DataFrame:
    return src.read_parquet(src.ws.run(str(run["key"])).tracks)


def _profile(src: Sources, run: dict[str, Any]) -> dict[str, Any]:
    return src.read_json(src.ws.run(str(run["key"])).profile)


def _reference(src: Sources, target: str) -> dict[str, Any]:
    return src.read_json(src.ws.cache.reference(target).profile)


def _logged_drive(src: Sources, target: str, rec: str, track: int) -> pd.DataFrame:
    """The logged drive of one test ego at the decision rate, with ax/ay the action of each
    step and TTC ahead: from the cached reference drives table, else from the dataset."""
    ref = src.ws.cache.reference(target).drives
    shown = src.name(ref)
    if ref.is_file():
        df = pd.read_parquet(ref)
        return df[(df["recording_id"].astype(str) == rec) & (df["track_id"] == track)]
    if target not in src.cultures:
        raise Missing(f"{shown} (the logged drives of the test egos) is missing")
    from dlirl.data.dataset import Dataset
    from dlirl.experiments.runner import logged_egos
    from dlirl.features.samples import Samples

    ds_path, feat_path, _ = src.cultures[target]
    log = logged_egos(Dataset.open(ds_path), [f"{rec}/{track}"], 5.0).tracks
    # As for the rollouts: ax/ay = the action a_t, TTC ahead from the features of the logs.
    log = log.assign(ax=log["action_ax"].fillna(log["ax_prev"]),
                     ay=log["action_ay"].fillna(log["ay_prev"]))
    test = Samples.load(FeaturesDir(Path(feat_path)).split("test"))
    mine = (test.recording_id == rec) & (test.track_id == track)
    ttc = pd.Series(test.states[mine, -1, test.schema.index("ttc_front")], index=test.t[mine])
    log["ttc_front"] = log["t"].map(ttc)
    return log


# ------------------------------------------------------------------------------ figures
def fig_sample_case(src: Sources, metrics: dict[str, Any], target: str,
                    runs: list[dict[str, Any]]) -> Figure:
    """Paths of the original, cross-cultural and localized drives of one ego, with TTC ahead,
    ax and ay over time (the paper's sample case)."""
    cross = _pick(runs, "cross")
    loc = _pick(runs, "localized", prefer_fraction=0.3)
    dfc, dfl = _rollouts(src, cross), _rollouts(src, loc)
    if dfc.empty:
        raise Missing("the cross-cultural rollouts are empty")
    lengths = dfc.groupby(["recording_id", "track_id"]).size()
    longest: tuple[Any, Any] = lengths.idxmax()  # type: ignore[assignment]
    rec, track = str(longest[0]), int(longest[1])
    log = _logged_drive(src, target, rec, track)
    frac_c, frac_l = cross["run"]["fraction"] or 0.0, loc["run"]["fraction"] or 0.0
    drives = {"original": log,
              f"cross-cultural ({cross['run'].get('cumulants')}, {100 * frac_c:.3g} %)": dfc,
              f"localized ({100 * frac_l:.3g} %)": dfl}
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=False)
    for name, df in drives.items():
        d = df[(df["recording_id"].astype(str) == rec) & (df["track_id"] == track)]
        d = d.sort_values("t")
        axes[0].plot(d["x"], d["y"], label=name)
        if "ttc_front" in d:
            axes[1].plot(d["t"], d["ttc_front"].where(d["ttc_front"] >= 0), label=name)
        axes[2].plot(d["t"], d["ax"], label=name)
        axes[3].plot(d["t"], d["ay"], label=name)
    axes[0].set(xlabel="x (m)", ylabel="y (m)", title=f"vehicle {rec}/{track}")
    axes[1].set(xlabel="t (s)", ylabel="TTC ahead (s)", yscale="log")
    axes[2].set(xlabel="t (s)", ylabel="ax (m/s²)")
    axes[3].set(xlabel="t (s)", ylabel="ay (m/s²)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    return fig


def _compare_profiles(src: Sources, target: str, runs: list[dict[str, Any]]
                      ) -> tuple[list[dict[str, Any]], list[str]]:
    profiles, labels = [_reference(src, target)], ["logs (test)"]
    for scheme, pref in (("direct", None), ("cross", None), ("localized", 1.0)):
        try:
            r = _pick(runs, scheme, prefer_fraction=pref)
        except Missing:
            continue
        profiles.append(_profile(src, r))
        frac = r["run"]["fraction"]
        labels.append(str(r["label"]) + (f" {100 * frac:.3g} %" if frac else ""))
    return profiles, labels


def _profile_figure(plot_name: str) -> FigureMaker:
    """A per-target figure overlaying the logs' and the main schemes' profiles with one of
    dlirl.culture.plots' functions (densities, styles, TTC)."""

    def make(src: Sources, metrics: dict[str, Any], target: str,
             runs: list[dict[str, Any]]) -> Figure:
        from dlirl.culture import plots

        profiles, labels = _compare_profiles(src, target, runs)
        fig: Figure = getattr(plots, plot_name)(profiles, labels)
        return fig

    return make


fig_densities = _profile_figure("plot_densities")
fig_styles = _profile_figure("plot_styles")
fig_ttc = _profile_figure("plot_ttc")


def fig_lane_change(src: Sources, metrics: dict[str, Any], target: str,
                    runs: list[dict[str, Any]]) -> Figure:
    """Lane-change frequency of the rollouts over seeds, per scheme and fraction (box plots),
    with the logs' frequency as a line."""
    from dlirl.culture.profile import CultureProfile

    groups: dict[str, list[float]] = {}
    for r in runs:
        if r["run"]["vehicles"] is not None:
            continue
        frac = r["run"]["fraction"]
        key = str(r["label"]) + (f"\n{100 * frac:.3g} %" if frac else "")
        prof = CultureProfile.from_json(_profile(src, r))
        groups.setdefault(key, []).append(float(prof.lane_change_frequency))
    if not groups:
        raise Missing("no runs at a fraction of the target data")
    ref = CultureProfile.from_json(_reference(src, target)).lane_change_frequency
    fig, ax = plt.subplots(figsize=(max(8, 0.55 * len(groups)), 4))
    ax.boxplot(list(groups.values()), tick_labels=list(groups.keys()))
    ax.axhline(ref, color="k", ls="--", label=f"logs: {ref:.3f}")
    ax.set(ylabel="lane-change frequency N_c/N_t")
    ax.tick_params(axis="x", labelrotation=90, labelsize=7)
    ax.legend()
    fig.tight_layout()
    return fig


def efficiency_series(by_label: Mapping[str, Any], metric: str
                      ) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per scheme label of one agents setting: (km, mean, lo, hi) over its amounts, sorted by
    km. Schemes without target data (direct, replay) have one point at km 0."""
    out = {}
    for label, by_amount in by_label.items():
        pts = []
        for v in by_amount.values():
            stat = v.get("metrics", {}).get(metric)
            if stat is None or stat.get("mean") is None:
                continue
            pts.append((float(v.get("km") or 0.0), float(stat["mean"]), *interval(stat)))
        if pts:
            arr = np.array(sorted(pts))
            out[label] = (arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3])
    return out


def fig_data_efficiency(metric_names: list[str]) -> FigureMaker:
    """The headline metrics against the kilometres of target data, one panel per metric: the
    mean and its interval band per scheme; schemes without target data as horizontal lines."""

    def make(src: Sources, metrics: dict[str, Any], target: str,
             runs: list[dict[str, Any]]) -> Figure:
        agg = metrics.get("aggregates", {}).get(target, {})
        groups: dict[str, dict[str, Any]] = {}
        for label, by_amount in agg.items():
            base, agents = split_label(label)
            groups.setdefault(agents, {})[base] = by_amount
        # One agents setting: the logged traffic where the experiment has it.
        by_label = groups.get("log") or next(iter(groups.values()), {})
        panels = [(m, s) for m in metric_names if (s := efficiency_series(by_label, m))]
        if not panels:
            raise Missing("no headline metric has values")
        info = metrics.get("metric_info", {})
        ncol = min(3, len(panels))
        nrow = -(-len(panels) // ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(4.8 * ncol, 3.6 * nrow), squeeze=False)
        for ax in axes.flat[len(panels):]:
            ax.set_visible(False)
        for ax, (m, series) in zip(axes.flat, panels, strict=False):
            for i, (label, (km, mean, lo, hi)) in enumerate(sorted(series.items())):
                color = f"C{i % 10}"
                if km.max() <= 0.0:
                    ax.axhline(mean[0], color=color, ls=":", label=label)
                    ax.axhspan(lo[0], hi[0], color=color, alpha=0.08)
                    continue
                keep = km > 0.0
                ax.plot(km[keep], mean[keep], marker="o", ms=3, color=color, label=label)
                ax.fill_between(km[keep], lo[keep], hi[keep], color=color, alpha=0.2)
            unit = info.get(m, {}).get("unit")
            ax.xaxis.set_minor_formatter(NullFormatter())
            ax.set(xscale="log", xlabel="target data (km driven by the training vehicles)",
                   ylabel=f"{m} ({unit})" if unit else m, title=m)
        axes.flat[0].legend(fontsize=6)
        fig.tight_layout()
        return fig

    return make


def fig_culture_vectors(metrics: dict[str, Any]) -> Figure:
    """The source's and each target's culture vector w, side by side, per cumulant mode/axis."""
    cv = metrics.get("culture_vectors", {})
    targets = cv.get("targets", {})
    panels: list[tuple[str, dict[str, list[float]]]] = []
    for mode in sorted({*cv.get("source", {}), *(m for t in targets.values() for m in t)}):
        src = cv.get("source", {}).get(mode, {})
        for axis in sorted({*src, *(a for t in targets.values() for a in t.get(mode, {}))}):
            series = {}
            if axis in src:
                series["source"] = src[axis]
            for tname, t in targets.items():
                if axis in t.get(mode, {}):
                    series[tname] = t[mode][axis]
            panels.append((f"{mode} / {axis}", series))
    if not panels:
        raise Missing("metrics.json has no culture vectors")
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
