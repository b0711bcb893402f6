"""``dlirl train archetype | recalibrate | localized``."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any, get_args

from dlirl.cliutil import (
    FRACTION,
    POSITIVE,
    POSITIVE_INT,
    SEED,
    add_json_flag,
    add_output_flags,
    emit,
    number,
    output,
)
from dlirl.experiments.config import Cumulants, default
from dlirl.models.limits import MAX_MEMBERS
from dlirl.train.choices import FEATURE_MATCHING_BUDGET, RECALIBRATION_FITS

#: --ensemble: the members of a seed ensemble.
MEMBERS = number(int, f"a whole number of members in [1, {MAX_MEMBERS}]",
                 lambda v: 1 <= v <= MAX_MEMBERS)
#: Fewest training samples each trainer accepts (a batch of the paper's size for the networks).
MIN_SAMPLES = {"archetype": 128, "recalibration": 10, "localized": 32}


def _prior(text: str) -> float | str:
    from dlirl.errors import ConfigError
    from dlirl.train.prior import check_prior

    try:
        return check_prior(text if text == "auto" else float(text))
    except (ValueError, ConfigError):
        raise argparse.ArgumentTypeError(
            f"--prior must be 'auto' or a number >= 0, got {text!r}") from None


def _history(meta: dict[str, Any]) -> dict[str, Any]:
    """What a trained model's history says in a summary: the epochs run and the last entry."""
    hist = meta.get("history") or [{}]
    return {"epochs_run": sum(1 for h in hist if "epoch" in h) or None, "last": hist[-1]}


def _summary(model: Any, path: Path, started: float, **extra: Any) -> dict[str, Any]:
    return {"model": str(path), "kind": model.kind, "culture": model.meta.get("culture"),
            "fraction": model.meta.get("fraction"), "samples": model.meta["n_samples"],
            "vehicles": model.meta.get("n_vehicles"),
            "trainable_parameters": model.meta.get("trainable_parameters"),
            **_history(model.meta), "seconds": round(time.perf_counter() - started, 2), **extra}


def _human(r: dict[str, Any]) -> str:
    kind = (f"ensemble of {r['k']} {r['member_kind']}" if "members" in r else r["kind"])
    lines = [f"{kind} model written to {r['model']} ({r['samples']['train']:,} training samples"
             f"{', culture ' + str(r['culture']) if r.get('culture') else ''}"
             f"{', fraction ' + format(r['fraction'], 'g') if r.get('fraction') is not None else ''})",
             f"trainable parameters: {r['trainable_parameters']:,}"]
    if "test_error" in r:
        e = r["test_error"]
        lines.append(f"one-step RMSE on the test split: ax {e['rmse_ax']:.3f}, ay {e['rmse_ay']:.3f} m/s²")
    for m in r.get("members", []):  # an ensemble's members
        epochs = f", {m['epochs_run']} epochs" if m.get("epochs_run") else ""
        lines.append(f"  {m['folder']}: seed {m['seed']}{epochs}"
                     f"{', reused from the partial folder' if m.get('reused') else ''}")
    lines.append(f"took {r['seconds']:.1f} s")
    return "\n".join(lines)


def _schema(args: argparse.Namespace) -> Any:
    from dlirl.features.commands import schema_from_flags

    return schema_from_flags(args.schema, lane_state=not args.no_lane_state)


def _dropout(text: str) -> float:
    try:
        p = float(text)
    except ValueError:
        p = -1.0
    if not 0.0 <= p < 1.0:
        raise argparse.ArgumentTypeError(f"--ax-prev-dropout must be a probability in [0, 1), "
                                         f"got {text!r}")
    return p


