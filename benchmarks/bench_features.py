"""Features for a generated recording of >= 1,000,000 rows (target: >= 1,000,000 input rows/s).

Usage: .venv/bin/python benchmarks/bench_features.py [--rows N] [--repeat R] [--schema NAME]
Reports input rows per second of ``extract`` (resample + compute_state + windows), best of R,
and of ``compute_state`` alone on the decision frames (what the simulator calls every step).
"""

from __future__ import annotations

import argparse

import numpy as np

from dlirl.features.extract import extract
from dlirl.features.resample import resample
from dlirl.features.schema import FeatureSchema
from dlirl.features.state import compute_state, world_from_rows
from dlirl.testing.recording import generate
from dlirl.testing.timing import best_of


def naive_front_ttc(df) -> list[float]:  # type: ignore[no-untyped-def]
    """The anchor: a per-vehicle Python loop in the style of the authors' code, for each row
    scanning every vehicle of its frame for the nearest leader in the same lane (front TTC
    only, a fraction of the full state): O(N²) per frame."""
    out = []
    by_frame = {f: g.to_dict("records") for f, g in df.groupby("frame")}
    for f, rows in by_frame.items():
        for ego in rows:
            best, ttc = None, -1.0
            for other in rows:
                if other["track_id"] == ego["track_id"] or other["lane_id"] != ego["lane_id"]:
                    continue
                d = other["x"] - ego["x"]
                if d > 0 and (best is None or d < best):
                    best = d
                    gap = d - (other["length"] + ego["length"]) / 2
                    dv = ego["vx"] - other["vx"]
                    ttc = gap / dv if dv > 0 else 100.0
            out.append(ttc)
        del f
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--rows", type=int, default=1_000_000)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--anchor-rows", type=int, default=20_000,
                   help="rows of decision frames for the naive per-vehicle loop (0: skip)")
    p.add_argument("--schema", default="paper", help="named state schema (default paper)")
    a = p.parse_args()
    ds = generate(a.rows)
    n = len(ds.tracks)
    schema = FeatureSchema.named(a.schema)
    wall, cpu, (samples, _report) = best_of(lambda: extract(ds, schema, progress=False), a.repeat)
    print(f"extract: {n:,} input rows -> {len(samples):,} samples in {wall:.3f} s wall "
          f"({n / wall:,.0f} input rows/s), {cpu:.3f} s CPU ({n / cpu:,.0f} input rows/s)")
    rs = resample(ds, 5.0)
    world = world_from_rows(rs, ds.meta)
    wall, cpu, _ = best_of(lambda: compute_state(world, schema), a.repeat)
    print(f"compute_state: {len(rs):,} vehicle-frames in {wall:.3f} s wall "
          f"({len(rs) / wall:,.0f}/s), {cpu:.3f} s CPU ({len(rs) / cpu:,.0f}/s)")
    if a.anchor_rows:
        # decision frames from the middle of the recording (steady traffic), about anchor_rows
        frames = np.sort(rs["frame"].unique())
        per_frame = len(rs) / frames.size
        mid = frames.size // 2
        take = frames[mid: mid + max(1, int(a.anchor_rows / per_frame))]
        sub = rs[rs["frame"].isin(take)]
        wall, cpu, _ = best_of(lambda: naive_front_ttc(sub), 1)
        print(f"anchor (per-vehicle Python loop, front TTC only): {len(sub):,} vehicle-frames "
              f"in {wall:.2f} s wall, {cpu:.2f} s CPU ({len(sub) / cpu:,.0f}/s)")


if __name__ == "__main__":
    main()
