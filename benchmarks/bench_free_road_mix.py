"""Why the archetype's free-road probe reads the slowest driver type's desired speed: who is
alone on the road in the source's log, and what the archetype does there (issue 13).

    OMP_NUM_THREADS=1 PYTHONPATH=src .venv/bin/python benchmarks/bench_free_road_mix.py \
        --work DIR [--per-type] [--json OUT.json]

The culture-shift benchmark's learned germany archetype (bench_culture_shift.py, the same
``--work`` cache, trained there if missing) and the training samples of each of ``--cultures``
(default germany). Per speed bin of the state's last frame, for the samples with no leader
within sensing range, with no neighbour at all (the probe's situation) and behind a leader: their number, the share of each SUMO driver type
(the canonical ``driver_type`` column), the logged mean ax (also per type) and the archetype's
expected ax. Then
the free-road probe (dlirl.sim.probes.free_road) from a range of start speeds, driven 60 s (the
probe's duration) and 180 s, beside each type's desired speed (preset_truth of that type alone).

``--per-type`` adds the oracle of a policy conditioned on the driver: one archetype per SUMO
driver type, trained as the runner trains the source's (its [train] settings, closed-loop
selection on that type's validation vehicles) on that type's training samples alone, cached
under WORK/free-road-mix/, and probed the same way; and the share-weighted mean of their
settled speeds beside the preset's share-weighted desired speed.
"""

from __future__ import annotations

import argparse
import itertools
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

import bench_culture_shift as bcs
from dlirl.data.dataset import TRACKS_FILE
from dlirl.experiments.runner import load_culture_data, prepare
from dlirl.experiments.schemes import trainer_options
from dlirl.experiments.workspace import is_model
from dlirl.io import write_json
from dlirl.models.checkpoint import load_model, load_policy
from dlirl.models.dlirl import DlirlConfig
from dlirl.sim.probes import free_road
from dlirl.torchdevice import single_thread
from dlirl.train import train_archetype
from dlirl.train.copycat import for_schema

SPEED_BINS = (20.0, 24.0, 28.0, 32.0, 36.0, 40.0)  # m/s
STARTS = (15.0, 20.0, 25.0, 29.0, 31.0, 33.0, 35.0, 37.0, 40.0)  # m/s
MIN_SAMPLES = 30  # a bin with fewer is not printed


def vehicle_types(dataset: Path, keys: np.ndarray) -> np.ndarray:
    """The SUMO driver type of each sample's vehicle ('recording/track' keys)."""
    tr = pd.read_parquet(dataset / TRACKS_FILE, columns=["recording_id", "track_id",
                                                          "driver_type"])
    key = tr["recording_id"].astype(str) + "/" + tr["track_id"].astype(str)
    return tr.groupby(key)["driver_type"].first().reindex(keys).to_numpy()


