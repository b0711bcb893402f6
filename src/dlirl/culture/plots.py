"""Figures of one or several culture profiles (matplotlib, Agg): densities of ax, ay, vx, vy;
the driving-style scatter with centroids; TTC densities per direction.

Each function takes a profile or a list of profiles (CultureProfile or their JSON dicts) with
labels, returns the figure and, given ``path``, also writes it as PNG.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from dlirl.culture.profile import STYLES, CultureProfile, as_profile, bin_centres
from dlirl.features.schema import DIRECTIONS
from dlirl.io import atomic_file

ProfileLike = CultureProfile | dict[str, Any]
_UNITS = {"ax": "m/s²", "ay": "m/s²", "vx": "m/s", "vy": "m/s"}
_STYLE_MARKERS = {"conservative": "o", "moderate": "s", "aggressive": "^"}


def _norm(profiles: ProfileLike | Sequence[ProfileLike], labels: Sequence[str] | None
          ) -> tuple[list[CultureProfile], list[str]]:
    if isinstance(profiles, CultureProfile | dict):
        profiles = [profiles]
    ps = [as_profile(p) for p in profiles]
    if labels is None:
        labels = [p.label for p in ps]
    if len(labels) != len(ps):
        raise ValueError(f"{len(ps)} profiles but {len(labels)} labels")
    return ps, list(labels)


def _save(fig: Figure, path: str | Path | None) -> Figure:
    if path is not None:
        with atomic_file(path, "wb") as fh:
            fig.savefig(fh, format="png", dpi=100, bbox_inches="tight")
    return fig


def plot_densities(profiles: ProfileLike | Sequence[ProfileLike],
                   labels: Sequence[str] | None = None, *, path: str | Path | None = None
                   ) -> Figure:
    """Densities of ax, ay, vx, vy, one line per profile; with two or more profiles the
    difference of each to the first is drawn on a right axis (as in the paper)."""
    ps, labels = _norm(profiles, labels)
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    for ax, q in zip(axes, ("ax", "ay", "vx", "vy"), strict=True):
        ref = np.asarray(ps[0].densities[q]["density"])
        lo_i, hi_i = _support(ps, q)
        for p, lab in zip(ps, labels, strict=True):
            d = p.densities[q]
            c = bin_centres(d)
            ax.plot(c[lo_i:hi_i], np.asarray(d["density"])[lo_i:hi_i], label=lab)
        if len(ps) > 1:
            twin = ax.twinx()
            for p, lab in zip(ps[1:], labels[1:], strict=True):
                d = p.densities[q]
                twin.plot(bin_centres(d)[lo_i:hi_i],
                          (np.asarray(d["density"]) - ref)[lo_i:hi_i], ls=":", lw=1,
                          label=f"{lab} − {labels[0]}")
            twin.set_ylabel("difference", fontsize=8)
            twin.tick_params(labelsize=7)
        ax.set(xlabel=f"{q} ({_UNITS[q]})", ylabel="density")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def _support(ps: list[CultureProfile], q: str) -> tuple[int, int]:
    """Index range of the bins where any profile has density (with a margin)."""
    nz = np.zeros(len(ps[0].densities[q]["density"]), dtype=bool)
    for p in ps:
        nz |= np.asarray(p.densities[q]["density"]) > 0
    if not nz.any():
        return 0, nz.size
    idx = np.flatnonzero(nz)
    return max(int(idx[0]) - 2, 0), min(int(idx[-1]) + 3, nz.size)


def plot_styles(profiles: ProfileLike | Sequence[ProfileLike],
                labels: Sequence[str] | None = None, *, path: str | Path | None = None
                ) -> Figure:
    """Per-vehicle mean speed against mean |acceleration|, coloured by profile, marked by
    style, with each profile's three centroids as crosshairs."""
    ps, labels = _norm(profiles, labels)
    fig, ax = plt.subplots(figsize=(7, 5.5))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (p, lab) in enumerate(zip(ps, labels, strict=True)):
        col = colours[i % len(colours)]
        pts = p.styles["points"]
        v, a, g = (np.asarray(pts["v"]), np.asarray(pts["a"]), np.asarray(pts["group"]))
        for k, s in enumerate(STYLES):
            sel = g == k
            ax.scatter(v[sel], a[sel], s=6, alpha=0.35, color=col, marker=_STYLE_MARKERS[s],
                       label=f"{lab}: {s}")
        for s in STYLES:
            c = p.styles["centroids"][s]
            if c["v"] is not None:
                ax.plot(c["v"], c["a"], marker="+", ms=18, mew=2, color=col)
    ax.set(xlabel="mean speed v (m/s)", ylabel="mean |a| (m/s²)", title="driving styles")
    ax.legend(fontsize=7, markerscale=2)
    fig.tight_layout()
    return _save(fig, path)


def plot_ttc(profiles: ProfileLike | Sequence[ProfileLike],
             labels: Sequence[str] | None = None, *, path: str | Path | None = None
             ) -> Figure:
    """TTC densities in the 8 directions and of the averaged TTC, one line per profile."""
    ps, labels = _norm(profiles, labels)
    fig, axes = plt.subplots(3, 3, figsize=(13, 9))
    panels = [*DIRECTIONS, "average"]
    for ax, name in zip(axes.flat, panels, strict=True):
        for p, lab in zip(ps, labels, strict=True):
            d = p.ttc_avg if name == "average" else p.ttc[name]
            share = "" if name == "average" else f" ({100 * d.get('present_share', 0):.0f} %)"
            ax.plot(bin_centres(d), d["density"], label=f"{lab}{share}")
        ax.set_title(f"TTC {name.replace('_', ' ')}", fontsize=10)
        ax.set(xlabel="TTC (s)", ylabel="density")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def write_plots(profiles: ProfileLike | Sequence[ProfileLike], out_dir: str | Path,
                labels: Sequence[str] | None = None) -> list[Path]:
    """densities.png, styles.png and ttc.png in ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, fn in (("densities", plot_densities), ("styles", plot_styles), ("ttc", plot_ttc)):
        fig = fn(profiles, labels, path=out / f"{name}.png")
        plt.close(fig)
        paths.append(out / f"{name}.png")
    return paths
