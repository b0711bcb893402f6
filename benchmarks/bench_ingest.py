"""Ingest throughput: read_highd + Dataset.write of a generated highD-layout recording.

    .venv/bin/python benchmarks/bench_ingest.py [--rows 1000000] [--repeat 3] [--json]

Generates (vectorised) a two-carriageway highD recording of at least ``--rows`` rows with
write_highd, then times reading it back and writing the canonical dataset, end to end, and
reports rows/s (best of ``--repeat``). Target (issue 2): >= 1,000,000 rows/s on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from dlirl.data.dataset import NEIGHBOUR_COLUMNS, Dataset, DatasetMeta, RecordingMeta
from dlirl.data.formats.highd import read_highd, write_highd


def generate(rows: int, seed: int = 0, frames_per_vehicle: int = 500) -> Dataset:
    """Vehicles at constant-ish speeds on 3 lanes per carriageway, 25 Hz."""
    rng = np.random.default_rng(seed)
    n_veh = -(-rows // frames_per_vehicle)
    fpv = frames_per_vehicle
    tid = np.repeat(np.arange(1, n_veh + 1), fpv)
    start = np.repeat(rng.integers(1, 20_000, n_veh), fpv)
    k = np.tile(np.arange(fpv), n_veh)
    frame = start + k
    v = np.repeat(rng.uniform(20, 40, n_veh), fpv)
    lane = np.repeat(rng.integers(1, 4, n_veh), fpv)
    upper = np.repeat(rng.random(n_veh) < 0.5, fpv)
    x = np.repeat(rng.uniform(0, 50, n_veh), fpv) + v * k / 25.0
    y = np.where(upper, 8.0 + 4.0 * (3 - lane) + 2.0, -(21.0 + 4.0 * (lane - 1) + 2.0))
    n = len(tid)
    df = pd.DataFrame({
        "recording_id": np.where(upper, "01-upper", "01-lower").astype(object),
        "track_id": tid, "frame": frame, "t": (frame - 1) / 25.0, "x": x,
        "y": y + rng.normal(0, 0.05, n), "vx": v, "vy": rng.normal(0, 0.05, n),
        "ax": rng.normal(0, 0.2, n), "ay": rng.normal(0, 0.05, n),
        "length": np.repeat(rng.uniform(4, 12, n_veh), fpv),
        "width": np.repeat(rng.uniform(1.7, 2.5, n_veh), fpv), "lane_id": lane,
        "vehicle_class": np.where(np.repeat(rng.random(n_veh) < 0.2, fpv), "truck",
                                  "car").astype(object),
        **{c: np.zeros(n, dtype=np.int64) for c in NEIGHBOUR_COLUMNS},
    }).sort_values(["recording_id", "track_id", "frame"], ignore_index=True)
    recs = {
        "01-lower": RecordingMeta(25.0, (-21.0, -25.0, -29.0, -33.0), 420.0, None, 0.0),
        "01-upper": RecordingMeta(25.0, (20.0, 16.0, 12.0, 8.0), 420.0, None, 0.0),
    }
    return Dataset(df, DatasetMeta("synthetic", "germany", recs))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        ds = generate(args.rows)
        write_highd(ds, tmp / "raw", decimals=2)  # like real highD files
        size = sum(p.stat().st_size for p in (tmp / "raw").iterdir())
        times, read_times, cpu_times = [], [], []
        for i in range(args.repeat):
            c0 = time.process_time()  # CPU seconds of all threads: a check on a busy machine
            t0 = time.perf_counter()
            back = read_highd(tmp / "raw")
            t1 = time.perf_counter()
            back.write(tmp / f"canon{i}")
            t2 = time.perf_counter()
            times.append(t2 - t0)
            read_times.append(t1 - t0)
            cpu_times.append(time.process_time() - c0)
        rows = len(back.tracks)
    best = min(times)
    result = {
        "rows": rows, "csv_mb": round(size / 1e6, 1), "seconds": round(best, 3),
        "rows_per_s": round(rows / best), "read_seconds": round(min(read_times), 3),
        "cpu_seconds": round(min(cpu_times), 3), "load_average_1min": os.getloadavg()[0],
        "target_rows_per_s": 1_000_000, "cpus": os.cpu_count(),
        "python": platform.python_version(),
    }
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        print()
    else:
        print(f"{rows} rows ({result['csv_mb']} MB CSV): read_highd + Dataset.write in "
              f"{best:.2f} s = {result['rows_per_s']:,} rows/s (read alone "
              f"{result['read_seconds']:.2f} s; {result['cpu_seconds']:.2f} CPU-s; load "
              f"{result['load_average_1min']:.1f}; target 1,000,000 rows/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
