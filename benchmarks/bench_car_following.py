"""Car following on the built-in NGSIM I-80 lane-1 data in closed loop, the same models driven
on SUMO `usa` car following (transfer), and what the learned models' actions respond to.

    .venv/bin/python benchmarks/bench_car_following.py [--epochs 3] [--localized-epochs N]
        [--archetype-epochs N] [--schema car-following] [--recovery none [perturb ...]]
        [--selection loss|closed-loop] [--models localized archetype localized+idm] [--speed-std 2]
        [--gap-std 3] [--unroll-horizon 15] [--unroll-weight 1] [--unroll-every 1]
        [--drop-prev-action]
        [--usa-minutes 3]
        [--usa-egos 40] [--no-transfer] [--cache out/bench-cache] [--test-share 0.3]
        [--val-share 0.1] [--val-egos 20] [--seed 0] [--ensemble 1] [--json]

Split by time block, because a platoon's vehicles are correlated: the vehicles that enter in the
last ``--test-share`` of the recording's time are the test egos, those entering in the
``--val-share`` before it validate, the rest train. Training and validation use only samples
before the test block. Every test ego is driven in the closed-loop simulator behind its logged
leader (``agents="log"``: the other vehicles replay their logs; lateral action held at 0).

Per model: spacing RMSE (m; while the ego has a logged leader, its simulated gap minus its logged
gap, which is the logged minus the simulated position), speed RMSE (m/s), min speed, at-fault
collisions, clipped share, ADE, and the ratios of the two RMSEs to the better calibrated IDM
(the lower spacing RMSE of the one-step and the spacing fit on these test egos); in the JSON
also the speed error per band of the logged speed (``speed_error_by_band``: steps, mean,
RMSE per SPEED_BANDS band), which the table prints for the transfer. Models: replay
(the floor), constant velocity, IDM one-step, IDM spacing-calibrated, and per ``--recovery``
method the localized LSTM at 100 % and the DLIRL archetype (learned cumulants) trained on
I-80, each choosing its epoch by ``--selection`` (closed-loop: dlirl.train.selection on the
validation block's vehicles, driven before the test block). ``--models`` trains only some of
the two; ``localized+idm`` adds the LSTM as the residual on an IDM prior (``prior="idm"``,
dlirl.models.idm_residual), trained like the localized LSTM; ``--drop-prev-action`` leaves
ax_prev out of the learned models' state. ``--speed-std``, ``--gap-std`` (perturbed histories,
dlirl.train.recovery.RecoveryOptions), ``--unroll-horizon``, ``--unroll-weight`` and
``--unroll-every`` (the unrolled loss) are the recovery settings compared in BENCHMARKS.md:
choose them by
``validation`` (the kept epoch's closed-loop score on the validation egos), never by the test
figures.

Transfer (unless ``--no-transfer``): the same models, trained on I-80, drive ``--usa-egos``
cars of SUMO's ``usa`` culture (``--usa-minutes`` of it, seed 0, cached in ``--cache``) that
keep their lane throughout, longitudinally only, behind their logged leaders. The reference
is the better I-80 IDM; the oracle is the true IDM of each ego's SUMO driver type (the
preset's accel, decel, tau, minGap; v0 = speedFactor x the speed limit), driven per type.

Ensemble (``--ensemble K`` > 1): each learned model is K members trained with seeds ``--seed``
S, S+1, ..., S+K-1, each choosing its own epoch by ``--selection`` on its own seed's validation
egos (so member k is the single model of ``--seed S+k``), driven as one policy
(dlirl.models.policy.EnsemblePolicy: the mean of the members' expected actions); the row
"<model> ensemble of K" is the ensemble, the rows "<model> seed s" its members driven alone on the
same egos. The usa egos are chosen by ``--seed`` S, as for the single model of seed S. Its
training time is the K members' (each member's in the JSON's ``member_train_cpu_s``).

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
from typing import Any, get_args

import numpy as np
import pandas as pd

from dlirl.data.builtin import load_builtin
from dlirl.data.dataset import Dataset
from dlirl.experiments.config import Cumulants
from dlirl.features.extract import extract_samples
from dlirl.features.resample import resample
from dlirl.features.schema import SCHEMA_NAMES, FeatureSchema
from dlirl.models.idm import IDMParams, IDMPolicy, calibrate_idm
from dlirl.models.policy import EnsemblePolicy, LongitudinalOnly, Policy
from dlirl.sim import ConstantVelocityPolicy, ReplayPolicy, simulate
from dlirl.train import SELECTIONS, train_archetype, train_localized
from dlirl.train.choices import RECOVERY_METHODS
from dlirl.train.copycat import sensitivities
from dlirl.train.recovery import RecoveryOptions
from dlirl.train.selection import CRITERION, VALIDATION_EGOS, ClosedLoopValidator
from dlirl.train.unroll import UNROLL_EVERY, UNROLL_HORIZON, UNROLL_WEIGHT

LEARNED = ("localized LSTM 100 %", "DLIRL archetype", "localized LSTM + IDM prior")
#: m/s: the bands of the logged speed over which the speed error is broken down (where in the
#: speed profile a model fails: the SUMO ``usa`` regime reaches speeds and closing speeds that
#: the I-80 stop-and-go never shows).
SPEED_BANDS = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0, np.inf)
ORACLE = "true SUMO IDM (oracle)"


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
    return pd.DataFrame({"recording_id": rs["recording_id"].astype(str).to_numpy(),
                         "track_id": rs["track_id"].to_numpy(),
                         "step": np.rint(rs["t"].to_numpy() * rate).astype(np.int64),
                         "x_log": x, "vx_log": rs["vx"].to_numpy(), "gap_log": gap})


def closed_loop(drivers: list[tuple[Policy, list[str]]], ds: Dataset, log: pd.DataFrame,
                rate: float) -> dict[str, Any]:
    """Figures of the egos of every (policy, ego keys) pair driven in ``ds``, pooled (one pair
    per model; the oracle drives each SUMO driver type's egos with its own IDM)."""
    merged, per_ego = [], []
    for policy, egos in drivers:
        res = simulate(policy, ds, egos=egos, agents="log", progress=False)
        tr = res.rollouts.tracks
        tr = tr[tr["simulated"]]
        merged.append(pd.DataFrame({
            "recording_id": tr["recording_id"].astype(str).to_numpy(),
            "track_id": tr["track_id"].to_numpy(),
            "step": np.rint(tr["t"].to_numpy() * rate).astype(np.int64),
            "x": tr["x"].to_numpy(), "vx": tr["vx"].to_numpy()}).merge(
            log, on=["recording_id", "track_id", "step"], how="left", validate="one_to_one"))
        per_ego.append(res.per_ego)
    m, pe = pd.concat(merged, ignore_index=True), pd.concat(per_ego, ignore_index=True)
    led = np.isfinite(m["gap_log"].to_numpy())
    pos_err = (m["x_log"] - m["x"]).to_numpy()
    spd_err = (m["vx"] - m["vx_log"]).to_numpy()
    steps = int(pe["steps"].sum())
    return {
        "spacing_rmse_m": float(np.sqrt(np.mean(pos_err[led] ** 2))),
        "speed_rmse_mps": float(np.sqrt(np.mean(spd_err ** 2))),
        "min_speed_mps": float(m["vx"].min()),
        "at_fault_collisions": int(pe["collision_ahead"].sum()),
        "at_fault_collision_rate": float(pe["collision_ahead"].mean()),
        "clipped_share": float(pe["clipped_actions"].sum() / steps) if steps else 0.0,
        "ade_m": float(pe.loc[pe["steps"] > 0, "ade_m"].mean()),
        "egos": len(pe), "ego_steps": steps, "led_share": float(led.mean()),
        "speed_error_by_band": speed_error_by_band(m["vx_log"].to_numpy(), spd_err),
    }


def speed_error_by_band(vx_log: np.ndarray, err: np.ndarray) -> list[dict[str, Any]]:
    """Per band of SPEED_BANDS of the logged speed (m/s): its steps, the mean (bias; positive =
    the model drives faster than the log) and the RMSE of the simulated minus the logged
    speed."""
    band = np.digitize(vx_log, SPEED_BANDS[1:-1], right=True)
    n = np.bincount(band, minlength=len(SPEED_BANDS) - 1)
    total = np.bincount(band, err, minlength=n.size)
    sq = np.bincount(band, err ** 2, minlength=n.size)
    with np.errstate(invalid="ignore", divide="ignore"):
        return [{"low_mps": SPEED_BANDS[k],
                 "high_mps": SPEED_BANDS[k + 1] if np.isfinite(SPEED_BANDS[k + 1]) else None,
                 "steps": int(n[k]),
                 "mean_mps": float(total[k] / n[k]), "rmse_mps": float(np.sqrt(sq[k] / n[k]))}
                for k in range(n.size)]


def sumo_usa(minutes: float, cache: str) -> Dataset:
    """SUMO's ``usa`` culture, seed 0, synthesised once into ``cache`` (the experiments'
    culture cache)."""
    from pathlib import Path

    from dlirl.experiments.config import CultureSpec
    from dlirl.experiments.runner import prepare_culture

    spec = CultureSpec.model_validate({"preset": "usa", "minutes": float(minutes), "seed": 0})
    return Dataset.open(prepare_culture(spec, Path(cache)))


def lane_keeping_cars(ds: Dataset, n: int, seed: int) -> list[str]:
    """A seeded choice of ``n`` cars that keep one lane throughout (car following only)."""
    tr = ds.tracks
    g = tr.groupby(["recording_id", "track_id"])
    one = (g["lane_id"].nunique() == 1) & (g["vehicle_class"].first() == "car")
    keys = sorted(f"{r}/{k}" for r, k in one[one].index)
    rng = np.random.default_rng(seed)
    return sorted(rng.choice(keys, size=min(n, len(keys)), replace=False).tolist())


def oracle_drivers(ds: Dataset, egos: list[str], schema: FeatureSchema
                   ) -> list[tuple[Policy, list[str]]]:
    """Per SUMO driver type of the ``usa`` preset, its true IDM and its egos."""
    from dlirl.synth.preset import load_preset

    preset = load_preset("usa")
    limit = float(preset.road["speed_limit"])
    tr = ds.tracks
    types = tr.groupby(["recording_id", "track_id"])["driver_type"].first()
    kind = {f"{r}/{k}": str(d) for (r, k), d in types.items()}
    out: list[tuple[Policy, list[str]]] = []
    for d in preset.drivers:
        mine = [e for e in egos if kind.get(e) == d.name]
        if mine:
            p = d.params
            params = IDMParams(v0=float(p["speedFactor"]) * limit, T=float(p["tau"]),
                               s0=float(p["minGap"]), a_max=float(p["accel"]),
                               b=float(p["decel"]))
            out.append((LongitudinalOnly(IDMPolicy(params, schema)), mine))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--epochs", type=int, default=3, help="epochs of both learned models")
    ap.add_argument("--localized-epochs", type=int, default=None)
    ap.add_argument("--archetype-epochs", type=int, default=None)
    ap.add_argument("--schema", choices=SCHEMA_NAMES, default="car-following")
    ap.add_argument("--recovery", nargs="+", choices=RECOVERY_METHODS, default=["none"],
                    help="recovery methods to compare (each trains both learned models)")
    ap.add_argument("--selection", choices=SELECTIONS, default="loss")
    ap.add_argument("--models", nargs="+", choices=("localized", "archetype", "localized+idm"),
                    default=["localized", "archetype"], help="which learned models to train")
    defaults = RecoveryOptions()
    ap.add_argument("--speed-std", type=float, default=defaults.speed_std,
                    help="m/s, perturbed histories' speed deviation")
    ap.add_argument("--gap-std", type=float, default=defaults.gap_std,
                    help="m, perturbed histories' further position deviation")
    ap.add_argument("--unroll-horizon", type=int, default=UNROLL_HORIZON,
                    help="decision steps of the unrolled loss")
    ap.add_argument("--unroll-weight", type=float, default=UNROLL_WEIGHT,
                    help="weight of the unrolled loss")
    ap.add_argument("--unroll-every", type=int, default=UNROLL_EVERY,
                    help="the unrolled loss on every k-th minibatch, at k times its weight")
    ap.add_argument("--drop-prev-action", action="store_true",
                    help="the learned models without ax_prev/ay_prev in their state")
    ap.add_argument("--usa-minutes", type=float, default=3.0)
    ap.add_argument("--usa-egos", type=int, default=40)
    ap.add_argument("--no-transfer", action="store_true", help="skip the SUMO usa transfer")
    ap.add_argument("--cache", default="out/bench-cache", help="where SUMO's usa is kept")
    ap.add_argument("--test-share", type=float, default=0.3)
    ap.add_argument("--val-share", type=float, default=0.1)
    ap.add_argument("--val-egos", type=int, default=VALIDATION_EGOS,
                    help="validation egos of closed-loop selection (at most the validation "
                         "block's vehicles)")
    ap.add_argument("--archetype-cumulants", choices=get_args(Cumulants), default="learned",
                    help="the archetype's cumulant mode (docs/models.md, \"Cumulant modes\"); "
                         "the computed ones (rollout, idm) fit w alone: recovery, epochs and "
                         "selection do not apply to them")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ensemble", type=int, default=1,
                    help="K: each learned model an ensemble of K members, seeds S..S+K-1")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.ensemble < 1:
        ap.error(f"--ensemble must be at least 1, not {args.ensemble}")
    started = time.perf_counter()
    ds = load_builtin("ngsim-i80-lane1")
    schema = FeatureSchema.named(args.schema)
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
    cpu: dict[str, float] = {}  # this process's CPU s: comparable on a loaded machine

    def timed(name: str, fn: Any) -> Any:
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        timings[name], cpu[name] = time.perf_counter() - t0, time.process_time() - c0
        return out

    # training sees only the log before the test block: recovery rollouts and the closed-loop
    # validation of the validation block's vehicles too
    past = ds.filter(t_max=t_test)
    options: dict[str, Any] = {"drop_prev_action": True} if args.drop_prev_action else {}
    rec_kw = {"recovery_options": RecoveryOptions(speed_std=args.speed_std, gap_std=args.gap_std),
              "unroll_horizon": args.unroll_horizon, "unroll_weight": args.unroll_weight,
              "unroll_every": args.unroll_every}
    seeds = list(range(args.seed, args.seed + args.ensemble))

    def member_options(seed: int) -> dict[str, Any]:
        if args.selection != "closed-loop":
            return options
        return options | {"validate": ClosedLoopValidator(
            past, blocks["val"], egos=args.val_egos, seed=seed, longitudinal_only=True,
            schema=schema)}
    idm1 = timed("IDM one-step", lambda: calibrate_idm(part["train"], lateral=False))
    idms = timed("IDM spacing", lambda: calibrate_idm(part["train"], lateral=False,
                                                        method="spacing"))
    models: dict[str, Policy] = {
        "replay": ReplayPolicy(schema), "constant velocity": ConstantVelocityPolicy(schema),
        "IDM one-step": idm1, "IDM spacing": idms,
    }
    learned: dict[str, list[Any]] = {}  # per learned model its members (one without --ensemble)
    members: dict[str, Policy] = {}  # with --ensemble: "<model> seed s" -> that member alone
    member_cpu: dict[str, list[float]] = {}
    trainers = (  # --models flag, row name, trainer, epochs, extra keywords
        ("localized", LEARNED[0], train_localized, le, {}),
        ("archetype", LEARNED[1], train_archetype, ae, {"cumulants": args.archetype_cumulants}),
        ("localized+idm", LEARNED[2], train_localized, le, {"prior": "idm"}),  # IDM residual
    )
    for method in args.recovery:
        # the recovery keywords exist once the recovery methods are merged: "none" passes none
        rec = {"recovery": method, "dataset": past, **rec_kw} if method != "none" else {}
        tag = f" [{method}]" if len(args.recovery) > 1 else ""
        for flag, base, train, epochs, extra in trainers:
            if flag not in args.models:
                continue
            name = base + tag + (f" ensemble of {args.ensemble}" if args.ensemble > 1 else "")
            got: list[Any] = []
            t0, c0 = time.perf_counter(), time.process_time()
            for seed in seeds:
                c1 = time.process_time()
                got.append(train(part["train"], part["val"], epochs=epochs, seed=seed,
                                 progress=False, **member_options(seed), **rec, **extra))
                member_cpu.setdefault(name, []).append(time.process_time() - c1)
                if args.ensemble > 1:
                    members[f"{base}{tag} seed {seed}"] = got[-1].policy()
            learned[name] = got
            timings[name], cpu[name] = time.perf_counter() - t0, time.process_time() - c0
    models.update({name: EnsemblePolicy([m.policy() for m in got]) if len(got) > 1
                   else got[0].policy() for name, got in learned.items()})
    rows: dict[str, dict[str, Any]] = {}
    for name, pol in (models | members).items():
        driven = pol if name in ("replay", "constant velocity") else LongitudinalOnly(pol)
        rows[name] = closed_loop([(driven, blocks["test"])], ds, log, rate)
        if name.startswith("IDM") or name in learned:
            rows[name]["sensitivity"] = sensitivities(pol, part["test"])
    better = min(("IDM one-step", "IDM spacing"), key=lambda n: rows[n]["spacing_rmse_m"])
    _ratios(rows, better)
    result: dict[str, Any] = {
        "data": "ngsim-i80-lane1", "schema": args.schema, "recovery": args.recovery,
        "selection": args.selection,
        "split": {b: len(v) for b, v in blocks.items()} | {"t_test_s": t_test},
        "samples": {b: len(p) for b, p in part.items()},
        "epochs": {"localized": le, "archetype": ae},
        "ensemble": {"k": args.ensemble, "seeds": seeds},
        "chosen_epoch": {name: _one([best_epoch(m.meta) for m in got])
                         for name, got in learned.items()},
        "validation": {name: _one([chosen_validation(m.meta) for m in got])
                       for name, got in learned.items()},
        "recovery_settings": {"speed_std": args.speed_std, "gap_std": args.gap_std,
                              "unroll_horizon": args.unroll_horizon,
                              "unroll_weight": args.unroll_weight,
                              "unroll_every": args.unroll_every},
        "idm": {"one-step": asdict(idm1.params), "spacing": asdict(idms.params), "better": better},
        "models": rows,
    }
    if not args.no_transfer:
        result["transfer"] = timed("transfer", lambda: transfer(
            {n: models[n] for n in (better, *learned)} | members, better, args, schema))
    result |= {"train_s": timings, "train_cpu_s": cpu, "member_train_cpu_s": member_cpu,
               "wall_s": time.perf_counter() - started,
               "load_avg": os.getloadavg(), "cpus": os.cpu_count()}
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        print()
    else:
        print(_table(result))
    return 0