def _options(args: argparse.Namespace, val: Any, schema: Any, seed: int) -> dict[str, Any]:
    """``--selection`` and ``--recovery`` as trainer keywords (dlirl.experiments.schemes):
    closed-loop selection drives the validation vehicles of DATASET, longitudinally only
    where the state has no lateral motion (no ``vy``: the car-following schema). Their
    defaults are the ones that drive best (docs/models.md, "Recovery training"): perturbed
    histories where the state sees the front gap, closed-loop selection where DATASET is a
    canonical dataset (a features folder has no world to drive in: the validation loss)."""
    from dlirl.experiments.schemes import trainer_options
    from dlirl.train.choices import default_recovery
    from dlirl.train.data import MANIFEST

    features = (Path(args.dataset) / MANIFEST).is_file()
    selection = args.selection or ("loss" if features else "closed-loop")
    recovery = args.recovery or default_recovery(schema.columns)
    out = trainer_options({"selection": selection, "recovery": recovery},
                          None if features else args.dataset, val,
                          longitudinal_only="vy" not in schema.columns, seed=seed)
    # the recovery settings, passed only where given (unset: the trainer's defaults, bit for bit)
    if args.speed_std is not None:
        from dlirl.train.recovery import RecoveryOptions

        out["recovery_options"] = RecoveryOptions(speed_std=args.speed_std)
    if args.unroll_every is not None:
        out["unroll_every"] = args.unroll_every
    return out


def _run_archetype(args: argparse.Namespace) -> int:
    from dlirl.errors import ConfigError
    from dlirl.io import check_output
    from dlirl.models.dlirl import DlirlConfig
    from dlirl.torchdevice import resolve_device
    from dlirl.train.data import load_split_samples
    from dlirl.train.dlirl import one_step_error, train_archetype

    resolve_device(args.device)  # a missing GPU fails before any data is read
    output(args, "model", args.dataset)
    ckpt = args.checkpoint_dir or Path(f"{args.output}.ckpt")
    check_output(ckpt, "checkpoint", inputs=(args.dataset,), force=args.force,
                 flag="--checkpoint-dir")
    c, m = Path(ckpt).resolve(), Path(args.output).resolve()
    if c == m or m in c.parents or c in m.parents:
        raise ConfigError(f"--checkpoint-dir {ckpt}: must lie outside -o {args.output}, which "
                          "is replaced when training ends")
    started = time.perf_counter()
    data = load_split_samples(args.dataset, schema=_schema(args), split_seed=args.split_seed,
                              progress=not args.json)
    if len(data.train) < MIN_SAMPLES["archetype"]:
        raise ConfigError(f"{args.dataset}: {len(data.train)} training samples; archetype training "
                          f"needs at least {MIN_SAMPLES['archetype']}")
    def train_one(seed: int, resume: bool) -> Any:
        return train_archetype(data.train, data.val, cumulants=args.cumulants, epochs=args.epochs,
                               batch_size=args.batch_size, lr=args.lr, seed=seed,
                               checkpoint_dir=ckpt, resume=resume, patience=args.patience,
                               config=DlirlConfig(encoder=args.encoder), culture=data.culture,
                               progress=not args.json, ax_prev_dropout=args.ax_prev_dropout,
                               drop_prev_action=args.drop_prev_action, device=args.device,
                               **_options(args, data.val, data.train.schema, seed))

    if args.ensemble > 1:  # the members share one checkpoint folder: only its seed resumes
        from dlirl.train.ensemble import checkpoint_seed

        return _ensemble(args, lambda s: train_one(s, args.resume and checkpoint_seed(ckpt) == s),
                         data.train, data.test, started, checkpoint_dir=str(ckpt))
    model = train_one(args.seed, args.resume)
    model.save(args.output)
    emit(_summary(model, args.output, started, checkpoint_dir=str(ckpt),
                  test_error=one_step_error(model, data.test) if len(data.test) else None),
         args, _human)
    return 0


