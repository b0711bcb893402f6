"""What an oracle recalibration could do on the culture-shift benchmark's probe bars: the
recovery and the null spread of an estimator that knows every drawn training vehicle's own
preference exactly and averages them, for 2, 5, 10 (and more) target vehicles.

    .venv/bin/python benchmarks/bench_shift_oracle.py [--sizes 2 5 10 20 40] [--draws 20000]
        [--direct-speed 31.02 32.85] [--direct-headway 1.41] [--seed 0] [--json]

The culture-shift benchmark (benchmarks/bench_culture_shift.py) counts a probe's gap only where
|direct - the target's truth| exceeds 3 x the null spread, the RMS move of the probe when w is
recalibrated on germany-null (nothing to find) with n vehicles; and it asks that recalibration
move the probe by at least 70 % of the truth's shift. Both depend on how much n drawn drivers
tell about their culture, which has nothing to do with the model: the drivers of one culture
differ. This script measures that part alone, by Monte Carlo over the preset's vehicle mix
(the runner draws the n training vehicles at random from the target's training split, trucks
included):

* a vehicle is a car of driver type d with probability (1 - truck_share) x share_d, else a
  truck of type d (the truck vType overrides, ``dlirl synth``);
* its desired speed is SUMO's: speedFactor drawn from N(speedFactor_d, speedDev_d) (cut to
  SUMO's default [0.2, 2]) times the speed limit, at most its maxSpeed (trucks 25 m/s);
* its headway-probe value is its IDM's equilibrium headway behind the probe's leaders
  (dlirl.sim.probes.LEADER_SPEEDS below its desired speed), as ``preset_truth`` computes it
  for the cars.

Two oracles: **cars**, the mean over the drawn cars only (the probe's truth is the cars'; a
draw with no car moves nothing), and **all**, the mean over every drawn vehicle (what one w
fitted to the mix of cars and trucks would at best express). Per size: the null spread (RMS
over draws of the oracle's move on germany-null), the moved % of the truth's shift (mean, sd,
and the share of 5-draw means that reach 70 %), and whether the gap of a given direct
deployment counts by the benchmark's rule against the oracle's null spread.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from dlirl.sim.probes import LEADER_SPEEDS, preset_truth
from dlirl.synth.preset import CulturePreset, load_preset

#: SUMO's default cut-offs of the drawn speedFactor.
SPEED_FACTOR_BOUNDS = (0.2, 2.0)
#: (shift, target preset, probe, the PresetTruth field) of the benchmark's probe bars.
SHIFTS = (("speedfactor", "germany-speedfactor", "free_road", "desired_speed"),
          ("tau", "germany-tau", "headway", "probe_headway"))
DRAWS_PER_BAR = 5  # the draws per size
BAR = 70.0  # % of the truth's shift


@dataclass(frozen=True)
class VehicleKind:
    """One kind of vehicle of a preset's mix: a car or truck vType of one driver type."""

    probability: float
    truck: bool
    params: dict[str, float]


def vehicle_kinds(preset: CulturePreset) -> list[VehicleKind]:
    ts = float(preset.demand["truck_share"])
    shares = np.array([d.share for d in preset.drivers], np.float64)
    shares = shares / shares.sum()
    kinds = []
    for d, share in zip(preset.drivers, shares, strict=True):
        kinds.append(VehicleKind(share * (1.0 - ts), False, {**d.params, **preset.cars}))
        if ts > 0:
            kinds.append(VehicleKind(share * ts, True, {**d.params, **preset.trucks}))
    return kinds


