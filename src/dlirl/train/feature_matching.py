"""A recalibration of w that targets driving: feature matching in closed loop.

The likelihood fit (dlirl.train.dlirl.recalibrate) makes the recalibrated policy's one-step
actions likely; this fit makes its DRIVING look like the target's: w is chosen so that the
statistics of the driver's closed-loop drives on the target's training vehicles (per-ego
feature expectations: mean speed, squared accelerations, lateral speed, time headway, risk
ahead, lane changes per km) match the same statistics of those vehicles' logged drives, the
feature-matching criterion of maximum-entropy IRL (docs/models.md, "Recalibration that
targets driving").

The simulator is not differentiable, so the search is derivative-free (CMA-ES, the ``cma``
package) with common random numbers: every candidate drives the same egos from the same
logged start states with deterministic actions, so two candidates differ only by their w.
The search runs in the ``directions`` strongest directions of the change of each axis'
expected action along its w (an SVD of the Jacobian on the target samples; see
``search_directions``), each scaled so that a unit step moves the expected action by
``ACTION_STEP`` m/s²: the change has one strong direction and many weak ones, which a search
over the raw 24 numbers would waste evaluations on. A penalty ``prior / n_vehicles · ‖z‖²`` on the step z keeps w near its
start with few vehicles.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from dlirl.data.dataset import Dataset
from dlirl.errors import ConfigError
from dlirl.features.extract import extract_samples
from dlirl.features.resample import resample
from dlirl.features.samples import Samples
from dlirl.models.dlirl import DlirlModel
from dlirl.sim.drives import drives_table, reference_drives
from dlirl.sim.log import LogIndex
from dlirl.sim.rollout import simulate, vehicle_key_set
from dlirl.torchdevice import single_thread
from dlirl.train.choices import FEATURE_MATCHING_BUDGET

#: The per-ego statistics matched, and the smallest spread each is divided by (SI units:
#: m/s, m²/s⁴, m²/s⁴, m/s, s, 1, 1/km), so that a statistic the log barely varies cannot
#: dominate.
STATISTICS: dict[str, float] = {
    "vx": 0.5, "ax2": 0.05, "ay2": 0.005, "abs_vy": 0.02, "thw": 0.2, "risk_front": 0.05,
    "lane_changes_per_km": 0.2,
}

#: A unit step along a search direction moves the expected action of its axis by this much
#: (m/s², lon and lat; RMS over the target samples, to first order).
ACTION_STEP = (0.02, 0.005)

DEFAULT_BUDGET = FEATURE_MATCHING_BUDGET
DEFAULT_POPSIZE = 8
DEFAULT_DIRECTIONS = 4
DEFAULT_PRIOR = 0.02


@dataclass
class DrivingStatistics:
    """Per-ego statistics of drives: ``values`` [E, Q] (NaN where an ego has none, e.g. no
    leader for the time headway) of ``STATISTICS`` for ``egos`` ('recording/track')."""

    egos: list[str]
    values: np.ndarray


def _frame_values(d: pd.DataFrame) -> dict[str, np.ndarray]:
    """The per-frame quantities of ``STATISTICS`` (all but lane changes) of drives rows."""
    ttc = d["ttc_front"].to_numpy(np.float64)
    return {
        "vx": d["vx"].to_numpy(np.float64),
        "ax2": d["ax"].to_numpy(np.float64) ** 2,
        "ay2": d["ay"].to_numpy(np.float64) ** 2,
        "abs_vy": np.abs(d["vy"].to_numpy(np.float64)),
        "thw": d["thw"].to_numpy(np.float64),  # NaN without a leader
        "risk_front": np.where(ttc >= 0, 1.0 / (1.0 + np.maximum(ttc, 0.0)), 0.0),
    }


def driving_statistics(drives: pd.DataFrame, per_ego: pd.DataFrame) -> DrivingStatistics:
    """The per-ego means of ``STATISTICS`` over the simulated frames of a drives table
    (dlirl.sim.drives) and its per-ego table (lane changes and distance)."""
    d = drives.loc[drives["simulated"].to_numpy(bool)]
    key = d["recording_id"].astype(str) + "/" + d["track_id"].astype(str)
    codes, egos = pd.factorize(key, sort=True)
    n = len(egos)
    frame = _frame_values(d)
    cols = []
    for q in STATISTICS:
        if q == "lane_changes_per_km":
            pk = per_ego["recording_id"].astype(str) + "/" + per_ego["track_id"].astype(str)
            pe = per_ego.assign(key=pk).groupby("key")[["lane_changes", "distance_m"]].sum()
            pe = pe.reindex(egos)
            km = pe["distance_m"].to_numpy(np.float64) / 1000.0
            cols.append(np.where(km > 0, pe["lane_changes"].to_numpy(np.float64)
                                 / np.maximum(km, 1e-9), np.nan))
            continue
        v = frame[q]
        ok = np.isfinite(v)
        s = np.bincount(codes[ok], weights=v[ok], minlength=n)
        c = np.bincount(codes[ok], minlength=n)
        cols.append(np.where(c > 0, s / np.maximum(c, 1), np.nan))
    return DrivingStatistics([str(e) for e in egos], np.stack(cols, axis=1))


def statistic_scales(drives: pd.DataFrame, logged: DrivingStatistics) -> np.ndarray:
    """The spread [Q] each statistic is divided by: the log's standard deviation within an
    ego over its simulated frames, pooled over the egos (between egos for lane changes per
    km), floored by ``STATISTICS``. Within, not between: the egos' own means differ far more
    than a change of w moves one ego's."""
    d = drives.loc[drives["simulated"].to_numpy(bool)]
    key = d["recording_id"].astype(str) + "/" + d["track_id"].astype(str)
    codes, _ = pd.factorize(key, sort=True)
    out = []
    for q, v in _frame_values(d).items():
        ok = np.isfinite(v)
        c, vv = codes[ok], v[ok]
        n = np.bincount(c, minlength=len(logged.egos))
        mean = np.bincount(c, weights=vv, minlength=n.size) / np.maximum(n, 1)
        spread = float(np.sqrt(np.mean((vv - mean[c]) ** 2))) if vv.size > 1 else 0.0
        out.append(max(spread, STATISTICS[q]))
    lc = logged.values[:, list(STATISTICS).index("lane_changes_per_km")]
    lc = lc[np.isfinite(lc)]
    out.append(max(float(lc.std()) if lc.size > 1 else 0.0, STATISTICS["lane_changes_per_km"]))
    assert len(out) == len(STATISTICS)  # _frame_values holds every statistic but the last
    return np.asarray(out)