def _ensemble(args: argparse.Namespace, train_one: Any, train: Any, test: Any, started: float,
              **extra: Any) -> int:
    """``--ensemble K`` > 1: K members ``train_one(seed)`` of seeds S..S+K-1 (S = --seed),
    each finished one kept in MODEL.partial until the ensemble is written (a rerun with the
    same arguments trains only the missing members; --force starts a partial folder of other
    arguments over), then the ensemble folder and its summary."""
    import json

    from dlirl.io import check_output
    from dlirl.train.dlirl import one_step_error
    from dlirl.train.ensemble import finish_partial, partial_folder, train_ensemble
    from dlirl.train.wiring import data_sha256

    # the partial folder is not the one the user named: --force never replaces a foreign one
    partial = check_output(partial_folder(args.output), "ensemble-partial",
                           inputs=(args.dataset,), flag="-o")
    skip = ("func", "json", "force", "output", "resume", "checkpoint_dir", "ensemble", "seed")
    identity = json.loads(json.dumps({"data": data_sha256(train), **{
        k: v for k, v in sorted(vars(args).items()) if k not in skip}}, default=str))
    log: list[dict[str, Any]] = []
    ens = train_ensemble(train_one, args.ensemble, args.seed, partial=partial,
                         identity=identity, restart=args.force, progress=not args.json, log=log)
    ens.save(args.output)
    finish_partial(partial)
    emit(_ensemble_summary(ens, args.output, started, log, **extra,
                           test_error=one_step_error(ens, test) if len(test) else None),
         args, _human)
    return 0


def _ensemble_summary(ens: Any, path: Path, started: float, log: list[dict[str, Any]] | None,
                      **extra: Any) -> dict[str, Any]:
    """The summary of an ensemble model: ``_summary``'s keys for the whole (trainable
    parameters summed over the members) and per member its folder, seed and epochs (and, from
    ``log``, whether it was reused and its seconds)."""
    from dlirl.models.ensemble import member_folder

    first = ens.members[0].meta
    members = []
    for k, m in enumerate(ens.members):
        members.append({"folder": member_folder(k), "seed": ens.seeds[k], **_history(m.meta),
                        **(log[k] if log else {})})
    return {"model": str(path), "kind": ens.kind, "member_kind": ens.member_kind,
            "k": len(ens), "seeds": list(ens.seeds), "culture": first.get("culture"),
            "fraction": first.get("fraction"), "samples": first["n_samples"],
            "vehicles": first.get("n_vehicles"),
            "trainable_parameters": sum(m.meta.get("trainable_parameters") or 0
                                        for m in ens.members),
            "members": members, "seconds": round(time.perf_counter() - started, 2), **extra}


def _run_recalibrate(args: argparse.Namespace) -> int:
    import numpy as np

    from dlirl.torchdevice import resolve_device
    from dlirl.train.data import load_split_samples
    from dlirl.train.dlirl import one_step_error, recalibrate

    resolve_device(args.device)  # a missing GPU fails before any data is read
    output(args, "model", args.archetype, args.dataset)
    _check_fit(args)
    started = time.perf_counter()
    archetype = _load_archetype(args.archetype)
    data = load_split_samples(args.dataset, schema=archetype.schema, split_seed=args.split_seed,
                              progress=not args.json)
    train, _, _ = data.fraction(args.fraction, args.seed, what="recalibration",
                                    min_samples=MIN_SAMPLES["recalibration"])

    def recalibrate_one(archetype: Any) -> Any:
        model = recalibrate(archetype, train, seed=args.seed, mode=args.mode, prior=args.prior,
                            culture=data.culture, fraction=args.fraction, progress=not args.json,
                            device=args.device)
        if args.fit == "feature-matching":  # the likelihood fit is its start
            from dlirl.train.feature_matching import recalibrate_closed_loop

            vehicles = np.unique(train.vehicle_keys()).tolist()
            model = recalibrate_closed_loop(archetype, args.dataset, vehicles,
                                            samples=train, start=model, seed=args.seed,
                                            budget=args.budget, progress=not args.json)
        return model

    if archetype.kind == "ensemble":  # every member on the same target samples
        from dlirl.train.ensemble import recalibrate_ensemble

        model = recalibrate_ensemble(archetype, train, recalibrate_member=recalibrate_one)
        model.save(args.output)
        emit(_ensemble_summary(model, args.output, started, None, mode=args.mode, fit=args.fit,
                               test_error=(one_step_error(model, data.test) if len(data.test)
                                           else None),
                               changed_parameters=_changed_members(archetype, model),
                               probes=_probes(archetype, model)),
             args, _human_recalibrate)
        return 0
    model = recalibrate_one(archetype)
    model.save(args.output)
    emit(_summary(model, args.output, started, mode=args.mode, fit=args.fit,
                  feature_matching=model.meta.get("feature_matching"),
                  test_error=one_step_error(model, data.test) if len(data.test) else None,
                  changed_parameters=changed_parameters(archetype, model),
                  w_posterior=model.meta.get("w_posterior"), probes=_probes(archetype, model)),
         args, _human_recalibrate)
    return 0


