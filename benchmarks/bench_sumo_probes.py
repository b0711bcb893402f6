"""The probes' truth checked on SUMO's own drivers: each culture preset's car driver types run
in SUMO in the probe scenarios of dlirl.sim.probes, beside ``preset_truth`` (the textbook IDM
values the culture-shift benchmark judges recalibration against) and the same IDM driven in
dlirl's own simulator.

    .venv/bin/python benchmarks/bench_sumo_probes.py [--presets germany germany-speedfactor
        germany-tau] [--json]

Per driver type, its car vType exactly as ``dlirl synth`` writes it (IDM, SL2015), with
``speedDev`` 0 so that the car has the type's nominal desired speed (speedFactor x limit):

* free road: alone on a straight three-lane road at the preset's speed limit, started at 15 m/s
  and at 80 % of its desired speed (SUMO refuses to insert a car faster than its desired
  speed, so the probe's start above it is left out), 60 s; the mean speed over the last 10 s.
* time headway: behind a leader held at 10, 15 and 20 m/s (its maxSpeed), started at the
  leader's speed with a 2 s headway, 60 s; the mean bumper gap over the mean speed in the last
  10 s. A leader at or above the type's desired speed is not followed (as in
  ``preset_truth``). On one lane: on three lanes SUMO's drivers overtake a leader this slow
  rather than follow it.

The preset's figure is the share-weighted mean over its driver types, as in ``preset_truth``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
import xml.sax.saxutils as su
from pathlib import Path
from typing import Any

import numpy as np

from dlirl.features.schema import FeatureSchema
from dlirl.models.idm import IDMParams, IDMPolicy
from dlirl.models.policy import LongitudinalOnly
from dlirl.sim.probes import (
    DURATION,
    LEADER_SPEEDS,
    SETTLE_WINDOW,
    START_HEADWAY,
    preset_truth,
    probe,
)
from dlirl.synth.preset import CulturePreset, DriverType, load_preset
from dlirl.synth.sumo import run_tool

ROAD_LENGTH = 6000.0  # m: more than 60 s at any desired speed
STEP = 0.1  # s
FREE_START = 15.0  # m/s, the probe's lowest start
FREE_START_SHARE = 0.8  # of the desired speed: "started 20 % below it"
ROUTE = '<route id="r" edges="e"/>'


def _attr(**kw: object) -> str:
    return " ".join(f"{k}={su.quoteattr(str(v))}" for k, v in kw.items())


def _network(folder: Path, name: str, lanes: int, speed: float) -> str:
    (folder / f"{name}.nod.xml").write_text(
        f'<nodes><node id="a" x="0" y="0"/><node id="b" x="{ROAD_LENGTH}" y="0"/></nodes>\n')
    edge = _attr(id="e", **{"from": "a"}, to="b", numLanes=lanes, speed=speed, width=3.75)
    (folder / f"{name}.edg.xml").write_text(f"<edges><edge {edge}/></edges>\n")
    net = f"{name}.net.xml"
    run_tool("netconvert", ["--node-files", f"{name}.nod.xml", "--edge-files", f"{name}.edg.xml",
                            "--output-file", net, "--no-warnings", "true"], cwd=folder)
    return net


def _ego_vtype(preset: CulturePreset, d: DriverType) -> str:
    params = {k: f"{v:.6g}" for k, v in {**d.params, **preset.cars, "speedDev": 0.0}.items()}
    attrs = _attr(id="ego", vClass="passenger", carFollowModel="IDM", laneChangeModel="SL2015",
                  latAlignment="center", **params)
    return f"<vType {attrs}/>"


def _vehicle(**kw: object) -> str:
    return f"<vehicle {_attr(**{'route': 'r', 'depart': 0, 'departPos': 0, **kw})}/>"


def _run(folder: Path, net: str, elements: list[str]) -> dict[str, np.ndarray]:
    """Per vehicle id its FCD rows (t, x, speed) of a run of DURATION + 1 s of the route file
    made of ``elements`` (vTypes, the route "r", vehicles)."""
    (folder / "probe.rou.xml").write_text("\n".join(["<routes>", *elements, "</routes>"]) + "\n")
    run_tool("sumo", ["--net-file", net, "--route-files", "probe.rou.xml", "--end",
                      f"{DURATION + 1:g}", "--step-length", f"{STEP:g}", "--seed", "0",
                      "--fcd-output", "fcd.xml", "--no-warnings", "true", "--no-step-log",
                      "true"], cwd=folder)
    rows: dict[str, list[tuple[float, float, float]]] = {}
    for ts in ET.parse(folder / "fcd.xml").getroot():
        t = float(ts.get("time", "nan"))
        for v in ts:
            rows.setdefault(v.get("id", ""), []).append(
                (t, float(v.get("x", "nan")), float(v.get("speed", "nan"))))
    return {k: np.array(v) for k, v in rows.items()}


def _settled(a: np.ndarray) -> np.ndarray:
    return a[(a[:, 0] >= DURATION - SETTLE_WINDOW) & (a[:, 0] <= DURATION)]


def sumo_probes(preset: CulturePreset, folder: Path) -> dict[str, Any]:
    """Per driver type the free-road speeds and headways its SUMO car settles at."""
    limit = float(preset.road["speed_limit"])
    three = _network(folder, "three", 3, limit)
    one = _network(folder, "one", 1, limit)
    length = float(preset.cars["length"])
    out: dict[str, Any] = {}
    for d in preset.drivers:
        vtype = _ego_vtype(preset, d)
        v0 = float(d.params["speedFactor"]) * limit
        free = []
        for start in (FREE_START, FREE_START_SHARE * v0):
            rows = _run(folder, three, [vtype, ROUTE, _vehicle(id="ego", type="ego", departLane=1,
                                                               departSpeed=f"{start:.4f}")])
            free.append({"start": start, "speed": float(_settled(rows["ego"])[:, 2].mean())})
        heads = []
        for vl in LEADER_SPEEDS:
            if vl >= v0:  # not followed: as in preset_truth
                continue
            # the leader holds vl: its maxSpeed, no spread, strong enough to stay there
            lead = "<vType " + _attr(id="lead", vClass="passenger", carFollowModel="IDM",
                                     speedFactor=1, speedDev=0, maxSpeed=vl, accel=5, decel=9,
                                     length=length) + "/>"
            rows = _run(folder, one, [
                vtype, lead, ROUTE,
                _vehicle(id="lead", type="lead", departSpeed=vl, insertionChecks="none",
                         departPos=f"{START_HEADWAY * vl + length:.4f}"),
                _vehicle(id="ego", type="ego", departSpeed=vl, insertionChecks="none")])
            e, lead_rows = _settled(rows["ego"]), _settled(rows["lead"])
            n = min(len(e), len(lead_rows))
            gap = float((lead_rows[:n, 1] - e[:n, 1] - length).mean())
            heads.append({"leader_speed": vl, "gap": gap, "headway": gap / float(e[:n, 2].mean())})
        out[d.name] = {"desired_speed": v0, "free_road": free, "headway": heads}
    return out


def simulator_probes(preset: CulturePreset) -> dict[str, Any]:
    """Per driver type the probes of its textbook IDM driven in dlirl's simulator."""
    limit = float(preset.road["speed_limit"])
    schema = FeatureSchema.named("driving")
    out: dict[str, Any] = {}
    for d in preset.drivers:
        p = d.params
        pol = LongitudinalOnly(IDMPolicy(IDMParams(
            v0=float(p["speedFactor"]) * limit, T=float(p["tau"]), s0=float(p["minGap"]),
            a_max=float(p["accel"]), b=float(p["decel"])), schema))
        r = probe(pol)
        out[d.name] = {"free_road": [x["speed"] for x in r.free_road],
                       "time_headway": r.time_headway}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=["germany", "germany-speedfactor",
                                                      "germany-tau"])
    ap.add_argument("--json", action="store_true", help="print the JSON result")
    args = ap.parse_args()
    t0 = time.perf_counter()
    result: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="dlirl-sumo-probes-") as tmp:
        for name in args.presets:
            preset = load_preset(name)
            shares = np.array([d.share for d in preset.drivers], np.float64)
            shares /= shares.sum()
            sumo = sumo_probes(preset, Path(tmp))
            sim = simulator_probes(preset)
            truth = preset_truth(preset).to_json()
            names = [d.name for d in preset.drivers]

            def mix(values: list[float], shares: np.ndarray = shares) -> float:
                return float(shares @ np.array(values, np.float64))

            result[name] = {
                "truth": {"free_road": truth["desired_speed"], "headway": truth["probe_headway"]},
                "sumo": {
                    "free_road": mix([np.mean([f["speed"] for f in sumo[k]["free_road"]])
                                      for k in names]),
                    "headway": mix([np.mean([h["headway"] for h in sumo[k]["headway"]])
                                    for k in names])},  # every type follows the 10 m/s leader
                "simulator": {"free_road": mix([np.mean(sim[k]["free_road"]) for k in names]),
                              "headway": mix([sim[k]["time_headway"] for k in names])},
                "types": {k: {"sumo": sumo[k], "simulator": sim[k]} for k in names},
            }
            if not args.json:
                r = result[name]
                print(f"{name:22s} free road (m/s) truth {r['truth']['free_road']:.2f} sumo "
                      f"{r['sumo']['free_road']:.2f} simulator {r['simulator']['free_road']:.2f} | "
                      f"headway (s) truth {r['truth']['headway']:.3f} sumo "
                      f"{r['sumo']['headway']:.3f} simulator {r['simulator']['headway']:.3f}",
                      flush=True)
    result["wall_s"] = time.perf_counter() - t0
    if args.json:
        json.dump(result, sys.stdout, indent=1)
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
