"""The culture profile of a canonical dataset (real logs or simulator rollouts, same code).

The paper's four facets, plus what the field expects beside them:

* behaviour distributions: densities of ax, ay, vx, vy on the fixed bins of ``BINS``;
* lane-change frequency N_c / N_t: the share of trajectories with at least one lane change
  (a change of lane_id between two nonzero lanes; frames off the lanes, lane 0, are ignored);
* driving styles: per vehicle the mean speed v_i = mean |(vx, vy)| and mean acceleration
  a_i = mean |(ax, ay)|; score v_i²/σ_v² + a_i²/σ_a² with σ the standard deviations over the
  dataset's vehicles; three equal groups by score (conservative = lowest third, moderate,
  aggressive); centroids (mean v, mean a) per group in m/s and m/s²; up to ``MAX_POINTS``
  per-vehicle points (a seeded subsample) kept for the scatter plot;
* safety: TTC densities per direction (over frames where that neighbour is present, TTC below
  TTC_CAP; the share of present-but-not-closing frames is kept beside), the mean TTC over the
  present directions per frame (``ttc_avg``, computable for logs and rollouts alike) and the
  paper's averaged TTC (``ttc_paper``, Methods: mean over present directions of
  d_x/|Δv_x| + d_y/|Δv_y|, with d the centre distances; a term with |Δv| < 1e-3 m/s, or above
  TTC_CAP, counts as TTC_CAP, since the vehicles do not meet along that axis);
* time headway: front bumper gap / own speed where a leader is present and vx > 1 m/s (data
  with TTC columns: from a ``gap_front`` column if there is one, else empty);
* share of time (rows) in each lane; collision and off-road counts of rollouts (meta.extra).

Where the data come from: at the native rate (``rate_hz=None``) the dataset's own vx, vy, ax,
ay columns; with ``rate_hz`` the rows are first resampled (``features.resample``), so vx is the
backward difference of positions and ax the action a_t. TTC comes from ``ttc_<direction>``
columns where the dataset has them (simulator rollouts: TTC in the ego's simulated world), else
from ``compute_state`` on the dataset's frames, thinned to at most 5 Hz (every k-th frame of a
recording) to keep profiling fast; the TTC densities do not need 25 frames a second.
``vehicles`` restricts the statistics to some vehicles while their neighbours still come from
the whole dataset (the reference profile of a set of logged egos).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from dlirl.data.dataset import Dataset
from dlirl.errors import DataFormatError
from dlirl.features.resample import resample
from dlirl.features.schema import DIRECTIONS, TTC_ABSENT, TTC_CAP
from dlirl.features.state import (
    gaps_and_closing,
    headway_from_gaps,
    neighbour_rows,
    paper_ttc,
    ttc_from_gaps,
    world_from_rows,
)
from dlirl.io import read_json, write_json

PROFILE_VERSION = 1

#: Fixed bins (lo, hi, width) per quantity, in SI units: every profile uses the same grid, so
#: two profiles compare bin by bin.
BINS: dict[str, tuple[float, float, float]] = {
    "ax": (-6.0, 6.0, 0.1),  # m/s²
    "ay": (-3.0, 3.0, 0.05),  # m/s²
    "vx": (0.0, 60.0, 0.5),  # m/s
    "vy": (-3.0, 3.0, 0.05),  # m/s
    "ttc": (0.0, TTC_CAP, 1.0),  # s, per direction and ttc_avg
    "ttc_paper": (0.0, 2.0 * TTC_CAP, 2.0),  # s, two capped terms per direction
    "time_headway": (0.0, 10.0, 0.1),  # s
}
STYLES = ("conservative", "moderate", "aggressive")
MAX_POINTS = 5000  # per-vehicle style points kept for the scatter plot
TTC_RATE_HZ = 5.0  # frames for the TTC statistics are thinned to at most this rate


def density(values: np.ndarray, quantity: str) -> dict[str, Any]:
    """Density of ``values`` on the fixed bins of ``BINS[quantity]`` (NaNs dropped).

    ``density`` integrates to the share of values inside [lo, hi); ``below``/``above`` hold the
    shares outside. ``mean``/``std`` are of all values (None when there are none).
    """
    lo, hi, width = BINS[quantity]
    nb = round((hi - lo) / width)
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    n = int(v.size)
    idx = np.floor((v - lo) / width).astype(np.int64)
    inside = (idx >= 0) & (idx < nb)
    counts = np.bincount(idx[inside], minlength=nb)[:nb]
    dens = counts / (n * width) if n else np.zeros(nb)
    return {"lo": lo, "hi": hi, "width": width, "n": n,
            "density": [float(d) for d in dens],
            "below": float((idx < 0).sum() / n) if n else 0.0,
            "above": float((idx >= nb).sum() / n) if n else 0.0,
            "mean": float(v.mean()) if n else None, "std": float(v.std()) if n else None}


def bin_centres(d: dict[str, Any]) -> np.ndarray:
    """Centres of the bins of a density dict."""
    nb = len(d["density"])
    return float(d["lo"]) + float(d["width"]) * (np.arange(nb) + 0.5)


@dataclass
class CultureProfile:
    """A culture profile; ``to_json``/``from_json`` give the documented JSON (docs/profile.md,
    ``dlirl.culture.schema.PROFILE_SCHEMA``)."""

    label: str
    source_format: str
    rate_hz: float | None  # None: native frames
    n_rows: int
    n_vehicles: int
    densities: dict[str, dict[str, Any]]  # ax, ay, vx, vy
    lane_change_frequency: float  # N_c / N_t
    lane_changes_per_vehicle: float
    styles: dict[str, Any]
    ttc: dict[str, dict[str, Any]]  # per direction: density + presence/not-closing shares
    ttc_avg: dict[str, Any]
    ttc_paper: dict[str, Any] | None
    ttc_source: str  # "columns" or "frames"
    time_headway: dict[str, Any]
    lane_share: dict[str, float]
    safety: dict[str, Any] | None = None
    version: int = PROFILE_VERSION
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "profile_version": self.version, "label": self.label,
            "source_format": self.source_format, "rate_hz": self.rate_hz,
            "n_rows": self.n_rows, "n_vehicles": self.n_vehicles,
            "densities": self.densities,
            "lane_change": {"frequency": self.lane_change_frequency,
                            "per_vehicle": self.lane_changes_per_vehicle},
            "styles": self.styles, "ttc": self.ttc, "ttc_avg": self.ttc_avg,
            "ttc_paper": self.ttc_paper, "ttc_source": self.ttc_source,
            "time_headway": self.time_headway, "lane_share": self.lane_share,
            "safety": self.safety, "extra": self.extra,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any], *, file: object = None) -> CultureProfile:
        from dlirl.culture.schema import PROFILE_SCHEMA, check

        check(d, PROFILE_SCHEMA, what="culture profile", file=file)
        return cls(
            label=d["label"], source_format=d["source_format"], rate_hz=d["rate_hz"],
            n_rows=int(d["n_rows"]), n_vehicles=int(d["n_vehicles"]),
            densities=d["densities"],
            lane_change_frequency=float(d["lane_change"]["frequency"]),
            lane_changes_per_vehicle=float(d["lane_change"]["per_vehicle"]),
            styles=d["styles"], ttc=d["ttc"], ttc_avg=d["ttc_avg"], ttc_paper=d["ttc_paper"],
            ttc_source=d["ttc_source"], time_headway=d["time_headway"],
            lane_share={str(k): float(v) for k, v in d["lane_share"].items()},
            safety=d.get("safety"), version=int(d["profile_version"]),
            extra=dict(d.get("extra") or {}),
        )

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> CultureProfile:
        d = read_json(path, what="profile")
        return cls.from_json(d, file=path)


def as_profile(p: CultureProfile | dict[str, Any]) -> CultureProfile:
    """A CultureProfile from itself or its JSON dict."""
    return p if isinstance(p, CultureProfile) else CultureProfile.from_json(p)


# ---------------------------------------------------------------------------- pieces
def _track_starts(rec: np.ndarray, tid: np.ndarray) -> np.ndarray:
    """Index of the first row of each track (rows sorted by recording, track)."""
    new = np.ones(rec.size, dtype=bool)
    if rec.size > 1:
        new[1:] = (rec[1:] != rec[:-1]) | (tid[1:] != tid[:-1])
    return np.flatnonzero(new)


def lane_changes(rec: np.ndarray, tid: np.ndarray, lane: np.ndarray) -> np.ndarray:
    """Lane changes per track (changes of lane_id between nonzero lanes), in track order."""
    starts = _track_starts(rec, tid)
    track = np.repeat(np.arange(starts.size), np.diff(np.append(starts, rec.size)))
    on = lane > 0
    ln, tr = lane[on], track[on]
    change = np.zeros(ln.size, dtype=np.int64)
    if ln.size > 1:
        change[1:] = (tr[1:] == tr[:-1]) & (ln[1:] != ln[:-1])
    return np.bincount(tr, weights=change, minlength=starts.size).astype(np.int64)


def driving_styles(speed: np.ndarray, accel: np.ndarray, starts: np.ndarray,
                   *, seed: int = 0) -> dict[str, Any]:
    """Per-vehicle styles from per-row speed and |acceleration| (tracks start at ``starts``)."""
    counts = np.diff(np.append(starts, speed.size))
    ok_a = np.isfinite(accel)
    v = np.add.reduceat(speed, starts) / counts if starts.size else np.zeros(0)
    a_sum = np.add.reduceat(np.where(ok_a, accel, 0.0), starts) if starts.size else np.zeros(0)
    a_n = np.add.reduceat(ok_a.astype(np.int64), starts) if starts.size else np.zeros(0)
    a = a_sum / np.maximum(a_n, 1)
    sv = float(v.std()) if v.size else 0.0
    sa = float(a.std()) if a.size else 0.0
    # a quantity that does not vary between vehicles (σ ~ rounding noise) does not rank them
    score = (v / sv) ** 2 if sv > 1e-9 else np.zeros_like(v)
    score = score + ((a / sa) ** 2 if sa > 1e-9 else 0.0)
    # three equal groups by rank (stable: ties keep vehicle order)
    rank = np.empty(v.size, dtype=np.int64)
    rank[np.argsort(score, kind="stable")] = np.arange(v.size)
    group = (3 * rank) // max(v.size, 1)
    srt = np.sort(score)
    thresholds = [float(srt[(k * v.size) // 3]) if v.size >= 3 else None for k in (1, 2)]
    centroids: dict[str, Any] = {}
    for k, name in enumerate(STYLES):
        sel = group == k
        centroids[name] = {"v": float(v[sel].mean()) if sel.any() else None,
                           "a": float(a[sel].mean()) if sel.any() else None,
                           "n": int(sel.sum())}
    keep = np.arange(v.size)
    if v.size > MAX_POINTS:
        keep = np.sort(np.random.default_rng(seed).choice(v.size, MAX_POINTS, replace=False))
    return {"sigma_v": sv, "sigma_a": sa, "thresholds": thresholds, "centroids": centroids,
            "points": {"v": [float(x) for x in v[keep]], "a": [float(x) for x in a[keep]],
                       "group": [int(g) for g in group[keep]]}}


def _thin_mask(df: pd.DataFrame, dataset: Dataset, codes: np.ndarray, names: Sequence[str],
               rate_hz: float) -> np.ndarray:
    """Rows of every k-th frame of each recording, k = floor(frame_rate / rate_hz) (>= 1)."""
    ks = np.array([max(1, int(dataset.meta.recordings[str(r)].frame_rate // rate_hz))
                   for r in names], dtype=np.int64)
    if (ks == 1).all():
        return np.ones(len(df), dtype=bool)
    frame = df["frame"].to_numpy(np.int64)
    f0 = np.full(len(names), np.iinfo(np.int64).max)
    np.minimum.at(f0, codes, frame)
    return np.asarray((frame - f0[codes]) % ks[codes] == 0)


def _ttc_stats(df: pd.DataFrame, dataset: Dataset, focus: np.ndarray | None,
               codes: np.ndarray, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, str]:
    """TTC [M, 8], the paper's averaged TTC [M] (or None) and headway [M] (or None) of the
    profiled rows, and where the TTC came from."""
    cols = [f"ttc_{d}" for d in DIRECTIONS]
    if all(c in df.columns for c in cols):
        sel = df if focus is None else df.loc[focus]
        # rollouts carry the paper's TTC as measured in the simulated worlds
        paper = sel["ttc_paper"].to_numpy(np.float64) if "ttc_paper" in sel.columns else None
        return sel[cols].to_numpy(np.float64), paper, None, "columns"
    thin_mask = _thin_mask(df, dataset, codes, names, TTC_RATE_HZ)
    rows = df.loc[thin_mask] if not thin_mask.all() else df
    world = world_from_rows(rows, dataset.meta, recording_codes=(codes[thin_mask], names))
    nb = neighbour_rows(world)
    gaps, closing = gaps_and_closing(world, nb)
    ttc = ttc_from_gaps(gaps, closing)
    paper = paper_ttc(world, nb)  # centre distances over relative speeds, both axes
    headway = headway_from_gaps(np.where(nb[:, 0] >= 0, gaps[:, 0], np.nan), world.vx)
    if focus is not None:
        keep = focus[thin_mask]
        ttc, paper, headway = ttc[keep], paper[keep], headway[keep]
    return ttc, paper, headway, "frames"


def _focus_mask(df: pd.DataFrame, vehicles: Sequence[str]) -> np.ndarray:
    keys = df["recording_id"].astype(str).to_numpy().astype("U") + "/" + df["track_id"].astype(
        str).to_numpy().astype("U")
    return np.isin(keys, np.asarray(list(vehicles), dtype=str))


def profile(dataset: Dataset, *, rate_hz: float | None = None,
            vehicles: Sequence[str] | None = None, label: str | None = None,
            seed: int = 0) -> CultureProfile:
    """The culture profile of ``dataset`` (see the module doc for every facet)."""
    df = resample(dataset, rate_hz) if rate_hz is not None else dataset.tracks
    if rate_hz is not None:  # the action a_t as the acceleration; a track's last frame: a_{t-1}
        df = df.assign(ax=df["action_ax"].fillna(df["ax_prev"]),
                       ay=df["action_ay"].fillna(df["ay_prev"]))
    focus = _focus_mask(df, vehicles) if vehicles is not None else None
    if focus is not None and not focus.any():
        raise DataFormatError("none of the given vehicles is in the dataset")
    codes_, names_ = pd.factorize(df["recording_id"])
    codes = np.asarray(codes_, dtype=np.int64)
    names = [str(r) for r in names_]
    ttc, paper, headway, ttc_source = _ttc_stats(df, dataset, focus, codes, names)
    sel = df if focus is None else df.loc[focus]
    rec = codes if focus is None else codes[focus]
    tid = sel["track_id"].to_numpy(np.int64)
    vx, vy = sel["vx"].to_numpy(np.float64), sel["vy"].to_numpy(np.float64)
    ax, ay = sel["ax"].to_numpy(np.float64), sel["ay"].to_numpy(np.float64)
    lane = sel["lane_id"].to_numpy(np.int64)
    starts = _track_starts(rec, tid)
    n_veh = int(starts.size)
    lc = lane_changes(rec, tid, lane)
    styles = driving_styles(np.hypot(vx, vy), np.hypot(ax, ay), starts, seed=seed)

    ttc_json: dict[str, dict[str, Any]] = {}
    n_frames = max(ttc.shape[0], 1)
    for k, d in enumerate(DIRECTIONS):
        t = ttc[:, k]
        present = t != TTC_ABSENT
        closing = present & (t < TTC_CAP)
        dens = density(t[present], "ttc")
        dens["present_share"] = float(present.sum() / n_frames)
        dens["not_closing_share"] = float((present & ~closing).sum() / max(present.sum(), 1))
        ttc_json[d] = dens
    present_all = ttc != TTC_ABSENT
    n_present = present_all.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        avg = np.where(n_present > 0, np.where(present_all, ttc, 0.0).sum(axis=1) / n_present,
                       np.nan)
    lanes, counts = np.unique(lane, return_counts=True)
    safety = _safety(dataset)
    return CultureProfile(
        label=label or dataset.meta.culture, source_format=dataset.meta.source_format,
        rate_hz=rate_hz, n_rows=len(sel), n_vehicles=n_veh,
        densities={"ax": density(ax, "ax"), "ay": density(ay, "ay"),
                   "vx": density(vx, "vx"), "vy": density(vy, "vy")},
        lane_change_frequency=float((lc > 0).sum() / n_veh) if n_veh else 0.0,
        lane_changes_per_vehicle=float(lc.sum() / n_veh) if n_veh else 0.0,
        styles=styles, ttc=ttc_json, ttc_avg=density(avg, "ttc"),
        ttc_paper=density(paper, "ttc_paper") if paper is not None else None,
        ttc_source=ttc_source,
        time_headway=density(headway if headway is not None else _headway_from_columns(sel),
                             "time_headway"),
        lane_share={str(int(ln)): float(c / max(len(sel), 1)) for ln, c in zip(lanes, counts)},
        safety=safety,
    )


def _headway_from_columns(sel: pd.DataFrame) -> np.ndarray:
    """Time headway of data that carry TTC columns: from a ``gap_front`` column (m) where
    present, else none (the TTC alone does not give the gap)."""
    if "gap_front" not in sel.columns:
        return np.zeros(0)
    return headway_from_gaps(sel["gap_front"].to_numpy(np.float64), sel["vx"].to_numpy(np.float64))


def _safety(dataset: Dataset) -> dict[str, Any] | None:
    """Collision and off-road counts of rollouts, from meta.extra["totals"] where present."""
    totals = dataset.meta.extra.get("totals") if isinstance(dataset.meta.extra, dict) else None
    if not isinstance(totals, dict):
        return None
    out: dict[str, Any] = {}
    for k in ("collisions", "collision_rate", "offroad", "offroad_rate", "ego_runs", "ego_km"):
        v = totals.get(k)
        if isinstance(v, int | float) and not isinstance(v, bool):
            out[k] = v
    return out or None