def mismatch(candidate: DrivingStatistics, logged: DrivingStatistics,
             scales: np.ndarray) -> float:
    """Mean over egos and statistics of the squared standardised difference (where both
    have the statistic); an ego the candidate did not drive counts as a mismatch of 1e3."""
    if candidate.egos != logged.egos:
        return 1e3
    z = (candidate.values - logged.values) / scales
    ok = np.isfinite(z)
    return float((z[ok] ** 2).mean()) if ok.any() else 0.0


def search_directions(model: DlirlModel, samples: Samples, k: int) -> np.ndarray:
    """The ``k`` search directions [k, 24] in (lon.w, lat.w): the strongest directions of the
    change of each axis' expected action along its w on ``samples``, ``k - k // 4`` (at most
    12) longitudinal and the rest lateral, each scaled so that a unit step moves that axis'
    expected action by ``ACTION_STEP`` (RMS over the samples, to first order).

    d E[a]/dw = Cov_π(a, Ψ(s, a)) per sample and axis (the softmax's derivative). The axes
    are apart (each action depends on its own w alone), and taken in fixed shares: the
    statistics matched are mostly longitudinal, and a target's few vehicles often hold no
    lane change, so a ranking over both axes would hinge on a lateral spread near zero."""
    with torch.no_grad():
        psi = model.psi_grids(torch.from_numpy(np.ascontiguousarray(samples.states,
                                                                  dtype=np.float32)))
    n_lon = min(12, k - k // 4)
    out = []
    for k_ax, (net, grid_psi, n_dir) in enumerate(zip(model.axes(), psi, (n_lon, k - n_lon),
                                                      strict=True)):
        if n_dir == 0:
            continue
        w = net.w.detach()[0]
        p = torch.softmax(grid_psi @ w, dim=-1).double()  # [N, A]
        g = net.grid.double()
        a_c = g[None, :] - (p @ g)[:, None]  # [N, A]
        jac = torch.einsum("na,na,nak->nk", p, a_c, grid_psi.double()).numpy()  # [N, 12]
        _, sv, vt = np.linalg.svd(jac, full_matrices=False)
        rms = sv[:n_dir] / np.sqrt(jac.shape[0])  # RMS change of the action per unit of w
        d = np.zeros((n_dir, 24))
        d[:, k_ax * 12:(k_ax + 1) * 12] = vt[:n_dir] * (ACTION_STEP[k_ax]
                                                        / np.maximum(rms, 1e-9))[:, None]
        out.append(d)
    return np.concatenate(out)


def w_of(model: DlirlModel) -> np.ndarray:
    """The model's (lon.w, lat.w) as 24 numbers (float32)."""
    return np.concatenate([model.lon.w.detach()[0].numpy(), model.lat.w.detach()[0].numpy()])


def with_w(start: DlirlModel, w: np.ndarray) -> DlirlModel:
    """A copy of ``start`` whose (lon.w, lat.w) are the 24 numbers ``w``."""
    model = copy.deepcopy(start)
    with torch.no_grad():
        model.lon.w.copy_(torch.from_numpy(w[:12].astype(np.float32))[None])
        model.lat.w.copy_(torch.from_numpy(w[12:].astype(np.float32))[None])
    return model


def recalibrate_closed_loop(
    archetype: DlirlModel,
    target: Dataset | str | Path,
    vehicles: Sequence[Any],
    *,
    samples: Samples | None = None,
    start: DlirlModel | None = None,
    seed: int = 0,
    budget: int = DEFAULT_BUDGET,
    popsize: int = DEFAULT_POPSIZE,
    directions: int = DEFAULT_DIRECTIONS,
    prior: float = DEFAULT_PRIOR,
    sigma: float = 0.5,
    progress: bool = False,
) -> DlirlModel:
    """Fit w of ``archetype`` so that its closed-loop drives of the target's training
    ``vehicles`` ('recording/track' keys or (recording, track) pairs of the canonical dataset
    ``target``, a Dataset or its folder) match their logged drives; returns a NEW model whose
    only changed parameters (from the start) are lon.w and lat.w.

    ``start``: the model to start from (default: the likelihood fit
    ``recalibrate(archetype, samples)``); ``samples``: those vehicles' samples (default:
    extracted from ``target``), for the start and the search directions. CMA-ES (seeded by
    ``seed``) with ``popsize`` candidates per generation, at most ``budget`` simulations, in
    the ``directions`` strongest directions (2..24; see the module doc), start step ``sigma``,
    penalty ``prior / n_vehicles · ‖z‖²``. The best candidate seen is kept (the start among
    them), so the fit never matches the log worse than its start. The same arguments give
    the same w.
    """
    import cma

    from dlirl.train.dlirl import recalibrate

    keys = sorted(vehicle_key_set(vehicles))
    if not keys:
        raise ConfigError("feature matching: no target vehicles to drive")
    if not 2 <= directions <= 24:
        raise ConfigError(f"feature matching: directions must be in 2..24, got {directions}")
    if budget < 1 or popsize < 2:
        raise ConfigError(f"feature matching: budget must be >= 1 and popsize >= 2, got "
                          f"{budget} and {popsize}")
    if prior < 0:
        raise ConfigError(f"feature matching: prior must be >= 0, got {prior}")
    ds = target if isinstance(target, Dataset) else Dataset.open(target)
    known = set(zip(ds.tracks["recording_id"].astype(str), ds.tracks["track_id"].astype(int)))
    missing = [k for k in keys if k not in known]
    if missing:
        raise ConfigError(f"feature matching: vehicle {missing[0][0]}/{missing[0][1]} is not in "
                          f"the target dataset ({len(missing)} of {len(keys)} unknown)")
    ds = ds.filter(recordings=sorted({r for r, _ in keys}))
    if samples is None:  # from the whole recordings: the neighbours are in the states
        every = extract_samples(ds, archetype.schema)
        samples = every.select(np.isin(every.vehicle_keys(), [f"{r}/{t}" for r, t in keys]))
        if len(samples) == 0:
            raise ConfigError("feature matching: the target vehicles have no samples")
    model0 = start if start is not None else recalibrate(archetype, samples, seed=seed)
    if model0.config.n_groups != 1:
        raise ConfigError("feature matching: the start model must have a single w "
                          f"(it has {model0.config.n_groups} groups)")
    t0 = time.perf_counter()
    schema = archetype.schema
    log = LogIndex.build(resample(ds, schema.decision_rate_hz), ds.meta, schema.decision_rate_hz)
    logged_drives, replay = reference_drives(ds, keys, schema)
    logged = driving_statistics(logged_drives, replay.per_ego)
    scales = statistic_scales(logged_drives, logged)
    w0 = w_of(model0).astype(np.float64)
    basis = search_directions(model0, samples, directions)
    weight = prior / len(keys)

    def objective(z: np.ndarray) -> tuple[float, float]:
        res = simulate(with_w(model0, w0 + z @ basis).policy(), log, egos=keys,
                       progress=False)
        fit = mismatch(driving_statistics(drives_table(res), res.per_ego), logged, scales)
        return fit + weight * float(z @ z), fit

    with single_thread():  # batches of a few egos: thread barriers cost more than they give
        best_z = np.zeros(directions)
        best, start_fit = objective(best_z)
        best_fit, evals = start_fit, 1
        es = cma.CMAEvolutionStrategy(best_z, sigma, {
            "seed": seed + 1,  # cma's seed 0 means "from the clock"
            "popsize": popsize, "verbose": -9, "maxfevals": budget})
        while evals < budget and not es.stop():
            cands = es.ask()[: budget - evals]
            vals = []
            for z in cands:
                val, fit = objective(np.asarray(z))
                vals.append(val)
                if val < best:
                    best, best_z, best_fit = val, np.asarray(z, dtype=np.float64), fit
            evals += len(cands)
            if len(cands) < popsize:
                break
            es.tell(cands, vals)
            if progress:
                print(f"feature matching: {evals} simulations, best {best:.4f}", flush=True)
    model = with_w(model0, w0 + best_z @ basis)
    model.meta = {**model0.meta, "feature_matching": {
        "vehicles": len(keys), "simulations": evals, "directions": directions,
        "popsize": popsize, "prior": prior, "seed": seed,
        "statistics": list(STATISTICS), "scales": [float(s) for s in scales],
        "mismatch_start": start_fit, "mismatch": best_fit, "objective": best,
        "step": [float(v) for v in best_z], "seconds": round(time.perf_counter() - t0, 2)}}
    return model