def headway_probe(p: dict[str, float], v0: np.ndarray) -> np.ndarray:
    """The IDM's equilibrium headway (s) behind the probe's leaders slower than v0, averaged."""
    v = np.asarray(LEADER_SPEEDS, np.float64)[None, :]
    v0 = v0[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        gap = (p["minGap"] + v * p["tau"]) / np.sqrt(1.0 - (v / v0) ** p["delta"])
        heads = np.where(v < v0, gap / v, np.nan)
        return np.nanmean(heads, axis=1)


def draw_fleet(preset: CulturePreset, n: int, draws: int, rng: np.random.Generator
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """[draws, n] desired speeds (m/s), headway-probe values (s) and car flags."""
    kinds = vehicle_kinds(preset)
    limit = float(preset.road["speed_limit"])
    which = rng.choice(len(kinds), size=(draws, n), p=[k.probability for k in kinds])
    speed = np.empty((draws, n))
    head = np.empty((draws, n))
    for i, k in enumerate(kinds):
        m = which == i
        sf = np.clip(rng.normal(k.params["speedFactor"], k.params.get("speedDev", 0.0),
                                int(m.sum())), *SPEED_FACTOR_BOUNDS)
        v0 = np.minimum(sf * limit, k.params.get("maxSpeed", np.inf))
        speed[m], head[m] = v0, headway_probe(k.params, v0)
    cars = ~np.array([k.truck for k in kinds])[which]
    return speed, head, cars


def oracle(values: np.ndarray, cars: np.ndarray, *, cars_only: bool, fallback: float
           ) -> np.ndarray:
    """Per draw the mean of the drawn vehicles' values (cars only: ``fallback`` without one)."""
    if not cars_only:
        return values.mean(axis=1)
    n = cars.sum(axis=1)
    s = np.where(cars, values, 0.0).sum(axis=1)
    return np.where(n > 0, s / np.maximum(n, 1), fallback)


def population(preset: CulturePreset, rng: np.random.Generator, size: int = 400_000
               ) -> dict[str, dict[str, float]]:
    """The mix's mean desired speed and headway-probe value: all vehicles and cars only."""
    speed, head, cars = draw_fleet(preset, size, 1, rng)
    return {"all": {"free_road": float(speed.mean()), "headway": float(np.nanmean(head))},
            "cars": {"free_road": float(speed[cars].mean()),
                     "headway": float(np.nanmean(head[cars]))}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[2, 5, 10, 20, 40])
    ap.add_argument("--draws", type=int, default=20_000, help="Monte Carlo draws per size")
    ap.add_argument("--direct-speed", type=float, nargs="+", default=[31.02, 32.85],
                    help="free-road probes of direct deployment to test the count rule "
                         "with (m/s; defaults: the learned and the idm archetype's)")
    ap.add_argument("--direct-headway", type=float, nargs="+", default=[1.41],
                    help="headway probes of direct deployment (s; default: the learned one)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print the JSON result")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    null = load_preset("germany-null")
    pop = {name: population(load_preset(name), rng)
           for name in ("germany", "germany-null", "germany-speedfactor", "germany-tau")}
    result: dict[str, Any] = {"population": pop, "truth": {
        name: preset_truth(load_preset(name)).to_json()
        for name in ("germany", "germany-speedfactor", "germany-tau")}, "shifts": {}}
    directs = {"free_road": args.direct_speed, "headway": args.direct_headway}
    for shift, target_name, probe, field in SHIFTS:
        target = load_preset(target_name)
        truth_src = result["truth"]["germany"][field]
        truth_shift = result["truth"][target_name][field] - truth_src
        rows = []
        for n in args.sizes:
            for kind in ("cars", "all"):
                start = pop["germany"][kind][probe]  # the oracle's own source value
                per = {}
                for label, preset in (("null", null), ("target", target)):
                    speed, head, cars = draw_fleet(preset, n, args.draws, rng)
                    values = speed if probe == "free_road" else head
                    per[label] = oracle(values, cars, cars_only=kind == "cars", fallback=start)
                null_rms = float(np.sqrt(np.mean((per["null"] - start) ** 2)))
                moved = 100.0 * (per["target"] - start) / truth_shift
                fives = moved[: len(moved) // DRAWS_PER_BAR * DRAWS_PER_BAR].reshape(
                    -1, DRAWS_PER_BAR).mean(axis=1)
                truth_tgt = truth_src + truth_shift
                rows.append({
                    "n": n, "oracle": kind, "null_spread": null_rms,
                    "moved_pct_mean": float(moved.mean()), "moved_pct_sd": float(moved.std()),
                    "five_draw_means_reaching_bar": float(np.mean(fives >= BAR)),
                    "counts": {f"{d:g}": bool(abs(d - truth_tgt) > 3 * null_rms)
                               for d in directs[probe]}})
        result["shifts"][shift] = {"target": target_name, "probe": probe,
                                   "truth_shift": truth_shift, "rows": rows}
        if not args.json:
            print(f"{shift} ({probe} probe, truth's shift {truth_shift:+.3f}):")
            for r in rows:
                counts = ", ".join(f"direct {k}: {'counts' if v else 'does not count'}"
                                   for k, v in r["counts"].items())
                print(f"  n {r['n']:3d} oracle {r['oracle']:4s} null spread "
                      f"{r['null_spread']:.3f}  moved {r['moved_pct_mean']:6.1f} ± "
                      f"{r['moved_pct_sd']:5.1f} %  5-draw means >= {BAR:.0f} %: "
                      f"{100 * r['five_draw_means_reaching_bar']:5.1f} %  ({counts})")
    if args.json:
        json.dump(result, sys.stdout, indent=1)
        print()
    else:
        print("population means (all vehicles / cars):", json.dumps(pop))
    return 0


if __name__ == "__main__":
    sys.exit(main())
