"""Car following on the built-in NGSIM I-80 lane-1 data in closed loop, and what the learned
models' actions respond to.

    .venv/bin/python benchmarks/bench_car_following.py [--epochs 3] [--localized-epochs N]
        [--archetype-epochs N] [--test-share 0.3] [--val-share 0.1] [--seed 0] [--json]

Split by time block, because a platoon's vehicles are correlated: the vehicles that enter in the
last ``--test-share`` of the recording's time are the test egos, those entering in the
``--val-share`` before it validate, the rest train. Training and validation use only samples
before the test block. Every test ego is driven in the closed-loop simulator behind its logged
leader (``agents="log"``: the other vehicles replay their logs; lateral action held at 0).

Per model: spacing RMSE (m; while the ego has a logged leader, its simulated gap minus its logged
gap, which is the logged minus the simulated position), speed RMSE (m/s), min speed, at-fault
collisions, clipped share, ADE, and the ratios of the two RMSEs to the better calibrated IDM
(the lower spacing RMSE of the one-step and the spacing fit on these test egos). Models: replay
(the floor), constant velocity, IDM one-step, IDM spacing-calibrated, the localized LSTM at 100 %
and the DLIRL archetype (learned cumulants) trained on I-80.

Sensitivity (dlirl.train.copycat.sensitivities; BENCHMARKS.md): on the test samples, the change
of the mean predicted ax (m/s²) when ax_prev gets -1 m/s² in the last frame / in every frame,
when vx gets -1 m/s in every frame, and when the front gap is halved (the state's front gap and
headway, ttc_front where it is a real time to collision, and the observation's gap).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict
from typing import Any

import numpy as np
import pandas as pd

from dlirl.data.builtin import load_builtin
from dlirl.data.dataset import Dataset
from dlirl.experiments.evaluate import LongitudinalOnly
from dlirl.features.extract import extract_samples
from dlirl.features.resample import resample
from dlirl.features.schema import FeatureSchema
from dlirl.models.idm import calibrate_idm
from dlirl.models.policy import Policy
from dlirl.sim import ConstantVelocityPolicy, ReplayPolicy, simulate
from dlirl.train import train_archetype, train_localized
from dlirl.train.copycat import sensitivities

LEARNED = ("localized LSTM 100 %", "DLIRL archetype")


def time_blocks(ds: Dataset, test_share: float, val_share: float) -> tuple[dict[str, list[str]], float]:
    """Vehicle keys per block (by the time each vehicle enters), and the test block's start."""
    tr = ds.tracks
    first = tr.groupby(["recording_id", "track_id"])["t"].min()
    t0, t1 = float(tr["t"].min()), float(tr["t"].max())
    t_test = t0 + (1.0 - test_share) * (t1 - t0)
    t_val = t0 + (1.0 - test_share - val_share) * (t1 - t0)
    keys = np.array([f"{r}/{k}" for r, k in first.index])
    ft = first.to_numpy()
    return {"train": keys[ft < t_val].tolist(), "val": keys[(ft >= t_val) & (ft < t_test)].tolist(),
            "test": keys[ft >= t_test].tolist()}, t_test


def logged_leader_gaps(ds: Dataset, rate: float) -> pd.DataFrame:
    """Per (track, decision step) of the resampled log: x, vx and the bumper gap to the vehicle
    ahead in the lane (NaN for the first vehicle)."""
    rs = resample(ds, rate).sort_values(["recording_id", "t", "x"], kind="stable")
    same = (rs["recording_id"].to_numpy()[1:] == rs["recording_id"].to_numpy()[:-1]) & (
        np.isclose(rs["t"].to_numpy()[1:], rs["t"].to_numpy()[:-1])) & (
        rs["lane_id"].to_numpy()[1:] == rs["lane_id"].to_numpy()[:-1])
    x, length = rs["x"].to_numpy(), rs["length"].to_numpy()
    gap = np.full(len(rs), np.nan)
    gap[:-1] = np.where(same, x[1:] - x[:-1] - (length[1:] + length[:-1]) / 2, np.nan)
    return pd.DataFrame({"track_id": rs["track_id"].to_numpy(),
                         "step": np.rint(rs["t"].to_numpy() * rate).astype(np.int64),
                         "x_log": x, "vx_log": rs["vx"].to_numpy(), "gap_log": gap})


