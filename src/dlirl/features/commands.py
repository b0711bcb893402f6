"""``dlirl features DATASET -o OUT``: samples shards per split, a manifest and a summary."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from dlirl.cliutil import (
    POSITIVE,
    POSITIVE_INT,
    SEED,
    SHARE,
    add_json_flag,
    add_output_flags,
    emit,
    output,
)
from dlirl.data.dataset import Dataset
from dlirl.errors import ConfigError
from dlirl.features.extract import MIN_STEPS, extract
from dlirl.features.schema import LANE_STATE, SCHEMA_NAMES, FeatureSchema
from dlirl.features.splits import METHODS, SPLITS, make_split
from dlirl.io import atomic_dir, write_json

MANIFEST = "manifest.json"
SUMMARY = "summary.json"


def schema_from_flags(name: str = "paper", *, lane_state: bool = True,
                      rate_hz: float = 5.0) -> FeatureSchema:
    """The schema of ``--schema NAME`` (and ``--no-lane-state``, which only the paper schema
    takes) at ``rate_hz``."""
    if not lane_state and name != "paper":
        raise ConfigError(f"--no-lane-state applies to --schema paper only, not {name!r}")
    schema = FeatureSchema.named(name, decision_rate_hz=rate_hz)
    return schema if lane_state else schema.without(*LANE_STATE)


def write_features(dataset_path: str | Path, out: str | Path, *, lane_state: bool = True,
                   schema_name: str = "paper",
                   rate_hz: float = 5.0, method: str = "vehicle", seed: int = 0,
                   test: float = 0.2, val: float = 0.1, min_steps: int = MIN_STEPS,
                   progress: bool = True) -> dict[str, Any]:
    """Extract samples of a canonical dataset, split them by vehicle or recording and write
    ``out/{train,val,test}.npz``, ``manifest.json`` and ``summary.json`` atomically."""
    if method not in METHODS:
        raise ConfigError(f"unknown split method {method!r} (choose from {', '.join(METHODS)})")
    ds = Dataset.open(dataset_path)
    schema = schema_from_flags(schema_name, lane_state=lane_state, rate_hz=rate_hz)
    samples, report = extract(ds, schema, min_steps=min_steps, progress=progress)
    split = make_split(samples, method, test=test, val=val, seed=seed)  # vehicles with samples
    counts = {s: int(split.mask(samples, s).sum()) for s in SPLITS}
    summary = {
        "dataset": str(dataset_path), "culture": ds.meta.culture,
        "source_format": ds.meta.source_format,
        "schema": {"name": schema.name, **schema.to_json()},
        **report.to_json(),
        "split": {"method": method, "seed": seed, "test": test, "val": val},
        "samples_per_split": counts,
        "vehicles_per_split": {s: len(split.keys(s)) for s in SPLITS},
    }
    with atomic_dir(out) as tmp:
        shards = {}
        for s in SPLITS:
            if counts[s]:
                split.samples(samples, s).save(tmp / f"{s}.npz")
                shards[s] = [f"{s}.npz"]
            else:
                shards[s] = []
        write_json(tmp / MANIFEST, {"split": split.to_json(), "shards": shards,
                                    "schema": schema.to_json(), "culture": ds.meta.culture,
                                    "dataset": str(dataset_path)})
        write_json(tmp / SUMMARY, summary)
    return summary


def _human(r: dict[str, Any]) -> str:
    sp = r["samples_per_split"]
    return (f"{r['samples']:,} samples from {r['tracks'] - r['tracks_skipped']:,} of "
            f"{r['tracks']:,} tracks ({r['tracks_skipped']:,} skipped: fewer than "
            f"{r['min_steps']} decision steps)\n"
            f"split by {r['split']['method']} (seed {r['split']['seed']}): train {sp['train']:,}, "
            f"val {sp['val']:,}, test {sp['test']:,} samples\n"
            f"state: {r['schema'].get('name') or 'custom'} schema, "
            f"{len(r['schema']['columns'])} values at {r['schema']['decision_rate_hz']:g} Hz")


def _run(args: argparse.Namespace) -> int:
    output(args, "features", args.dataset)
    result = write_features(args.dataset, args.output, lane_state=not args.no_lane_state,
                            schema_name=args.schema,
                            rate_hz=args.rate, method=args.split, seed=args.seed,
                            test=args.test, val=args.val, min_steps=args.min_steps,
                            progress=not args.json)
    result["output"] = str(args.output)
    emit(result, args, _human)
    return 0


def add_schema_flag(p: argparse.ArgumentParser) -> None:
    """``--schema NAME``, the named state schema (docs/models.md, "State schemas")."""
    p.add_argument("--schema", choices=SCHEMA_NAMES, default="paper",
                   help="state schema: the paper's 12 values plus lane state ('paper', default), "
                   "that plus gaps, relative speeds, leader speed, acceleration and headway "
                   "with valid flags ('driving'), or the longitudinal leader-following state "
                   "('car-following')")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``dlirl features``."""
    p = sub.add_parser("features", help="samples (s, a, s', a') of a canonical dataset, split "
                       "by vehicle or recording",
                       description="Resample to the decision rate, compute the paper's state "
                       "(plus lane state unless --no-lane-state) and write samples shards per "
                       "split with a manifest and a summary.")
    p.add_argument("dataset", help="canonical dataset folder")
    add_output_flags(p, "output folder")
    add_schema_flag(p)
    p.add_argument("--no-lane-state", action="store_true",
                   help="the paper-exact 12-value state (no lane offset / edge distances)")
    p.add_argument("--rate", type=POSITIVE, default=5.0, help="decision rate in Hz (default 5)")
    p.add_argument("--split", choices=METHODS, default="vehicle", help="split by (default vehicle)")
    p.add_argument("--seed", type=SEED, default=0, help="split seed (default 0)")
    p.add_argument("--test", type=SHARE, default=0.2, help="test share (default 0.2)")
    p.add_argument("--val", type=SHARE, default=0.1, help="validation share (default 0.1)")
    p.add_argument("--min-steps", type=POSITIVE_INT, default=MIN_STEPS,
                   help=f"skip tracks with fewer decision steps (default {MIN_STEPS})")
    add_json_flag(p)
    p.set_defaults(func=_run)