def transfer(models: dict[str, Policy], better: str, args: argparse.Namespace,
             schema: FeatureSchema) -> dict[str, Any]:
    """The I-80 models on SUMO usa car following, against the I-80 IDM and the true IDM."""
    usa = sumo_usa(args.usa_minutes, args.cache)
    egos = lane_keeping_cars(usa, args.usa_egos, args.seed)
    log = logged_leader_gaps(usa, schema.decision_rate_hz)
    rows = {name: closed_loop([(LongitudinalOnly(p), egos)], usa, log, schema.decision_rate_hz)
            for name, p in models.items()}
    rows[ORACLE] = closed_loop(oracle_drivers(usa, egos, schema), usa, log,
                               schema.decision_rate_hz)
    _ratios(rows, better)
    for r in rows.values():
        r["oracle_spacing_ratio"] = r["spacing_rmse_m"] / rows[ORACLE]["spacing_rmse_m"]
        r["oracle_speed_ratio"] = r["speed_rmse_mps"] / rows[ORACLE]["speed_rmse_mps"]
    return {"data": f"SUMO usa, {args.usa_minutes:g} min, seed 0", "egos": len(egos),
            "reference": better, "models": rows}


def _one(values: list[Any]) -> Any:
    """A single model's value itself, an ensemble's list of its members' values."""
    return values[0] if len(values) == 1 else values