def closed_loop(policy: Policy, ds: Dataset, test: list[str], log: pd.DataFrame,
                rate: float) -> dict[str, Any]:
    res = simulate(policy, ds, vehicles=test, agents="log", progress=False)
    tr = res.rollouts.tracks
    tr = tr[tr["simulated"]]
    m = pd.DataFrame({"track_id": tr["track_id"].to_numpy(),
                      "step": np.rint(tr["t"].to_numpy() * rate).astype(np.int64),
                      "x": tr["x"].to_numpy(), "vx": tr["vx"].to_numpy()}).merge(
        log, on=["track_id", "step"], how="left", validate="one_to_one")
    led = np.isfinite(m["gap_log"].to_numpy())
    pos_err = (m["x_log"] - m["x"]).to_numpy()
    spd_err = (m["vx"] - m["vx_log"]).to_numpy()
    t = res.totals
    return {
        "spacing_rmse_m": float(np.sqrt(np.mean(pos_err[led] ** 2))),
        "speed_rmse_mps": float(np.sqrt(np.mean(spd_err ** 2))),
        "min_speed_mps": float(tr["vx"].min()),
        "at_fault_collisions": int(res.per_ego["collision_ahead"].sum()),
        "at_fault_collision_rate": float(t["at_fault_collision_rate"]),
        "clipped_share": float(t["clipped_share"]),
        "ade_m": float(t["ade_mean"]),
        "egos": int(t["egos"]), "ego_steps": int(t["ego_steps"]),
        "led_share": float(led.mean()),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--epochs", type=int, default=3, help="epochs of both learned models")
    ap.add_argument("--localized-epochs", type=int, default=None)
    ap.add_argument("--archetype-epochs", type=int, default=None)
    ap.add_argument("--test-share", type=float, default=0.3)
    ap.add_argument("--val-share", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    started = time.perf_counter()
    ds = load_builtin("ngsim-i80-lane1")
    schema = FeatureSchema()
    rate = schema.decision_rate_hz
    blocks, t_test = time_blocks(ds, args.test_share, args.val_share)
    samples = extract_samples(ds, schema)
    keys = samples.vehicle_keys()
    before = samples.t < t_test
    part = {"train": samples.select(np.isin(keys, blocks["train"]) & before),
            "val": samples.select(np.isin(keys, blocks["val"]) & before),
            "test": samples.select(np.isin(keys, blocks["test"]))}
    log = logged_leader_gaps(ds, rate)
    le = args.localized_epochs or args.epochs
    ae = args.archetype_epochs or args.epochs
    timings: dict[str, float] = {}

    def timed(name: str, fn: Any) -> Any:
        t0 = time.perf_counter()
        out = fn()
        timings[name] = time.perf_counter() - t0
        return out

    idm1 = timed("IDM one-step", lambda: calibrate_idm(part["train"], lateral=False))
    idms = timed("IDM spacing", lambda: calibrate_idm(part["train"], lateral=False,
                                                        method="spacing"))
    loc = timed(LEARNED[0], lambda: train_localized(part["train"], part["val"], epochs=le,
                                                    seed=args.seed, progress=False))
    arch = timed(LEARNED[1], lambda: train_archetype(part["train"], part["val"], epochs=ae,
                                                     seed=args.seed, progress=False))
    models: dict[str, Policy] = {
        "replay": ReplayPolicy(schema), "constant velocity": ConstantVelocityPolicy(schema),
        "IDM one-step": idm1, "IDM spacing": idms,
        LEARNED[0]: loc.policy(), LEARNED[1]: arch.policy(),
    }
    rows: dict[str, dict[str, Any]] = {}
    for name, pol in models.items():
        driven = pol if name in ("replay", "constant velocity") else LongitudinalOnly(pol)
        rows[name] = closed_loop(driven, ds, blocks["test"], log, rate)
        if name.startswith("IDM") or name in LEARNED:
            rows[name]["sensitivity"] = sensitivities(pol, part["test"])
    better = min(("IDM one-step", "IDM spacing"), key=lambda n: rows[n]["spacing_rmse_m"])
    for r in rows.values():
        r["spacing_ratio"] = r["spacing_rmse_m"] / rows[better]["spacing_rmse_m"]
        r["speed_ratio"] = r["speed_rmse_mps"] / rows[better]["speed_rmse_mps"]
    result = {
        "data": "ngsim-i80-lane1", "schema": list(schema.columns),
        "split": {b: len(v) for b, v in blocks.items()} | {"t_test_s": t_test},
        "samples": {b: len(p) for b, p in part.items()},
        "epochs": {"localized": le, "archetype": ae},
        "chosen_epoch": {LEARNED[0]: _best_epoch(loc.meta), LEARNED[1]: _best_epoch(arch.meta)},
        "idm": {"one-step": asdict(idm1.params), "spacing": asdict(idms.params), "better": better},
        "models": rows, "train_s": timings, "wall_s": time.perf_counter() - started,
        "load_avg": os.getloadavg(), "cpus": os.cpu_count(),
    }
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        print()
    else:
        print(_table(result))
    return 0


def _best_epoch(meta: dict[str, Any]) -> int | None:
    """The epoch whose parameters training kept (the lowest validation loss)."""
    h = meta.get("history") or []
    return int(min(h, key=lambda r: r["val_loss"])["epoch"]) if h else None


def _table(r: dict[str, Any]) -> str:
    lines = [f"I-80 lane 1, time-block split {r['split']}, samples {r['samples']}, "
             f"better IDM: {r['idm']['better']}",
             f"{'model':<22}{'spacing m':>10}{'speed m/s':>10}{'x IDM':>12}{'min v':>7}"
             f"{'at-fault':>9}{'clipped':>8}{'ADE m':>7}"]
    for name, m in r["models"].items():
        lines.append(f"{name:<22}{m['spacing_rmse_m']:>10.2f}{m['speed_rmse_mps']:>10.2f}"
                     f"{m['spacing_ratio']:>6.2f}/{m['speed_ratio']:<5.2f}{m['min_speed_mps']:>7.2f}"
                     f"{m['at_fault_collisions']:>9d}{m['clipped_share']:>8.3f}{m['ade_m']:>7.2f}")
    lines.append(f"\nsensitivity of the mean predicted ax (m/s²) on {r['samples']['test']} test samples")
    lines.append(f"{'model':<22}{'ax_prev last':>13}{'ax_prev all':>12}{'vx all':>8}"
                 f"{'gap / 2':>9}")
    for name, m in r["models"].items():
        s = m.get("sensitivity")
        if s:
            lines.append(f"{name:<22}{s['ax_prev_last']:>+13.3f}{s['ax_prev_all']:>+12.3f}"
                         f"{s['vx_all']:>+8.3f}{s['gap_half']:>+9.3f}")
    lines.append(f"\nwall {r['wall_s']:.0f} s (training {r['train_s']}), load {r['load_avg']}")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
