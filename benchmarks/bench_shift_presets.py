"""Do the preference-shift presets move their statistic? The whole logs, no model.

    .venv/bin/python benchmarks/bench_shift_presets.py [--seeds 0 1 2] [--minutes 8]
        [--presets germany-speedfactor ...] [--json OUT.json]

For germany, the null shift germany-null and each single-preference shift (docs/cultures.md,
"Preference shifts"), SUMO simulates ``--minutes`` at each seed; every vehicle of the log is
replayed as the simulator measures a rollout (dlirl.sim.drives.reference_drives) and
dlirl.sim.probes.log_statistics gives mean speed, median time headway, std of ax and lane
changes per km. Per shift: its statistic's change against germany at the same seed (mean and
sd over the seeds), the null spread (RMS over the seeds of germany-null − germany, the same
statistic) and whether the change exceeds three times that spread in the direction the preset
is meant to move it. The culture-shift benchmark (bench_culture_shift.py) counts a shift only
where its gap exceeds three times the null spread on 40 test egos; this is the same check on
whole logs, before any model is involved.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any

from dlirl.sim.drives import reference_drives
from dlirl.sim.probes import log_statistics
from dlirl.synth.build import synthesize

#: shift preset -> (the statistic it is about, the direction it should move it: +1 up, -1 down)
SHIFTS = {
    "germany-speedfactor": ("mean_speed", -1),
    "germany-tau": ("median_time_headway", +1),
    "germany-accel": ("std_ax", -1),
    "germany-lcspeedgain": ("lane_changes_per_km", -1),
}


def stats_of(preset: str, minutes: float, seed: int) -> dict[str, Any]:
    started = time.process_time()
    ds = synthesize(preset, minutes, seed, progress=False)
    keys = ds.tracks[["recording_id", "track_id"]].drop_duplicates()
    drives, _ = reference_drives(ds, list(keys.itertuples(index=False, name=None)))
    out = log_statistics(drives)
    out["cpu_s"] = time.process_time() - started
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--minutes", type=float, default=8.0)
    ap.add_argument("--presets", nargs="+", default=list(SHIFTS), choices=list(SHIFTS))
    ap.add_argument("--json", help="write the figures to this file")
    a = ap.parse_args()
    names = ["germany", "germany-null", *a.presets]
    stats: dict[str, dict[int, dict[str, Any]]] = {}
    for name in names:
        stats[name] = {}
        for seed in a.seeds:
            stats[name][seed] = stats_of(name, a.minutes, seed)
            s = stats[name][seed]
            print(f"{name:22s} seed {seed}: " + ", ".join(
                f"{k} {v:.3f}" for k, v in s.items() if v is not None), file=sys.stderr)
    rows = []
    for name in a.presets:
        stat, sign = SHIFTS[name]
        change = [stats[name][s][stat] - stats["germany"][s][stat] for s in a.seeds]
        null = [stats["germany-null"][s][stat] - stats["germany"][s][stat] for s in a.seeds]
        mean = sum(change) / len(change)
        sd = math.sqrt(sum((c - mean) ** 2 for c in change) / max(len(change) - 1, 1))
        spread = math.sqrt(sum(n * n for n in null) / len(null))
        rows.append({"preset": name, "statistic": stat, "direction": sign,
                     "germany": [stats["germany"][s][stat] for s in a.seeds],
                     "shifted": [stats[name][s][stat] for s in a.seeds],
                     "change_mean": mean, "change_sd": sd, "null_spread": spread,
                     "counts": bool(sign * mean > 3 * spread),
                     "right_way_seeds": sum(sign * c > 0 for c in change)})
    print("| preset | statistic | germany (per seed) | shifted (per seed) | change, mean ± sd "
          "| null spread (RMS) | > 3 × spread, known way | seeds the known way |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['preset']} | {r['statistic']} | "
              + " / ".join(f"{x:.3f}" for x in r["germany"]) + " | "
              + " / ".join(f"{x:.3f}" for x in r["shifted"])
              + f" | {r['change_mean']:+.3f} ± {r['change_sd']:.3f} | {r['null_spread']:.3f} | "
              + ("yes" if r["counts"] else "no")
              + f" | {r['right_way_seeds']}/{len(a.seeds)} |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"seeds": a.seeds, "minutes": a.minutes, "stats": stats, "rows": rows},
                      f, indent=1)


if __name__ == "__main__":
    main()
