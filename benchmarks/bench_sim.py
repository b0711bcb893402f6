"""Closed-loop simulator throughput (issue 6 target: >= 40,000 ego-steps/s at 5 Hz on 2 cores
with the DLIRL policy), also as simulated km per wall second and the time the paper's 56,084 km
of closed-loop testing would take.

    .venv/bin/python benchmarks/bench_sim.py [--vehicles 6000] [--policy dlirl|constant]
        [--agents log|idm] [--world-range 150] [--batch 4096] [--threads 1] [--pipeline] [--profile]

The traffic is generated: a highD-like 420 m, 3-lane carriageway at 25 Hz, a vehicle entering
every ``--entry`` seconds (default 0.5 s, about 25 vehicles on the road at once, highD's
density), lane-dependent speeds with a wobble. Every vehicle is an ego once. The DLIRL policy
is a randomly initialised ``dlirl.models.dlirl.DlirlModel`` (default config): inference costs
the same as a trained one's.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import time

import numpy as np
import pandas as pd

from dlirl.data.dataset import COLUMNS, Dataset, DatasetMeta, RecordingMeta, assign_lanes
from dlirl.features.schema import FeatureSchema
from dlirl.sim import ConstantVelocityPolicy, simulate

BOUNDS = (11.25, 7.5, 3.75, 0.0)
PAPER_KM = 56_084.0


def highway(n_vehicles: int, *, entry_s: float = 0.5, road: float = 420.0, rate: float = 25.0,
            seed: int = 0) -> Dataset:
    """``n_vehicles`` crossing a ``road``-metre 3-lane carriageway, one every ``entry_s``."""
    rng = np.random.default_rng(seed)
    lane = rng.integers(1, 4, n_vehicles)
    speed = np.array([36.0, 31.0, 25.0])[lane - 1] + rng.normal(0, 1.5, n_vehicles)
    start = np.rint(np.arange(n_vehicles) * entry_s * rate).astype(np.int64)
    n_f = np.floor(road / speed * rate).astype(np.int64)  # frames until the end of the road
    tid = np.repeat(np.arange(1, n_vehicles + 1), n_f)
    first = np.repeat(np.cumsum(n_f) - n_f, n_f)
    k = np.arange(tid.size) - first
    t_rel = k / rate
    v0 = speed[tid - 1]
    phase = rng.uniform(0, 6, n_vehicles)[tid - 1]
    x = v0 * t_rel - 1.5 * np.cos(t_rel / 3.0 + phase) + 1.5 * np.cos(phase)
    centre = BOUNDS[0] - 3.75 * lane[tid - 1] + 1.875
    y = centre + 0.3 * np.sin(t_rel / 5.0 + phase)
    frame = start[tid - 1] + k
    df = pd.DataFrame({
        "recording_id": "bench", "track_id": tid.astype(np.int64), "frame": frame,
        "t": frame / rate, "x": x, "y": y, "vx": v0 + 0.5 * np.sin(t_rel / 3.0 + phase),
        "vy": 0.06 * np.cos(t_rel / 5.0 + phase), "ax": 0.5 / 3.0 * np.cos(t_rel / 3.0 + phase),
        "ay": -0.012 * np.sin(t_rel / 5.0 + phase),
        "length": rng.choice([4.5, 4.8, 12.0], n_vehicles)[tid - 1], "width": 2.0,
        "lane_id": assign_lanes(y, BOUNDS), "vehicle_class": "car",
    })[list(COLUMNS)]
    meta = DatasetMeta(source_format="bench", culture="bench", recordings={
        "bench": RecordingMeta(frame_rate=rate, lane_boundaries=BOUNDS, road_length=road + 5.0)})
    ds = Dataset(tracks=df, meta=meta)
    ds.validate()
    return ds


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--vehicles", type=int, default=6000)
    p.add_argument("--entry", type=float, default=0.5)
    p.add_argument("--policy", choices=("dlirl", "constant"), default="dlirl")
    p.add_argument("--encoder", default="small", help="DLIRL encoder (dlirl.models.dlirl.ENCODERS)")
    p.add_argument("--agents", choices=("log", "idm"), default="log")
    p.add_argument("--world-range", type=float, default=150.0)
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--pipeline", action="store_true",
                   help="two pipelined half batches (policy in a worker thread)")
    p.add_argument("--profile", action="store_true")
    a = p.parse_args()
    import torch

    torch.set_num_threads(a.threads)
    ds = highway(a.vehicles, entry_s=a.entry)
    schema = FeatureSchema()
    if a.policy == "dlirl":
        from dlirl.models.dlirl import DlirlConfig, DlirlModel

        torch.manual_seed(0)
        policy = DlirlModel(schema, DlirlConfig(encoder=a.encoder)).policy()
    else:
        policy = ConstantVelocityPolicy(schema)
    kw = dict(agents=a.agents, world_range=a.world_range or None, batch_size=a.batch,
              pipeline=a.pipeline, progress=False)
    simulate(policy, ds.filter(tracks=list(range(1, 300))), **kw)  # warm up torch
    prof = cProfile.Profile() if a.profile else None
    t0, c0 = time.perf_counter(), time.process_time()
    if prof:
        prof.enable()
    res = simulate(policy, ds, **kw)
    if prof:
        prof.disable()
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    tot = res.totals
    sps = tot["ego_steps"] / wall
    kmps = tot["ego_km"] / wall
    enc = f" ({a.encoder} encoder)" if a.policy == "dlirl" else ""
    print(f"{len(ds.tracks):,} input rows, {tot['egos']:,} egos, policy {a.policy}{enc}, agents "
          f"{a.agents}, world range {a.world_range} m, batch {a.batch}, {a.threads} torch threads, "
          f"pipeline {'on' if a.pipeline else 'off'}; load average before: {os.getloadavg()[0]:.1f}")
    print(f"{tot['ego_steps']:,} ego-steps, {tot['ego_km']:.1f} km in {wall:.2f} s (end to end, "
          f"incl. resample and rollout assembly) = {sps:,.0f} ego-steps/s = {kmps:.2f} km/s")
    print(f"process CPU time {cpu:.2f} s ({tot['ego_steps'] / cpu:,.0f} ego-steps per CPU-second; "
          f"wall > CPU means the machine was busy with other work)")
    print(f"paper's {PAPER_KM:,.0f} km of testing at this rate: {PAPER_KM / kmps / 60:.1f} min")
    print(f"collision rate {tot['collision_rate']:.3f}, off-road rate {tot['offroad_rate']:.3f}")
    if prof:
        pstats.Stats(prof).sort_stats("cumulative").print_stats(25)


if __name__ == "__main__":
    main()