def _ratios(rows: dict[str, dict[str, Any]], better: str) -> None:
    for r in rows.values():
        r["spacing_ratio"] = r["spacing_rmse_m"] / rows[better]["spacing_rmse_m"]
        r["speed_ratio"] = r["speed_rmse_mps"] / rows[better]["speed_rmse_mps"]


def best_epoch(meta: dict[str, Any]) -> int | None:
    """The epoch whose parameters training kept (the lowest criterion: the closed-loop score
    under closed-loop selection, else the validation loss; the last one without validation
    egos); None where nothing was trained by epochs (the computed cumulant modes)."""
    h = meta.get("history") or []
    if not h or "epoch" not in h[0]:
        return None
    key = CRITERION if CRITERION in h[0] else "val_loss"
    return int(min(h, key=lambda r: r[key])["epoch"])


def chosen_validation(meta: dict[str, Any]) -> dict[str, float] | None:
    """The closed-loop validation figures of the kept epoch (score, spacing RMSE, at-fault
    egos), by which settings are chosen; None without closed-loop selection."""
    h = meta.get("history") or []
    if not h or CRITERION not in h[0]:
        return None
    best = min(h, key=lambda r: r[CRITERION])
    return {"score": best[CRITERION], "spacing_rmse_m": best.get("val_spacing_rmse_m", np.nan),
            "at_fault": best.get("val_at_fault", np.nan)}


