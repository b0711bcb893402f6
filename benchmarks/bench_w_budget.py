"""Is the learned w stiff, or is its fit? w-only recalibration as the runner does it against a
plain fit run to convergence, on many target vehicles (issue 13).

    OMP_NUM_THREADS=1 PYTHONPATH=src .venv/bin/python benchmarks/bench_w_budget.py --work DIR
        [--sizes 160] [--draws 2] [--targets germany germany-null germany-tau] [--relative]
        [--json OUT.json]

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
"""

from __future__ import annotations

import argparse
import functools
import os
import time
from pathlib import Path
from typing import Any

import bench_culture_shift as bcs
from dlirl.experiments.runner import load_culture_data, prepare
from dlirl.features.splits import select_vehicles
from dlirl.io import write_json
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="cache folder (reused)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[160])
    ap.add_argument("--draws", type=int, default=2)
    ap.add_argument("--targets", nargs="+", default=["germany", "germany-null", "germany-tau"])
    ap.add_argument("--relative", action="store_true",
                    help="add every fit relative to the source's own plain fit, and CONVERGED")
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
    if args.relative:  # w_source: the plain fit on every source training vehicle (n = 0)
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
    rows: list[dict[str, Any]] = []
    for target in args.targets:
        for n in args.sizes:
            for draw in range(args.draws):
                keys = select_vehicles(data_of(target).train_keys(), n, draw)  # the runner's
                for fit, options, relative in variants:
                    t0 = time.perf_counter()
                    if not relative:
                        path = fitted(target, keys, [target, n, draw], options, archetype)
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
                           "stats": cl["stats"], "seconds": time.perf_counter() - t0}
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