def bins(culture: str, paths: tuple[str, str, bool], model: Any) -> list[dict[str, Any]]:
    """Per situation and speed bin of ``culture``'s training samples: the number, the driver
    types' shares, the logged mean ax (also per type) and ``model``'s expected ax; printed."""
    ds, feats, lon = paths
    samples = for_schema(load_culture_data(culture, Path(ds), Path(feats), lon).train,
                         model.schema)
    cols = samples.schema.columns
    last = samples.states[:, -1, :]
    vx, ax = last[:, cols.index("vx")], samples.actions[:, 0]
    neighbours = sum(last[:, cols.index(c)] for c in cols if c.endswith("_valid"))
    led = last[:, cols.index("front_valid")] > 0.5
    types = vehicle_types(Path(ds), samples.vehicle_keys())
    with torch.no_grad(), single_thread():
        expected = model.expected_action(torch.from_numpy(samples.states)).numpy()[:, 0]
    rows: list[dict[str, Any]] = []
    for name, where in (("no leader in range", ~led), ("no neighbour at all", neighbours < 0.5),
                        ("behind a leader", led)):
        print(f"{culture}, {name}: {int(where.sum())} of {len(where)} samples")
        for lo, hi in itertools.pairwise(SPEED_BINS):
            m = where & (vx >= lo) & (vx < hi)
            if m.sum() < MIN_SAMPLES:
                continue
            mix = pd.Series(types[m]).value_counts(normalize=True).round(2).to_dict()
            by_type = {str(t): float(ax[m & (types == t)].mean()) for t in mix
                       if (m & (types == t)).sum() >= MIN_SAMPLES}
            rows.append({"culture": culture, "where": name, "vx": [lo, hi],
                         "samples": int(m.sum()), "types": mix, "log_ax": float(ax[m].mean()),
                         "model_ax": float(expected[m].mean()), "log_ax_by_type": by_type})
            print(f"  vx {lo:.0f}-{hi:.0f} m/s: {int(m.sum()):5d} samples, types {mix}, "
                  f"ax log {ax[m].mean():+.3f}, archetype {expected[m].mean():+.3f} m/s^2; "
                  "logged ax by type " + ", ".join(f"{t} {v:+.2f}" for t, v in by_type.items()))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="cache folder (reused)")
    ap.add_argument("--per-type", action="store_true",
                    help="add one archetype per driver type (the oracle of a driver-conditioned "
                         "policy)")
    ap.add_argument("--type-seed", type=int, default=None,
                    help="training seed of the per-type archetypes (default: the archetype's)")
    ap.add_argument("--cultures", nargs="+", default=["germany"],
                    help="whose training samples to bin (the culture-shift benchmark's names)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    wall0 = time.perf_counter()
    others = [c for c in args.cultures if c != "germany"]
    ctx = prepare(bcs.experiment(8.0, 8.0, others, [2], 1), args.work, progress=False)
    path = Path(ctx.archetypes["learned"])
    model = load_model(path, kind="dlirl")
    rows: list[dict[str, Any]] = []
    for culture in args.cultures:
        rows += bins(culture, ctx.cultures[culture], model)
    truth = {t: v["desired_speed"] for t, v in bcs.group_truth("germany").items()}
    print("desired speed of each type (m/s): " + ", ".join(f"{t} {v:.2f}"
                                                         for t, v in truth.items()))
    policy = load_policy(path)
    probes = {}
    for duration in (60.0, 180.0):
        with single_thread():
            probes[duration] = free_road(policy, STARTS, duration=duration)
    print("free-road probe, start -> settled after 60 s / 180 s (m/s):")
    for a, b in zip(probes[60.0], probes[180.0], strict=True):
        print(f"  {a['start_speed']:4.0f} -> {a['speed']:.2f} / {b['speed']:.2f}")
    per_type: dict[str, Any] = {}
    if args.per_type:
        ds, feats, lon = ctx.cultures["germany"]
        src = load_culture_data("germany", Path(ds), Path(feats), lon)
        types = vehicle_types(Path(ds), src.train.vehicle_keys())
        settings = ctx.train
        val_types = vehicle_types(Path(ds), src.val.vehicle_keys())
        shares = {d.name: d.share for d in bcs.load_preset("germany").drivers}
        seed = settings["archetype_seed"] if args.type_seed is None else args.type_seed
        for t in truth:
            folder = args.work / "free-road-mix" / bcs.content_hash(
                [t, str(path), bcs.CODE_VERSION, *([] if args.type_seed is None else [seed])]
            ) / "model"
            if not is_model(folder):
                train = src.train.select(types == t)
                val = src.val.select(val_types == t)
                options = trainer_options(settings, ds, val, longitudinal_only=lon, seed=seed)
                with single_thread():
                    train_archetype(train, val, cumulants="learned",
                                    epochs=settings["archetype_epochs"],
                                    lane_change_weight=float(settings["lane_change_weight"]),
                                    lane_changes=settings["lane_changes"],
                                    batch_size=settings["batch_size"],
                                    seed=seed, config=DlirlConfig(encoder=settings["encoder"]),
                                    progress=False, **options).save(folder)
            with single_thread():
                runs = free_road(load_policy(folder), STARTS, duration=180.0)
            settled = [r["speed"] for r in runs]
            per_type[t] = {"desired_speed": truth[t], "share": shares[t],
                           "samples": int((types == t).sum()), "probe_180s": runs}
            print(f"archetype of the {t} drivers only ({int((types == t).sum())} samples): "
                  f"after 180 s {min(settled):.2f}-{max(settled):.2f} m/s (desired "
                  f"{truth[t]:.2f})")
        total = sum(shares.values())
        mean = sum(shares[t] / total * float(np.mean([r["speed"] for r in v["probe_180s"]]))
                   for t, v in per_type.items())
        want = sum(shares[t] / total * truth[t] for t in per_type)
        print(f"share-weighted: per-type archetypes {mean:.2f} m/s, desired {want:.2f} m/s")
    out = {"benchmark": "free_road_mix", "archetype": str(path), "bins": rows,
           "type_desired_speed": truth, "per_type": per_type,
           "probe": {str(int(k)): v for k, v in probes.items()},
           "seconds": time.perf_counter() - wall0, "load": os.getloadavg()}
    print(f"wall {out['seconds']:.0f} s")
    if args.json is not None:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