def _table(r: dict[str, Any]) -> str:
    lines = [f"I-80 lane 1, schema {r['schema']}, selection {r['selection']}, time-block split "
             f"{r['split']}, samples {r['samples']}, better IDM: {r['idm']['better']}, chosen "
             f"epochs {r['chosen_epoch']}", f"validation (chosen epoch) {r['validation']}",
             *_rows(r["models"])]
    lines.append(f"\nsensitivity of the mean predicted ax (m/s²) on {r['samples']['test']} test samples")
    lines.append(f"{'model':<30}{'ax_prev last':>13}{'ax_prev all':>12}{'vx all':>8}"
                 f"{'gap / 2':>9}")
    for name, m in r["models"].items():
        s = m.get("sensitivity")
        if s:
            lines.append(f"{name:<30}{s['ax_prev_last']:>+13.3f}{s['ax_prev_all']:>+12.3f}"
                         f"{s['vx_all']:>+8.3f}{s['gap_half']:>+9.3f}")
    if "transfer" in r:
        t = r["transfer"]
        lines.append(f"\ntrained on I-80, driven on {t['data']} car following ({t['egos']} "
                     f"lane-keeping cars, longitudinal only); x IDM = x {t['reference']} "
                     "calibrated on I-80; x oracle = x the true IDM per driver type")
        lines += _rows(t["models"], oracle=True)
        lines += _band_rows(t["models"])
    lines.append(f"\nwall {r['wall_s']:.0f} s (training {r['train_s']}), load {r['load_avg']}")
    return "\n".join(lines)