def _load_archetype(path: Path) -> Any:
    """The DLIRL model, or the ensemble of DLIRL models, in ``path`` (ModelFileError naming it
    otherwise)."""
    from dlirl.errors import ModelFileError
    from dlirl.models.checkpoint import load_model

    model = load_model(path)
    if model.kind == "dlirl" or (model.kind == "ensemble" and model.member_kind == "dlirl"):
        return model
    what = (f"an ensemble of {model.member_kind!r} models" if model.kind == "ensemble"
            else f"a {model.kind!r} model")
    raise ModelFileError(f"{path}: {what}, expected a 'dlirl' model or an ensemble of them")


def _check_fit(args: argparse.Namespace) -> None:
    """``--fit feature-matching`` drives the target's vehicles: it needs w alone and a
    canonical DATASET (a features folder has no world to drive in)."""
    from dlirl.errors import ConfigError
    from dlirl.train.data import MANIFEST

    if args.fit != "feature-matching":
        return
    if args.mode != "w":
        raise ConfigError(f"--fit feature-matching fits w alone: use --mode w, not {args.mode}")
    if (Path(args.dataset) / MANIFEST).is_file():
        raise ConfigError(f"{args.dataset}: --fit feature-matching drives the target's vehicles "
                          "and needs the canonical dataset, not a features folder")


def changed_parameters(before: Any, after: Any) -> dict[str, Any]:
    """How many numbers of ``after``'s tensors differ from ``before``'s (bit for bit), per
    tensor, out of how many: a w-only recalibration changes lon.w and lat.w alone."""
    a, b = before.state_dict(), after.state_dict()
    per = {k: int(v.numel() if k not in a or a[k].shape != v.shape else (a[k] != v).sum())
           for k, v in b.items()}
    per = {k: n for k, n in sorted(per.items()) if n}
    return {"count": sum(per.values()), "of": int(sum(v.numel() for v in b.values())),
            "tensors": per}


def _changed_members(before: Any, after: Any) -> dict[str, Any]:
    """changed_parameters of two ensembles, member by member, summed (each member's tensors
    named ``members/<k>/<tensor>``)."""
    from dlirl.models.ensemble import member_folder

    parts = [changed_parameters(b, a) for b, a in zip(before.members, after.members, strict=True)]
    return {"count": sum(p["count"] for p in parts), "of": sum(p["of"] for p in parts),
            "tensors": {f"{member_folder(k)}/{name}": n for k, p in enumerate(parts)
                        for name, n in p["tensors"].items()}}


def _probes(archetype: Any, model: Any) -> dict[str, Any]:
    """The behavioural probes (docs/simulator.md) of both drivers and, in words, the change."""
    from dlirl.sim.probes import describe_change, probe

    before, after = probe(archetype.policy()), probe(model.policy())
    return {"archetype": before.to_json(), "recalibrated": after.to_json(),
            "change": describe_change(before, after)}


