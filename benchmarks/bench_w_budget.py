"""Is the learned w stiff, or is its fit? w-only recalibration as the runner does it against a
plain fit run to convergence, on many target vehicles (issue 13).

    OMP_NUM_THREADS=1 PYTHONPATH=src .venv/bin/python benchmarks/bench_w_budget.py --work DIR
        [--sizes 160] [--draws 2] [--targets germany germany-null germany-tau] [--json OUT.json]

The culture-shift benchmark's learned archetype (bench_culture_shift.py, the same ``--work``
cache, trained there if missing) is recalibrated on ``select_vehicles(train keys, n, draw)``
of each target twice: as the runner's cross scheme does it (``recalibrate`` defaults: prior
auto, Adam at RECALIBRATION_LR for at most RECALIBRATION_STEPS, early-stopped) and as a plain
fit run to a fixed 5,000 steps at lr 0.05 with no prior and no early stop (``PLAIN``). Per fit:
the headway and free-road probes (dlirl.sim.probes.probe), and the fitted model driven on the
target's 40 test egos as the benchmark drives them (``bench_culture_shift.swap_run``: ADE,
W1 vx, at-fault error, the log statistics). germany is the source's own recording (a fit on
its own vehicles shows the fit's bias), germany-null the null shift, germany-tau the tau shift.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

import bench_culture_shift as bcs
from dlirl.experiments.runner import load_culture_data, prepare
from dlirl.features.splits import select_vehicles
from dlirl.io import write_json
from dlirl.models.checkpoint import load_model
from dlirl.torchdevice import single_thread
from dlirl.train import recalibrate

#: the plain fit: no prior, a fixed budget far past the default's, no early stop
PLAIN = {"prior": 0.0, "max_steps": 5000, "lr": 0.05, "tol": 0.0}
FITS: dict[str, dict[str, Any]] = {"default": {}, "plain, 5000 steps": PLAIN}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="cache folder (reused)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[160])
    ap.add_argument("--draws", type=int, default=2)
    ap.add_argument("--targets", nargs="+", default=["germany", "germany-null", "germany-tau"])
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
    rows: list[dict[str, Any]] = []
    for target in args.targets:
        ds, feats, lon = ctx.cultures[target]
        data = load_culture_data(target, Path(ds), Path(feats), lon)
        for n in args.sizes:
            for draw in range(args.draws):
                keys = select_vehicles(data.train_keys(), n, draw)  # the runner's draw
                for fit, options in FITS.items():
                    path = (args.work / "w-budget" / bcs.content_hash(
                        [target, n, draw, options, ctx.archetypes["learned"], bcs.CODE_VERSION])
                            / "model")
                    t0 = time.perf_counter()
                    if not path.is_dir():
                        with single_thread():
                            recalibrate(archetype, data.subset(keys), seed=draw,
                                        **options).save(path)
                    p = bcs.probe_of(path, args.work)
                    cl = bcs.swap_run(path, target, ctx, draw, args.work)
                    m = cl["metrics"]
                    row = {"target": target, "n": n, "draw": draw, "fit": fit,
                           "probe_headway": p["time_headway"],
                           "probe_free_road": p["free_road_mean"],
                           "headline": {k: m.get(k) for k in bcs.HEADLINE},
                           "stats": cl["stats"], "seconds": time.perf_counter() - t0}
                    rows.append(row)
                    print(f"{target:13s} n={n:3d} draw {draw} {fit:18s} headway probe "
                          f"{bcs.fmt(p['time_headway'], '.3f')} s, free road "
                          f"{p['free_road_mean']:.2f} m/s | ADE {m['ade']:.2f} m, W1 vx "
                          f"{m['wasserstein.vx']:.3f}, median THW "
                          f"{bcs.fmt(cl['stats']['median_time_headway'])} s | "
                          f"{row['seconds']:.0f} s", flush=True)
    out = {"benchmark": "w_budget", "plain": PLAIN, "direct_probe": direct, "rows": rows,
           "seconds": time.perf_counter() - wall0, "load": os.getloadavg()}
    print(f"wall {out['seconds']:.0f} s")
    if args.json is not None:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
