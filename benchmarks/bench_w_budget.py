"""Is the learned w stiff, or is its fit? w-only recalibration as the runner does it against a
plain fit run to convergence, on many target vehicles (issue 13).

    OMP_NUM_THREADS=1 PYTHONPATH=src .venv/bin/python benchmarks/bench_w_budget.py --work DIR
        [--sizes 160] [--draws 2] [--targets germany germany-null germany-tau] [--relative]
        [--matched] [--per-vehicle 0.03 0.1] [--json OUT.json]

The culture-shift benchmark's learned archetype (bench_culture_shift.py, the same ``--work``
cache, trained there if missing) is recalibrated on ``select_vehicles(train keys, n, draw)``
of each target twice: as the runner's cross scheme does it (``recalibrate`` defaults: prior
auto, Adam at RECALIBRATION_LR for at most RECALIBRATION_STEPS, early-stopped) and as a plain
fit run to a fixed 5,000 steps at lr 0.05 with no prior and no early stop (``PLAIN``), and with
``--relative`` also as that fit run to convergence under the automatic prior (``CONVERGED``).
Per fit:
the headway and free-road probes (dlirl.sim.probes.probe), and the fitted model driven on the
target's 40 test egos as the benchmark drives them (``bench_culture_shift.swap_run``: ADE,
W1 vx, at-fault error, the log statistics). germany is the source's own recording (a fit on
its own vehicles shows the fit's bias), germany-null the null shift, germany-tau the tau shift.

``--relative`` adds each fit relative to the source's own: the plain fit on every training
vehicle of germany gives w_source (the likelihood optimum of w on the source under the frozen
Ψ, which is not the archetype's w), each fit is started from w_source, its prior centred there,
and the driver gets w_archetype + (w_fitted − w_source): the fit's bias on its own source is
subtracted, so a target that drives like the source leaves the archetype as it is.

``--matched`` adds the plain fit relative to a source fit on the *target's* state
distribution: the source's training samples are resampled (with replacement, as many as it
has) with importance weights p(target | s) / p(source | s) from a logistic domain classifier
on the state's last frame and its squares (matched_source), w_source,matched is the plain fit
on them, and the driver gets w_archetype + (w_fitted − w_source,matched). Both fits then see
one state distribution, so under a misspecified Ψ the difference of their optima reads a
change of p(a | s), not the traffic's difference (a null shift recorded in faster traffic).

``--per-vehicle P [P ...]`` adds the random-effects reading: every vehicle's own w (``PER_VEHICLE``
steps, started from w_source, a prior of strength P centred there), for each of the target's n
vehicles and each of the source's training vehicles; the driver gets w_archetype +
(mean of the target's vehicle w − mean of the source's). A pooled fit mixes the drivers by the
states they visit, so traffic that changes who is where changes the pooled w; a mean of the
vehicles' own w counts each driver once.
"""

from __future__ import annotations

import argparse
import functools
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize

import bench_culture_shift as bcs
from dlirl.experiments.runner import load_culture_data, prepare
from dlirl.features.samples import Samples
from dlirl.features.splits import select_vehicles
from dlirl.io import read_json, write_json
from dlirl.models.checkpoint import load_model
from dlirl.models.dlirl import DlirlModel
from dlirl.torchdevice import single_thread
from dlirl.train import recalibrate
from dlirl.train.feature_matching import w_of, with_w

#: the plain fit: no prior, a fixed budget far past the default's, no early stop
PLAIN = {"prior": 0.0, "max_steps": 5000, "lr": 0.05, "tol": 0.0}
#: the plain fit's budget under the automatic prior (cross-validated strength)
CONVERGED = {**PLAIN, "prior": "auto"}
FITS: dict[str, dict[str, Any]] = {"default": {}, "plain, 5000 steps": PLAIN}
#: one vehicle's own w: converged in 2,000 steps at lr 0.05 (5,000 steps move it < 0.005)
PER_VEHICLE = {"max_steps": 2000, "lr": 0.05, "tol": 0.0}
#: the matched source fit's cache tag (a changed matched_source is a new cache entry)
MATCHED_VERSION = 1