def _human_recalibrate(r: dict[str, Any]) -> str:
    from dlirl.sim.probes import ProbeReport, format_report

    c, p = r["changed_parameters"], r["probes"]
    before, after = ProbeReport(**p["archetype"]), ProbeReport(**p["recalibrated"])
    summary, took = _human(r).rsplit("\n", 1)
    return "\n".join([summary, f"changed parameters: {c['count']:,} of {c['of']:,} "
                               f"({', '.join(c['tensors']) or 'none'})",
                      *_w_table(r.get("w_posterior")),
                      format_report(before, "archetype"), format_report(after, "recalibrated"),
                      f"the recalibrated driver {p['change']}", took])


def _w_table(rows: list[dict[str, Any]] | None) -> list[str]:
    """The culture vector per axis and term: archetype w, recalibrated w, ± its 95 % Laplace
    half-width (docs/models.md; "n/a" where the curvature is not positive definite)."""
    if not rows:
        return []
    out = ["culture vector w (95 % Laplace interval at the fitted w):",
           f"  {'axis':4s} {'term':14s} {'archetype':>10s} {'recalibrated':>12s} {'± 95 %':>9s}"]
    for x in rows:
        half = "n/a" if x["sd"] is None else f"{x['high'] - x['w']:.4f}"
        out.append(f"  {x['axis']:4s} {x['term']:14s} {x['archetype']:10.4f} {x['w']:12.4f} "
                   f"{'± ' + half:>9s}")
    return out


def _run_localized(args: argparse.Namespace) -> int:
    from dlirl.torchdevice import resolve_device
    from dlirl.train.data import load_split_samples
    from dlirl.train.dlirl import one_step_error
    from dlirl.train.localized import train_localized

    resolve_device(args.device)  # a missing GPU fails before any data is read
    output(args, "model", args.dataset)
    started = time.perf_counter()
    data = load_split_samples(args.dataset, schema=_schema(args), split_seed=args.split_seed,
                              progress=not args.json)
    train, val, _ = data.fraction(args.fraction, args.seed, what="localized training",
                                  min_samples=MIN_SAMPLES["localized"])
    def train_one(seed: int) -> Any:  # an ensemble's members share the fraction's vehicles
        return train_localized(train, val, epochs=args.epochs, batch_size=args.batch_size,
                               lr=args.lr, seed=seed, patience=args.patience,
                               culture=data.culture, fraction=args.fraction,
                               progress=not args.json, ax_prev_dropout=args.ax_prev_dropout,
                               drop_prev_action=args.drop_prev_action, device=args.device,
                               prior=args.prior, **_options(args, val, train.schema, seed))

    if args.ensemble > 1:
        return _ensemble(args, train_one, train, data.test, started)
    model = train_one(args.seed)
    model.save(args.output)
    emit(_summary(model, args.output, started,
                  test_error=one_step_error(model, data.test) if len(data.test) else None),
         args, _human)
    return 0


# The defaults of the flags that set what a key of the experiment config sets come from its
# models (dlirl.experiments.config), so that the two cannot disagree; where a flag's default
# differs on purpose, a comment at the flag says why (docs/models.md, "Command line").
def _device_flag(p: argparse.ArgumentParser) -> None:
    device = default("train.device")
    p.add_argument("--device", choices=("cpu", "cuda", "auto"), default=device,
                   help=f"where torch trains: cpu, cuda, or auto (cuda where torch sees a GPU; "
                   f"default {device})")


def _common(p: argparse.ArgumentParser, seed_key: str | None = None) -> None:
    """The flags of every train command; ``seed_key``: the config key ``--seed`` sets."""
    add_output_flags(p, "model folder to write (model.safetensors + model.json)", type=Path,
                     metavar="MODEL")
    seed = 0 if seed_key is None else default(f"train.{seed_key}")
    p.add_argument("--seed", type=SEED, default=seed, help="seed of initialisation, data order "
                   f"and fraction draw (default {seed})")
    split_seed = default("split_seed")
    p.add_argument("--split-seed", type=SEED, default=split_seed,
                   help=f"seed of the by-vehicle split of a canonical dataset (default {split_seed})")
    add_json_flag(p)


