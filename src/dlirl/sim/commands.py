"""``dlirl simulate``: closed-loop rollouts of a model (or a reference policy) in logged traffic."""

from __future__ import annotations

import argparse
from typing import Any

from dlirl.cliutil import (
    NON_NEGATIVE,
    POSITIVE_INT,
    SEED,
    add_json_flag,
    add_output_flags,
    emit,
    fmt,
    output,
)
from dlirl.errors import ConfigError
from dlirl.experiments.config import default


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``simulate`` and ``probe`` to ``sub``."""
    p = sub.add_parser(
        "simulate", help="drive egos with a model in logged traffic (closed loop)",
        description="Each ego replaces one logged vehicle from its first W decision frames to "
        "the end of its log; the others replay their logs (or, with --agents idm, those behind "
        "an ego follow it with IDM). Writes the rollouts as a canonical dataset folder with "
        "per_ego.parquet, collisions.parquet, totals.json and timing.json beside tracks.parquet.")
    p.add_argument("model", help="a model folder, or 'constant-velocity' / 'replay' (references)")
    p.add_argument("dataset", help="a canonical dataset folder")
    add_output_flags(p, "output folder", long="--out", metavar="ROLLOUTS")
    # defaults of flags that set what an experiment config key sets come from its models
    # (dlirl.experiments.config; docs/simulator.md, "Use")
    split_seed = default("split_seed")
    p.add_argument("--split", choices=("all", "train", "val", "test"), default="all",
                   help="drive only the vehicles of this split (by vehicle, seeded; default all)")
    p.add_argument("--split-seed", type=SEED, default=split_seed,
                   help="seed of the split, drawn as the training commands draw it: by vehicle "
                   f"(test 0.2, val 0.1) over the vehicles that have samples (default {split_seed})")
    p.add_argument("--split-manifest", default=None, metavar="JSON",
                   help="take the split from this manifest (e.g. a features folder's) instead")
    # default all, unlike [sim] egos (100): one run here drives the split it is given, an
    # experiment caps each of its many runs for wall time
    p.add_argument("--egos", type=POSITIVE_INT, default=None, help="how many egos (seeded choice; default all)")
    agents = default("sim.agents")[0]  # one setting here, a list in [sim]
    p.add_argument("--agents", choices=("log", "idm"), default=agents,
                   help=f"other vehicles replay their logs, or followers use IDM (default {agents})")
    # a flag, off as [sim] stochastic is by default (the test of the config defaults checks it)
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the expected one")
    p.add_argument("--rollouts", type=POSITIVE_INT, default=1, help="rollouts per ego (default 1)")
    p.add_argument("--seed", type=SEED, default=0, help="seed of the ego choice and sampling")
    p.add_argument("--world-range", type=NON_NEGATIVE, default=None,
                   help="metres ahead/behind an ego within which logged vehicles are simulated "
                   "(0 = all of the recording; default: the features' sensing range, 150)")
    device = default("train.device")
    p.add_argument("--device", choices=("cpu", "cuda", "auto"), default=device,
                   help=f"where the model's inference runs: cpu, cuda, or auto (default {device})")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_json_flag(p)
    p.set_defaults(func=run)

    q = sub.add_parser(
        "probe", help="read a driver's preferences off its driving in scripted scenarios",
        description="Drives the model in the simulator through scripted scenarios: alone on the "
        "road from a few start speeds (the free-road speed it settles at), behind leaders at "
        "constant speeds (its equilibrium time headway), and behind a slow leader beside "
        "platoons with fixed gaps (the smallest lane-change gap it accepts). See "
        "docs/simulator.md, 'Behavioural probes'.")
    q.add_argument("model", help="a model folder, or 'constant-velocity' (a reference)")
    add_json_flag(q)
    q.set_defaults(func=run_probe)


def _human(r: dict[str, Any]) -> str:
    t, w = r["totals"], r["timing"]
    return (f"simulated {t['egos']} egos x {t['rollouts']} rollout(s): {t['ego_steps']} ego-steps, "
            f"{t['ego_km']:.2f} km in {w['wall_s']:.1f} s ({fmt(w['ego_steps_per_s'], '.0f')} "
            f"steps/s)\ncollision rate {t['collision_rate']:.3f}, off-road rate "
            f"{t['offroad_rate']:.3f}, lane-change share {t['lane_change_share']:.3f}, ADE "
            f"{fmt(t['ade_mean'], '.2f')} m, FDE {fmt(t['fde_mean'], '.2f')} m, clipped-action "
            f"share {fmt(t.get('clipped_share'), '.3f')}\nwrote {r['out']}")


def run(args: argparse.Namespace) -> int:
    from dlirl.data.dataset import Dataset
    from dlirl.sim import DEFAULT_WORLD_RANGE, REFERENCE_NAMES, reference_policy, simulate
    from dlirl.sim.rollout import choose_egos, read_log
    from dlirl.torchdevice import policy_to, resolve_device

    device = resolve_device(args.device)  # a missing GPU fails before anything is read
    model_path = None if args.model in REFERENCE_NAMES else args.model
    output(args, "rollouts", model_path, args.dataset, args.split_manifest, attr="out")
    if args.model in REFERENCE_NAMES:
        policy: Any = reference_policy(args.model)
    else:
        from dlirl.models.checkpoint import load_policy

        policy = load_policy(args.model)
    policy = policy_to(policy, device)
    # without a split drawn from the samples, read a run of recordings at a time at the
    # decision rate, for a number of egos only the recordings they are in: the same rollouts
    # as from the whole dataset in memory (dlirl.sim.rollout.read_log)
    egos: Any = args.egos
    dataset: Any = None
    vehicles = None
    if args.split != "all":
        from dlirl.features.splits import Split, make_split

        if args.split_manifest:
            split = Split.load(args.split_manifest)
        else:  # the training commands' split: by vehicle over the vehicles that have samples
            from dlirl.features.extract import extract_samples

            dataset = Dataset.open(args.dataset)
            split = make_split(extract_samples(dataset, policy.schema), method="vehicle",
                               seed=args.split_seed)
        vehicles = split.keys(args.split)
    if dataset is None:
        recordings = None
        if egos is not None:
            keys = choose_egos(args.dataset, policy.schema, egos, seed=args.seed,
                               vehicles=vehicles)
            if keys:  # none: simulate on every recording says why
                egos, recordings = keys, sorted({r for r, _ in keys})
        dataset = read_log(args.dataset, policy.schema, recordings=recordings)
    result = simulate(policy, dataset, egos=egos, agents=args.agents,
                      stochastic=args.stochastic, rollouts=args.rollouts, seed=args.seed,
                      vehicles=vehicles, progress=not args.no_progress,
                      world_range=(DEFAULT_WORLD_RANGE if args.world_range is None
                                   else args.world_range or None))
    if not result.totals["ego_steps"]:  # nothing to write or to summarise
        raise ConfigError(f"{args.dataset}: no ego took a step, nothing written (is a "
                          "recording's road_length in meta.json negative or too short?)")
    out = result.write(args.out)
    emit({"out": str(out), "totals": result.totals, "timing": result.timing}, args, _human)
    return 0


def run_probe(args: argparse.Namespace) -> int:
    from dlirl.sim import reference_policy
    from dlirl.sim.probes import format_report, probe

    if args.model == "constant-velocity":
        policy: Any = reference_policy(args.model)
    elif args.model == "replay":
        raise ConfigError("replay: a probe has no log to replay; give a model folder or "
                          "'constant-velocity'")
    else:
        from dlirl.models.checkpoint import load_policy

        policy = load_policy(args.model)
    report = probe(policy)
    emit({"model": args.model, **report.to_json()}, args,
         lambda r: format_report(report, str(r["model"])))
    return 0