def domain_features(samples: Samples, mean: np.ndarray | None = None,
                    sd: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The classifier's inputs: the state's last frame and its squares, standardised (by
    ``mean``/``sd`` where given), non-finite values (no neighbour) as 0; with the mean and sd."""
    x = np.nan_to_num(samples.states[:, -1, :].astype(np.float64), posinf=0.0, neginf=0.0)
    x = np.clip(x, -1e3, 1e3)
    x = np.concatenate([x, x * x], axis=1)
    if mean is None or sd is None:
        mean, sd = x.mean(0), x.std(0) + 1e-9
    return (x - mean) / sd, mean, sd


def matched_source(source: Samples, target: Samples, seed: int, *, l2: float = 1.0,
                   clip_quantile: float = 0.995) -> tuple[Samples, dict[str, float]]:
    """``source`` resampled to ``target``'s state distribution: importance weights
    p(target | s) / p(source | s) of an L2-penalised logistic regression (source = 0,
    target = 1, classes balanced), clipped at their ``clip_quantile``; returns the resampled
    samples (as many as ``source`` holds, drawn with replacement), the weights' effective
    sample size as a share of the source's and the classifier's separation d' (the
    difference of the two classes' mean logits over their pooled sd)."""
    xs, mean, sd = domain_features(source)
    xt, _, _ = domain_features(target, mean, sd)
    xs, xt = (np.concatenate([a, np.ones((len(a), 1))], axis=1) for a in (xs, xt))  # intercept
    x = np.concatenate([xs, xt])
    y = np.concatenate([np.zeros(len(xs)), np.ones(len(xt))])
    cw = np.where(y == 1, len(x) / (2 * len(xt)), len(x) / (2 * len(xs)))

    def loss(beta: np.ndarray) -> tuple[float, np.ndarray]:
        z = x @ beta
        # log(1 + e^z) - y z, weighted; its gradient (sigmoid(z) - y) x; the intercept free
        ll = cw * (np.logaddexp(0.0, z) - y * z)
        g = x.T @ (cw * (1.0 / (1.0 + np.exp(-z)) - y))
        pen = l2 * beta[:-1]
        return float(ll.sum() + 0.5 * pen @ beta[:-1]), g + np.append(pen, 0.0)

    beta = minimize(loss, np.zeros(x.shape[1]), jac=True, method="L-BFGS-B").x
    zs, zt = xs @ beta, xt @ beta
    w = np.exp(zs)  # the balanced odds: the density ratio up to a constant
    w = np.minimum(w, np.quantile(w, clip_quantile))
    ess = float(w.sum() ** 2 / (w * w).sum() / len(w))
    idx = np.random.default_rng(seed).choice(len(w), len(w), p=w / w.sum())
    separation = float((zt.mean() - zs.mean()) / np.sqrt(0.5 * (zt.var() + zs.var()) + 1e-12))
    return source.select(np.sort(idx)), {"ess_share": ess, "separation_d": separation}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="cache folder (reused)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[160])
    ap.add_argument("--draws", type=int, default=2)
    ap.add_argument("--targets", nargs="+", default=["germany", "germany-null", "germany-tau"])
    ap.add_argument("--relative", action="store_true",
                    help="add every fit relative to the source's own plain fit, and CONVERGED")
    ap.add_argument("--matched", action="store_true",
                    help="add the plain fit relative to a source fit on the target's states")
    ap.add_argument("--per-vehicle", type=float, nargs="*", default=[], metavar="P",
                    help="add the mean of the vehicles' own w (prior P), relative to the "
                         "source's")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    wall0 = time.perf_counter()
    others = [t for t in args.targets if t != "germany"]
    ctx = prepare(bcs.experiment(8.0, 8.0, others, args.sizes, args.draws), args.work,
                  progress=False)
    archetype = load_model(Path(ctx.archetypes["learned"]), kind="dlirl")
    direct = bcs.probe_of(Path(ctx.archetypes["learned"]), args.work)
    print(f"archetype: headway probe {bcs.fmt(direct['time_headway'], '.3f')} s, free road "
          f"{direct['free_road_mean']:.2f} m/s", flush=True)

    def model_path(parts: list[Any]) -> Path:
        """The cached model of ``parts`` (with this archetype and code version)."""
        return (args.work / "w-budget" / bcs.content_hash(
            [*parts, ctx.archetypes["learned"], bcs.CODE_VERSION]) / "model")

    def fitted(target: str, keys: list[str], tag: list[Any], options: dict[str, Any],
               start: DlirlModel) -> Path:
        """``recalibrate(start)`` on ``keys`` of ``target``, cached by ``tag``."""
        path = model_path([*tag, options])
        if not path.is_dir():
            with single_thread():
                recalibrate(start, data_of(target).subset(keys), seed=tag[2],
                            **options).save(path)
        return path

    @functools.cache
    def data_of(target: str) -> Any:
        ds, feats, lon = ctx.cultures[target]
        return load_culture_data(target, Path(ds), Path(feats), lon)

    source = start = None
    if args.relative or args.matched or args.per_vehicle:
        # w_source: the plain fit on every source training vehicle (n = 0)
        keys = data_of("germany").train_keys()
        source_path = fitted("germany", keys, ["germany", 0, 0], PLAIN, archetype)
        source = load_model(source_path, kind="dlirl")
        start = with_w(archetype, w_of(source))
        sp = bcs.probe_of(source_path, args.work)
        print(f"w_source ({len(keys)} source vehicles): headway probe "
              f"{bcs.fmt(sp['time_headway'], '.3f')} s, free road {sp['free_road_mean']:.2f} m/s",
              flush=True)
    variants = [(fit, options, False) for fit, options in FITS.items()]
    if args.relative:
        variants += [(fit, options, True) for fit, options in
                     {**FITS, "converged, prior auto": CONVERGED}.items()]
    if args.matched:
        variants += [("plain, matched", PLAIN, True)]
    variants += [(f"per-vehicle mean, prior {p:g}", {**PER_VEHICLE, "prior": p}, True)
                 for p in args.per_vehicle]

    def vehicle_ws(target: str, keys: list[str], options: dict[str, Any]) -> np.ndarray:
        """The own w of each vehicle of ``keys`` [n, 24], started from w_source; cached in one
        JSON per culture and options (vehicle key -> w), written as it grows."""
        assert start is not None
        path = model_path([target, "per-vehicle", options]).parent / "vehicle_w.json"
        done: dict[str, list[float]] = (read_json(path, what="vehicle w") if path.is_file()
                                        else {})
        todo = [k for k in keys if k not in done]
        data = data_of(target)
        for i, k in enumerate(todo):
            with single_thread():
                done[k] = w_of(recalibrate(start, data.subset([k]), seed=0,
                                           **options)).tolist()
            if (i + 1) % 50 == 0 or i + 1 == len(todo):
                write_json(path, done)
        return np.array([done[k] for k in keys])

    # the source's mean of its vehicles' own w, once per prior
    source_means = {fit: vehicle_ws("germany", data_of("germany").train_keys(), options).mean(0)
                    for fit, options, _ in variants if fit.startswith("per-vehicle")}
    rows: list[dict[str, Any]] = []
    for target in args.targets:
        for n in args.sizes:
            for draw in range(args.draws):
                keys = select_vehicles(data_of(target).train_keys(), n, draw)  # the runner's
                for fit, options, relative in variants:
                    t0 = time.perf_counter()
                    extra: dict[str, Any] = {}
                    if not relative:
                        path = fitted(target, keys, [target, n, draw], options, archetype)
                    elif fit.startswith("per-vehicle"):
                        own_mean = vehicle_ws(target, keys, options).mean(0)
                        path = model_path([target, n, draw, "per-vehicle mean", options])
                        if not path.is_dir():
                            with_w(archetype, w_of(archetype) + own_mean
                                   - source_means[fit]).save(path)
                    elif fit == "plain, matched":
                        assert source is not None and start is not None
                        own = load_model(fitted(target, keys, [target, n, draw, "relative"],
                                                options, start), kind="dlirl")
                        tag = [target, n, draw, "matched source", MATCHED_VERSION]
                        src_path = model_path([*tag, options])
                        if not src_path.is_dir():
                            matched, extra = matched_source(
                                data_of("germany").train, data_of(target).subset(keys), draw)
                            with single_thread():
                                recalibrate(start, matched, seed=draw, **options).save(src_path)
                            write_json(src_path.parent / "weights.json", extra)
                        extra = read_json(src_path.parent / "weights.json", what="weights")
                        path = model_path([*tag, options, "archetype + (fit - matched source)"])
                        if not path.is_dir():
                            own_source = load_model(src_path, kind="dlirl")
                            with_w(archetype, w_of(archetype) + w_of(own)
                                   - w_of(own_source)).save(path)
                        sp = bcs.probe_of(src_path, args.work)
                        extra = {**extra, "source_probe_headway": sp["time_headway"],
                                 "source_probe_free_road": sp["free_road_mean"]}
                    else:
                        assert source is not None and start is not None
                        own = load_model(fitted(target, keys, [target, n, draw, "relative"],
                                                options, start), kind="dlirl")
                        path = model_path([target, n, draw, "relative", options,
                                           "archetype + (fit - source)"])
                        if not path.is_dir():
                            with_w(archetype,
                                   w_of(archetype) + w_of(own) - w_of(source)).save(path)
                    p = bcs.probe_of(path, args.work)
                    cl = bcs.swap_run(path, target, ctx, draw, args.work)
                    m = cl["metrics"]
                    row = {"target": target, "n": n, "draw": draw, "fit": fit,
                           "relative": relative,
                           "probe_headway": p["time_headway"],
                           "probe_free_road": p["free_road_mean"],
                           "headline": {k: m.get(k) for k in bcs.HEADLINE},
                           "stats": cl["stats"], "seconds": time.perf_counter() - t0,
                           **extra}
                    rows.append(row)
                    name = f"{fit}{', relative' if relative else ''}"
                    print(f"{target:13s} n={n:3d} draw {draw} {name:31s} headway probe "
                          f"{bcs.fmt(p['time_headway'], '.3f')} s, free road "
                          f"{p['free_road_mean']:.2f} m/s | ADE {m['ade']:.2f} m, W1 vx "
                          f"{m['wasserstein.vx']:.3f}, median THW "
                          f"{bcs.fmt(cl['stats']['median_time_headway'])} s | "
                          f"{row['seconds']:.0f} s", flush=True)
    out = {"benchmark": "w_budget", "plain": PLAIN, "converged": CONVERGED,
           "relative": args.relative, "direct_probe": direct, "rows": rows,
           "seconds": time.perf_counter() - wall0, "load": os.getloadavg()}
    print(f"wall {out['seconds']:.0f} s")
    if args.json is not None:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