def _epochs(p: argparse.ArgumentParser, epochs_key: str) -> None:
    """``--epochs`` (the config key ``epochs_key``), ``--batch-size``, ``--lr``, ``--patience``."""
    epochs = default(f"train.{epochs_key}")
    p.add_argument("--epochs", type=POSITIVE_INT, default=epochs,
                   help=f"most epochs (default {epochs}, as [train] {epochs_key})")
    batch = default("train.batch_size")
    p.add_argument("--batch-size", type=POSITIVE_INT, default=batch,
                   help=f"batch size (default {batch}, the paper)")
    p.add_argument("--lr", type=POSITIVE, default=1e-3, help="Adam learning rate (default 1e-3)")
    p.add_argument("--patience", type=POSITIVE_INT, default=5,
                   help="early stopping: epochs without a better validation loss (default 5)")


def _trainer_flags(p: argparse.ArgumentParser, func: Any, epochs_key: str,
                   seed_key: str | None = None) -> None:
    """The flags of the two commands that train networks from scratch."""
    from dlirl.features.commands import add_schema_flag
    from dlirl.train.choices import RECOVERY_METHODS, SELECTIONS

    add_schema_flag(p)  # default paper, unlike [train] schema: the paper's state, as `features`
    p.add_argument("--no-lane-state", action="store_true",
                   help="the paper-exact 12-value state (no lane position)")
    p.add_argument("--ax-prev-dropout", type=_dropout, default=0.0, metavar="P",
                   help="past-motion dropout: blank ax_prev/ay_prev (to their mean) in every "
                   "frame of this share of the training samples, drawn each epoch (default 0)")
    p.add_argument("--drop-prev-action", action="store_true",
                   help="leave ax_prev/ay_prev out of the model's state altogether")
    _device_flag(p)
    # --selection and --recovery default to None, unlike [train] selection and recovery: their
    # default follows DATASET (a features folder has no world to drive in) and the state
    # (default_recovery, the config's rule too); see _options
    p.add_argument("--selection", choices=SELECTIONS, default=None,
                   help="choose the epoch (and stop early) by the validation loss, or by driving "
                   "the validation vehicles in closed loop: ADE, or spacing RMSE without lateral "
                   "state, + 20 m per at-fault collision (needs a canonical DATASET; default "
                   "closed-loop there, loss on a features folder)")
    p.add_argument("--recovery", choices=RECOVERY_METHODS, default=None,
                   help="recovery training (docs/models.md): perturbed histories, DAgger in the "
                   "log-replay simulator (needs a canonical dataset), the unrolled loss, or "
                   "perturb+unroll (both); all but none need the front gap in the state "
                   "(--schema driving or car-following; default perturb there, none with the "
                   "paper state)")
    p.add_argument("--speed-std", type=POSITIVE, default=None, metavar="M/S",
                   help="perturbed histories: std of the ego's speed offset (default 2 m/s; 4 in "
                   "the car-following recipe of BENCHMARKS.md)")
    p.add_argument("--unroll-every", type=POSITIVE_INT, default=None, metavar="K",
                   help="the unrolled loss on every K-th minibatch at K times its weight "
                   "(default 1: every minibatch)")
    p.add_argument("--ensemble", type=MEMBERS, default=1, metavar="K",
                   help="train K members with seeds S..S+K-1 (S = --seed), each choosing its "
                   "own epoch as one model does, written as one ensemble model that drives "
                   "with their mean action; finished members wait in MODEL.partial, which a "
                   "rerun with the same arguments resumes from (default 1: one model)")
    _common(p, seed_key)
    _epochs(p, epochs_key)
    p.set_defaults(func=func)


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``dlirl train`` and its three subcommands."""
    p = sub.add_parser("train", help="train the DLIRL archetype, recalibrate w, or train the "
                       "localized LSTM baseline")
    tsub = p.add_subparsers(dest="train_command", metavar="WHAT", parser_class=type(p))
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

    a = tsub.add_parser("archetype", help="learn the archetype Ψ on a source culture")
    a.add_argument("dataset", metavar="DATASET", help="canonical dataset folder or features folder")
    a.add_argument("--cumulants", choices=get_args(Cumulants), default="learned",
                   help="learned Φ head with w = 1 (the paper), the 12 readable state cumulants, "
                   "rollout: Ψ computed by a 3 s rollout of the ego dynamics, or idm: Ψ = the "
                   "action times the IDM's terms (w reads as IDM parameters); the last two fit "
                   "only w")
    a.add_argument("--encoder", choices=("paper", "small"), default=default("train.encoder"),
                   help="state encoder: the authors' RNN(32)-LSTM(64)-LSTM(64)-GRU(64) ('paper') "
                   "or one GRU(64) ('small': twice as fast); default "
                   f"{default('train.encoder')}")
    a.add_argument("--resume", action="store_true",
                   help="continue from the last checkpoint (same seed: ends where a run without "
                   "interruption does)")
    a.add_argument("--checkpoint-dir", type=Path, default=None,
                   help="where the per-epoch checkpoint goes (default MODEL.ckpt)")
    _trainer_flags(a, _run_archetype, "archetype_epochs", "archetype_seed")

    r = tsub.add_parser("recalibrate", help="fit the culture vector w of an archetype on a "
                        "fraction of a target culture")
    r.add_argument("archetype", metavar="ARCHETYPE", help="archetype model folder")
    r.add_argument("dataset", metavar="DATASET", help="canonical dataset folder or features folder")
    r.add_argument("--fraction", type=FRACTION, required=True,
                   help="share of the target's training vehicles to use, in (0, 1]")
    r.add_argument("--mode", choices=("w", "w+head", "full"), default="w",
                   help="w only (24 numbers), w and the Ψ output heads, or a full fine-tune")
    r.add_argument("--prior", type=_prior, default=default("train.recalibration_prior"),
                   metavar="auto|STRENGTH",
                   help="mode w: weight of the prior keeping w near the archetype's, per target "
                   "vehicle; 'auto' picks one per axis by cross-validation over the target's "
                   "vehicles; 0 = the paper's plain fit (default "
                   f"{default('train.recalibration_prior')})")
    r.add_argument("--fit", choices=RECALIBRATION_FITS, default="likelihood",
                   help="mode w: the likelihood of the target's actions (the paper), or feature "
                   "matching in closed loop: w whose drives of the target's training vehicles "
                   "match their logged ones, started from the likelihood fit (needs a canonical "
                   "DATASET; docs/models.md, \"Recalibration that targets driving\"; default "
                   "likelihood)")
    r.add_argument("--budget", type=POSITIVE_INT, default=FEATURE_MATCHING_BUDGET,
                   help="--fit feature-matching: most simulations (default "
                   f"{FEATURE_MATCHING_BUDGET})")
    _device_flag(r)
    _common(r)
    r.set_defaults(func=_run_recalibrate)

    loc = tsub.add_parser("localized", help="train the paper's LSTM baseline on a fraction of a "
                          "culture")
    loc.add_argument("dataset", metavar="DATASET", help="canonical dataset folder or features folder")
    loc.add_argument("--fraction", type=FRACTION, required=True,
                     help="share of the training vehicles to use, in (0, 1]")
    loc.add_argument("--prior", choices=("none", "idm"), default="none",
                     help="idm: the LSTM learns the residual on an IDM calibrated on the training "
                     "data (needs the front gap: --schema driving or car-following; default none)")
    _trainer_flags(loc, _run_localized, "localized_epochs")
