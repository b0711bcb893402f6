"""Throughput of `dlirl synth`: simulated vehicle-kilometres per wall second, per preset.

Usage: python benchmarks/bench_synth.py [--minutes 10] [--seed 0] [--presets germany china usa]
       [--json]
Counts the kilometres driven on the observed road (the canonical dataset's km_driven) over the
wall time of synthesize() (netconvert + sumo + reading the FCD). Also reports the CPU time of
this process and its SUMO children, which does not depend on other load on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time

from dlirl.synth import list_presets, synthesize


def _cpu() -> float:
    """CPU seconds of this process plus its finished children (sumo, netconvert)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--presets", nargs="*", default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    results = []
    for name in args.presets or list_presets():
        t0, c0 = time.perf_counter(), _cpu()
        ds = synthesize(name, args.minutes, args.seed, progress=False)
        wall, cpu = time.perf_counter() - t0, _cpu() - c0
        s = ds.summary()
        results.append({"preset": name, "minutes": args.minutes, "vehicles": s["vehicles"],
                        "rows": s["rows"], "km": round(s["km_driven"], 1),
                        "wall_s": round(wall, 2), "veh_km_per_s": round(s["km_driven"] / wall, 1),
                        "cpu_s": round(cpu, 2),
                        "veh_km_per_cpu_s": round(s["km_driven"] / cpu, 1)})
    out = {"machine": platform.machine(), "cpus": os.cpu_count(),
           "load_avg_1min": round(os.getloadavg()[0], 2), "python": platform.python_version(),
           "results": results}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for r in results:
            print(f"{r['preset']:8s} {r['minutes']:g} min  {r['vehicles']:5d} veh  {r['km']:8.1f} km"
                  f"  {r['wall_s']:6.2f} s wall {r['veh_km_per_s']:7.1f} veh-km/s"
                  f"  {r['cpu_s']:6.2f} s CPU {r['veh_km_per_cpu_s']:7.1f} veh-km/CPU-s")
        print(f"load average (1 min) at the end: {out['load_avg_1min']}")


if __name__ == "__main__":
    main()
