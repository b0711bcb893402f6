"""``dlirl features DATASET -o OUT``: samples shards per split, a manifest and a summary."""

from __future__ import annotations

import argparse
import shutil
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from dlirl.cliutil import (
    POSITIVE,
    POSITIVE_INT,
    SEED,
    SHARE,
    add_json_flag,
    add_output_flags,
    emit,
    output,
    progress_bar,
)
from dlirl.data.dataset import PART_ROWS, Dataset
from dlirl.errors import ConfigError
from dlirl.features.extract import MIN_STEPS, ExtractReport, extract_parts, no_samples
from dlirl.features.resample import decision_rows
from dlirl.features.samples import Samples, write_shard
from dlirl.features.schema import LANE_STATE, SCHEMA_NAMES, FeatureSchema
from dlirl.features.splits import METHODS, SPLITS, make_split
from dlirl.io import atomic_dir, write_json

MANIFEST = "manifest.json"
SUMMARY = "summary.json"
_PARTS = ".parts"
#: Rows of a part copied at a time into a split's shard (about 10 MB of the paper schema).
SELECT_ROWS = 16_384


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
                   progress: bool = True, part_rows: int = PART_ROWS) -> dict[str, Any]:
    """Extract samples of a canonical dataset, split them by vehicle or recording and write
    the shard folders ``out/{train,val,test}`` (docs/features.md), ``manifest.json`` and
    ``summary.json`` atomically.

    A dataset of more than ``part_rows`` rows is read and extracted in runs of whole
    recordings of about that many rows (``Dataset.recording_groups``), each run's samples
    parked in a temporary shard, so that memory stays bounded by a run, not the dataset;
    the samples are the same either way."""
    if method not in METHODS:
        raise ConfigError(f"unknown split method {method!r} (choose from {', '.join(METHODS)})")
    schema = schema_from_flags(schema_name, lane_state=lane_state, rate_hz=rate_hz)
    meta = Dataset.open_meta(dataset_path)
    groups = Dataset.recording_groups(dataset_path, part_rows)
    id_width = max((len(r) for r in meta.recordings), default=1)
    with atomic_dir(out) as tmp:
        parts: list[Samples] = []
        report: ExtractReport | None = None
        for k, names in enumerate(progress_bar(groups, progress and len(groups) >= 2,
                                               desc="features", unit="part")):
            ds = (_open_importing_pandas if k == 0 else Dataset.open)(
                dataset_path, recordings=None if len(groups) == 1 else names,
                keep=partial(decision_rows, rate_hz=schema.decision_rate_hz))
            got, rep = extract_parts(ds, schema, min_steps=min_steps,
                                     progress=progress and len(groups) == 1)
            del ds
            report = rep if report is None else report + rep
            if not got:
                continue
            if len(groups) == 1:
                parts.extend(got)  # one per recording, in memory: written in turn, never joined
            else:  # parked on disk, read back memory-mapped
                write_shard(tmp / _PARTS / str(k), schema, sum(len(g) for g in got), got,
                            id_width=id_width)
                del got
                parts.append(Samples.load(tmp / _PARTS / str(k)))
        assert report is not None
        if not parts:
            raise no_samples(report, schema)
        runs = [p.vehicle_runs() for p in parts]  # a key per track, not per sample
        split = make_split(np.concatenate([k for k, _ in runs]), method, test=test, val=val,
                           seed=seed)
        masks = {s: [np.isin(k, np.asarray(split.keys(s), dtype=str))[r] for k, r in runs]
                 for s in SPLITS}
        counts = {s: int(sum(m.sum() for m in masks[s])) for s in SPLITS}
        shards: dict[str, list[str]] = {}
        for s in SPLITS:
            shards[s] = [s] if counts[s] else []
            if counts[s]:
                write_shard(tmp / s, schema, counts[s], _selected(parts, masks[s]),
                            id_width=id_width)
        del parts
        shutil.rmtree(tmp / _PARTS, ignore_errors=True)
        summary = {
            "dataset": str(dataset_path), "culture": meta.culture,
            "source_format": meta.source_format,
            "schema": {"name": schema.name, **schema.to_json()},
            **report.to_json(),
            "split": {"method": method, "seed": seed, "test": test, "val": val},
            "samples_per_split": counts,
            "vehicles_per_split": {s: len(split.keys(s)) for s in SPLITS},
        }
        write_json(tmp / MANIFEST, {"split": split.to_json(), "shards": shards,
                                    "schema": schema.to_json(), "culture": meta.culture,
                                    "dataset": str(dataset_path)})
        write_json(tmp / SUMMARY, summary)
    return summary


def _open_importing_pandas(path: str | Path, **kw: Any) -> Dataset:
    """``Dataset.open(path, **kw)`` on a second thread while this one imports pandas (a third
    of the command's start-up; nothing imports it before): the read, on Arrow's threads
    without the GIL, and the import overlap."""
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="dlirl-read") as pool:
        opened = pool.submit(Dataset.open, path, **kw)
        import pandas  # noqa: F401
        return opened.result()


def _selected(parts: list[Samples], masks: list[np.ndarray]) -> Iterator[Samples]:
    """The samples of ``masks`` in ``parts``, SELECT_ROWS rows of a part at a time: the
    copies are small and reuse the memory of the last (a split's whole selection at once
    was a fresh 100 MB per 1 M rows, paid in page faults)."""
    for part, mask in zip(parts, masks, strict=True):
        for lo in range(0, len(part), SELECT_ROWS):
            index = np.flatnonzero(mask[lo:lo + SELECT_ROWS]) + lo
            if index.size:
                yield part.select(index)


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