def _band_rows(models: dict[str, dict[str, Any]]) -> list[str]:
    """The speed error per band of the logged speed: mean / RMSE (m/s) per model."""
    first = next(iter(models.values()))["speed_error_by_band"]
    names = [f"{b['low_mps']:g}-{b['high_mps']:g}" if b["high_mps"] is not None
             else f">{b['low_mps']:g}" for b in first]
    lines = ["\nspeed error (simulated - logged) per band of the logged speed (m/s): "
             "mean / RMSE; steps " + ", ".join(f"{n} {b['steps']}" for n, b in zip(names, first)),
             f"{'model':<30}" + "".join(f"{n:>14}" for n in names)]
    for name, m in models.items():
        lines.append(f"{name:<30}" + "".join(f"{b['mean_mps']:>+7.2f} /{b['rmse_mps']:>5.2f}"
                                             for b in m["speed_error_by_band"]))
    return lines


def _rows(models: dict[str, dict[str, Any]], oracle: bool = False) -> list[str]:
    lines = [f"{'model':<30}{'spacing m':>10}{'speed m/s':>10}{'x IDM':>12}"
             + (f"{'x oracle':>12}" if oracle else "")
             + f"{'min v':>7}{'at-fault':>9}{'clipped':>8}{'ADE m':>7}"]
    for name, m in models.items():
        lines.append(f"{name:<30}{m['spacing_rmse_m']:>10.2f}{m['speed_rmse_mps']:>10.2f}"
                     f"{m['spacing_ratio']:>6.2f}/{m['speed_ratio']:<5.2f}"
                     + (f"{m['oracle_spacing_ratio']:>6.2f}/{m['oracle_speed_ratio']:<5.2f}"
                        if oracle else "")
                     + f"{m['min_speed_mps']:>7.2f}{m['at_fault_collisions']:>9d}"
                     f"{m['clipped_share']:>8.3f}{m['ade_m']:>7.2f}")
    return lines


if __name__ == "__main__":
    raise SystemExit(main())
