"""Culture profile of a generated recording of >= 1,000,000 rows (target: >= 2,000,000 rows/s).

Usage: .venv/bin/python benchmarks/bench_profile.py [--rows N] [--repeat R]
Reports rows per second of ``profile`` at the native 25 Hz (densities, lane changes, styles,
TTC from compute_state on the frames thinned to 5 Hz, headway, lane shares), best of R, and of
``compare`` of two profiles.
"""

from __future__ import annotations

import argparse

from dlirl.culture.compare import compare
from dlirl.culture.profile import profile
from dlirl.testing.recording import generate
from dlirl.testing.timing import best_of


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--rows", type=int, default=1_000_000)
    p.add_argument("--repeat", type=int, default=3)
    a = p.parse_args()
    ds = generate(a.rows)
    n = len(ds.tracks)
    wall, cpu, prof = best_of(lambda: profile(ds), a.repeat)
    print(f"profile: {n:,} rows, {prof.n_vehicles:,} vehicles in {wall:.3f} s wall "
          f"({n / wall:,.0f} rows/s), {cpu:.3f} s CPU ({n / cpu:,.0f} rows/s)")
    other = profile(generate(a.rows, seed=1))
    wall, _, _ = best_of(lambda: compare(prof, other), a.repeat)
    print(f"compare: {1000 * wall:.1f} ms")


if __name__ == "__main__":
    main()
