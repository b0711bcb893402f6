"""Why the archetype's free-road probe reads the slowest driver type's desired speed: who is
alone on the road in the source's log, and what the archetype does there (issue 13).

    OMP_NUM_THREADS=1 PYTHONPATH=src .venv/bin/python benchmarks/bench_free_road_mix.py \
        --work DIR [--json OUT.json]

The culture-shift benchmark's learned germany archetype (bench_culture_shift.py, the same
``--work`` cache, trained there if missing) and germany's training samples. Per speed bin of the
state's last frame, for the samples with no leader within sensing range and for those with no
neighbour at all (the probe's situation): their number, the share of each SUMO driver type
(the canonical ``driver_type`` column), the logged mean ax (also per type) and the archetype's
expected ax. Then
the free-road probe (dlirl.sim.probes.free_road) from a range of start speeds, driven 60 s (the
probe's duration) and 180 s, beside each type's desired speed (preset_truth of that type alone).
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
from dlirl.io import write_json
from dlirl.models.checkpoint import load_model, load_policy
from dlirl.sim.probes import free_road
from dlirl.torchdevice import single_thread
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="cache folder (reused)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    wall0 = time.perf_counter()
    ctx = prepare(bcs.experiment(8.0, 8.0, [], [2], 1), args.work, progress=False)
    path = Path(ctx.archetypes["learned"])
    model = load_model(path, kind="dlirl")
    ds, feats, lon = ctx.cultures["germany"]
    samples = for_schema(load_culture_data("germany", Path(ds), Path(feats), lon).train,
                         model.schema)
    cols = samples.schema.columns
    last = samples.states[:, -1, :]
    vx, ax = last[:, cols.index("vx")], samples.actions[:, 0]
    neighbours = sum(last[:, cols.index(c)] for c in cols if c.endswith("_valid"))
    types = vehicle_types(Path(ds), samples.vehicle_keys())
    with torch.no_grad(), single_thread():
        expected = model.expected_action(torch.from_numpy(samples.states)).numpy()[:, 0]
    rows: list[dict[str, Any]] = []
    for name, where in (("no leader in range", last[:, cols.index("front_valid")] < 0.5),
                        ("no neighbour at all", neighbours < 0.5)):
        print(f"{name}: {int(where.sum())} of {len(where)} samples")
        for lo, hi in itertools.pairwise(SPEED_BINS):
            m = where & (vx >= lo) & (vx < hi)
            if m.sum() < MIN_SAMPLES:
                continue
            mix = pd.Series(types[m]).value_counts(normalize=True).round(2).to_dict()
            by_type = {str(t): float(ax[m & (types == t)].mean()) for t in mix
                       if (m & (types == t)).sum() >= MIN_SAMPLES}
            rows.append({"where": name, "vx": [lo, hi], "samples": int(m.sum()), "types": mix,
                         "log_ax": float(ax[m].mean()), "model_ax": float(expected[m].mean()),
                         "log_ax_by_type": by_type})
            print(f"  vx {lo:.0f}-{hi:.0f} m/s: {int(m.sum()):5d} samples, types {mix}, "
                  f"ax log {ax[m].mean():+.3f}, archetype {expected[m].mean():+.3f} m/s^2; "
                  "logged ax by type " + ", ".join(f"{t} {v:+.2f}" for t, v in by_type.items()))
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
    out = {"benchmark": "free_road_mix", "archetype": str(path), "bins": rows,
           "type_desired_speed": truth,
           "probe": {str(int(k)): v for k, v in probes.items()},
           "seconds": time.perf_counter() - wall0, "load": os.getloadavg()}
    print(f"wall {out['seconds']:.0f} s")
    if args.json is not None:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
