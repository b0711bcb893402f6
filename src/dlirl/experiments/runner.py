"""The experiment runner: prepare the cultures, train the archetypes once, then run every
scheme x amount x seed for every target in closed loop, each run cached by a hash of its inputs.

Every path of the experiment folder comes from dlirl.experiments.workspace (``Workspace``). The
schemes and their labels come from dlirl.experiments.schemes; every scheme runs once per entry
of ``sim.agents``. A run gives a ``RunResult`` (its result.json); result.json holds no timing
(timing.json beside it does), so that two runs of the same spec give identical bytes.

A run whose result.json exists is not run again: an interrupted experiment resumes where it
stopped. Runs execute in a local process pool or on Ray, with identical results; a run whose
worker process dies is retried (``RUN_RETRIES``), a finished one never.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
from collections import Counter
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from dlirl import __version__
from dlirl.data.dataset import Dataset
from dlirl.errors import ConfigError, DataFormatError, DlirlError
from dlirl.experiments.config import CultureSpec, ExperimentConfig, default
from dlirl.experiments.metrics import build_metrics, culture_vector
from dlirl.experiments.schemes import AGENTS_SUFFIX, SCHEMES, FitInput, scheme, trainer_options
from dlirl.experiments.workspace import (
    SPLITS,
    Cache,
    FeaturesDir,
    RunDir,
    Workspace,
    is_dataset,
    is_model,
    tracks_file,
)
from dlirl.features.samples import Samples
from dlirl.features.schema import FeatureSchema
from dlirl.io import atomic_dir, atomic_file, read_json, write_json
from dlirl.procs import die_with_parent

CODE_VERSION = f"dlirl-{__version__}"


def content_hash(obj: Any) -> str:
    """Short sha256 of the canonical JSON of ``obj``: the cache key of a step."""
    blob = json.dumps(obj, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


# ---------------------------------------------------------------------------- cultures
def load_culture(spec: CultureSpec, *, progress: bool = False) -> Dataset:
    """The canonical dataset a culture spec names (synthesised, built-in, folder or raw)."""
    if spec.preset is not None:
        from dlirl.synth import synthesize

        return synthesize(spec.preset, spec.minutes, spec.seed, progress=progress)
    if spec.builtin is not None:
        from dlirl.data.builtin import load_builtin

        kw = {"series": spec.series} if spec.series else {}
        return load_builtin(spec.builtin, **kw)
    if spec.dataset is not None:
        return Dataset.open(spec.dataset)
    from dlirl.data.readers import read_raw

    assert spec.raw is not None and spec.format is not None
    return read_raw(spec.format, spec.raw)


def culture_key(spec: CultureSpec) -> str:
    """The cache key of a culture's canonical dataset: its spec and, for a synthetic culture,
    the preset's resolved content, so that an edited preset file (or a changed built-in one)
    is another culture, not the cached one."""
    doc: dict[str, Any] = {"spec": spec.to_json(), "v": CODE_VERSION}
    if spec.preset is not None:
        from dlirl.synth.preset import load_preset

        preset = dataclasses.asdict(load_preset(spec.preset))
        doc["preset"] = {k: v for k, v in preset.items() if k not in ("source", "raw")}
    return content_hash(doc)


def prepare_culture(spec: CultureSpec, cache: Path, *, progress: bool = False) -> Path:
    """The culture's canonical dataset under the cache folder ``cache`` (made once)."""
    path = Cache(cache).culture(culture_key(spec))
    if not is_dataset(path):
        load_culture(spec, progress=progress).write(path)
    return path


@dataclass
class CultureData:
    """A culture's samples per split, and its vehicles (key -> km driven)."""

    name: str
    dataset_path: Path
    train: Samples
    val: Samples
    test: Samples
    vehicle_km: dict[str, float]
    longitudinal_only: bool

    def train_keys(self) -> list[str]:
        return sorted(set(self.train.vehicle_keys().tolist()))

    def subset(self, keys: Iterable[str]) -> Samples:
        return self.train.select(np.isin(self.train.vehicle_keys(), list(keys)))

    def val_share(self, fraction: float, seed: int) -> Samples:
        """The same share of the validation vehicles (at least one): early stopping must not see
        more target data than the amount under test."""
        from dlirl.features.splits import select_fraction

        keys = sorted(set(self.val.vehicle_keys().tolist()))
        if not keys:
            return self.val
        chosen = select_fraction(keys, min(fraction, 1.0), seed)
        return self.val.select(np.isin(self.val.vehicle_keys(), chosen))


def prepare_features(dataset_path: Path, cache: Path, *, schema: FeatureSchema,
                     split_seed: int, test_share: float) -> Path:
    from dlirl.features.extract import extract_samples
    from dlirl.features.splits import make_split

    meta_hash = hashlib.sha256(tracks_file(dataset_path).read_bytes()).hexdigest()[:16]
    key = {"data": meta_hash, "schema": schema.to_json(), "split_seed": split_seed,
           "test": test_share, "v": CODE_VERSION}
    feats = Cache(cache).features(content_hash(key))
    path = feats.path
    if feats.vehicles.is_file():
        return path
    ds = Dataset.open(dataset_path)
    samples = extract_samples(ds, schema)
    split = make_split(samples, method="vehicle", test=test_share, val=0.1, seed=split_seed)
    veh = ds.vehicles()
    km = dict(zip(veh["recording_id"].astype(str) + "/" + veh["track_id"].astype(str),
                  (veh["distance"].to_numpy() / 1000.0).tolist(), strict=True))
    keys = samples.vehicle_keys()
    with atomic_dir(path) as tmp:
        staged = FeaturesDir(tmp)
        for name in SPLITS:
            samples.select(np.isin(keys, list(split.keys(name)))).save(staged.split(name))
        split.save(staged.manifest)
        write_json(staged.vehicles, km)
    return path


def load_culture_data(name: str, dataset_path: Path, features_path: Path,
                      longitudinal_only: bool) -> CultureData:
    feats = FeaturesDir(features_path)
    return CultureData(
        name=name, dataset_path=dataset_path,
        train=Samples.load(feats.split("train")),
        val=Samples.load(feats.split("val")),
        test=Samples.load(feats.split("test")),
        vehicle_km=json.loads(feats.vehicles.read_text()),
        longitudinal_only=longitudinal_only,
    )


# -------------------------------------------------------------------------------- runs
@dataclass(frozen=True)
class RunSpec:
    """One closed-loop evaluation: a scheme trained on an amount of a target, one seed, one
    agents setting."""

    target: str
    scheme: str  # a name of dlirl.experiments.schemes.SCHEMES
    cumulants: str | None  # learned | state for DLIRL schemes
    mode: str | None  # recalibration mode: w, w+head, full
    fraction: float | None  # share of the target's training vehicles
    vehicles: int | None  # or an absolute number of them
    seed: int
    agents: str = "log"  # the other vehicles: logged ("log") or reactive followers ("idm")

    @property
    def label(self) -> str:
        """Scheme label used in tables and figures (from the scheme registry)."""
        return scheme(self.scheme).label(self) + AGENTS_SUFFIX[self.agents]

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> RunSpec:
        return cls(**doc)


@dataclass(frozen=True, kw_only=True)
class RunResult:
    """What a run gives (``execute_run``), as OUT/runs/<key>/result.json holds it: its spec and
    label, the amount of target data it used (fraction, vehicles, km, samples), the registry's
    metrics, the per-ego statistics, the profile comparison with the logs, the simulator's
    totals, the one-step errors (None where the scheme has none) and, for the DLIRL schemes,
    the culture vector w per axis. No timing: two runs of one spec give identical bytes."""

    spec: RunSpec
    label: str
    key: str
    amount: dict[str, Any]  # the target data it used
    one_step: dict[str, Any] | None = None  # None where the scheme has no one-step error
    metrics: dict[str, Any]
    ego_stats: dict[str, Any]
    comparison: dict[str, Any]
    sim_totals: dict[str, Any]
    w: dict[str, list[float]] | None = None  # the DLIRL schemes' culture vector per axis

    def to_json(self) -> dict[str, Any]:
        """The result.json document (keys in the order written since the first release)."""
        doc: dict[str, Any] = {
            "run": self.spec.to_json(), "label": self.label, "key": self.key,
            "amount": self.amount, "metrics": self.metrics, "ego_stats": self.ego_stats,
            "comparison": self.comparison, "sim_totals": self.sim_totals}
        if self.w is not None:
            doc["w"] = self.w
        doc["one_step"] = self.one_step
        return doc

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> RunResult:
        return cls(spec=RunSpec.from_json(doc["run"]), label=doc["label"], key=doc["key"],
                   amount=doc["amount"], metrics=doc["metrics"], ego_stats=doc["ego_stats"],
                   comparison=doc["comparison"], sim_totals=doc["sim_totals"],
                   one_step=doc.get("one_step"), w=doc.get("w"))

    @classmethod
    def read(cls, path: Path) -> RunResult:
        """A result.json; DataFormatError naming the file and key where it is not one."""
        doc = read_json(path, what="result.json")
        try:
            return cls.from_json(doc)
        except KeyError as exc:
            raise DataFormatError(f"not a run result: no {exc.args[0]!r}", file=path) from None
        except TypeError as exc:
            raise DataFormatError(f"not a run result ({exc})", file=path) from None


def plan_runs(cfg: ExperimentConfig) -> list[RunSpec]:
    """Every run of the experiment, in a fixed order: per target and seed, every scheme of the
    registry in its order, each under every agents setting of ``sim.agents``."""
    return [RunSpec(tgt.name, name, c, m, f, n, seed, a)
            for tgt in cfg.targets for seed in cfg.seeds
            for name, sch in SCHEMES.items() for c, m, f, n in sch.plan(cfg, seed)
            for a in cfg.sim.agents]  # always a tuple (the config validates it)


@dataclass
class Context:
    """What a worker needs to execute runs: paths only, so that it pickles cheaply."""

    out: Path
    cultures: dict[str, tuple[str, str, bool]]  # name -> (dataset path, features path, lon-only)
    archetypes: dict[str, str]  # cumulant mode -> model folder
    egos: dict[str, list[str]]  # target -> vehicle keys driven in closed loop
    train: dict[str, Any]
    sim: dict[str, Any]  # egos, stochastic, realism_rollouts, realism_seed (agents: in RunSpec)
    targets: dict[str, dict[str, Any]]  # target -> TargetInfo fields (name, lanes, lateral)

    @property
    def ws(self) -> Workspace:
        return Workspace(self.out)

    def run_dir(self, spec: RunSpec) -> RunDir:
        return self.ws.run(run_key(spec, self))

    def finished(self, spec: RunSpec) -> RunResult | None:
        """The spec's result where its run has finished (its result.json exists)."""
        run = self.run_dir(spec)
        return RunResult.read(run.result) if run.is_finished() else None


def run_key(spec: RunSpec, ctx: Context) -> str:
    # Folder names (content hashes), not full paths: the key survives moving OUT.
    return content_hash({"run": spec.to_json(),
                         "archetypes": {k: Path(v).name for k, v in ctx.archetypes.items()},
                         "data": Path(ctx.cultures[spec.target][1]).name,
                         "egos": ctx.egos[spec.target],
                         "train": {k: v for k, v in ctx.train.items() if k != "device"
                                   and not at_later_default(k, v)},
                         "sim": ctx.sim, "v": CODE_VERSION})


def _select_keys(keys: list[str], spec: RunSpec) -> list[str]:
    from dlirl.features.splits import select_fraction, select_vehicles

    if spec.fraction is not None:
        return list(select_fraction(keys, spec.fraction, spec.seed))
    assert spec.vehicles is not None
    if spec.vehicles > len(keys):
        raise DlirlError(f"{spec.target}: {spec.vehicles} vehicles asked, the training split "
                         f"has {len(keys)}")
    return list(select_vehicles(keys, spec.vehicles, spec.seed))


def execute_run(spec: RunSpec, ctx: Context) -> RunResult:
    """Fit (or load) the run's policy, drive the target's test egos, evaluate the rollouts
    against the logged drives through the metric registry.

    Returns the run's result; cached in OUT/runs/<key>/result.json (timing.json beside it).
    """
    from dlirl.torchdevice import single_thread

    with single_thread():  # one thread per worker: deterministic and no oversubscription
        return _execute_run(spec, ctx)


def _execute_run(spec: RunSpec, ctx: Context) -> RunResult:
    import torch

    from dlirl.culture.compare import compare
    from dlirl.culture.profile import CultureProfile, profile
    from dlirl.experiments.metric_registry import TargetInfo, evaluate_run, realism_score
    from dlirl.models.checkpoint import load_model, load_policy
    from dlirl.models.policy import LongitudinalOnly, one_step_errors
    from dlirl.sim import simulate
    from dlirl.sim.drives import drives_table
    from dlirl.torchdevice import policy_to, resolve_device

    cached = ctx.finished(spec)
    if cached is not None:
        return cached
    ws = ctx.ws
    key = run_key(spec, ctx)
    run_dir = ws.run(key)
    t_start = time.perf_counter()
    sch = scheme(spec.scheme)
    ds_path, feat_path, lon_only = ctx.cultures[spec.target]
    data = load_culture_data(spec.target, Path(ds_path), Path(feat_path), lon_only)
    torch.manual_seed(spec.seed)
    amount: dict[str, Any] = {"fraction": spec.fraction, "vehicles": 0, "km": 0.0, "samples": 0}
    keys: list[str] = []
    train = None
    if sch.uses_data:
        keys = _select_keys(data.train_keys(), spec)
        train = data.subset(keys)
        amount = {"fraction": spec.fraction, "vehicles": len(keys),
                  "km": float(sum(data.vehicle_km.get(k, 0.0) for k in keys)),
                  "samples": len(train)}
    fitted = sch.fit(FitInput(spec=spec, data=data, train=train, keys=keys,
                              settings=ctx.train, archetypes=ctx.archetypes))
    staging = ws.run_staging_model(key)  # the run's trained model, kept beside it
    model_dir = fitted.model_dir
    if fitted.model is not None:
        fitted.model.save(staging)
        model_dir = staging
    t_fit = time.perf_counter()
    w = None
    if fitted.policy is not None:
        policy: Any = fitted.policy
    else:
        assert model_dir is not None
        policy = load_policy(model_dir)
    if sch.dlirl:
        assert model_dir is not None
        w = culture_vector(load_model(model_dir, kind="dlirl"))
    policy = policy_to(policy, resolve_device(ctx.train.get("device", "cpu")))
    if lon_only and not sch.reference:  # the references drive the log / a = 0 as they are
        policy = LongitudinalOnly(policy)
    one_step = one_step_errors(policy, data.test) if sch.one_step else None
    dataset = Dataset.open(ds_path)
    egos = [tuple_key(k) for k in ctx.egos[spec.target]]
    result = simulate(policy, dataset, egos=egos, agents=spec.agents,  # type: ignore[arg-type]
                      stochastic=bool(ctx.sim["stochastic"]), seed=spec.seed, progress=False)
    t_sim = time.perf_counter()
    ref_files = ws.cache.reference(spec.target)
    reference = pd.read_parquet(ref_files.drives)
    target = TargetInfo(**ctx.targets[spec.target])
    evaluated = evaluate_run(reference, drives_table(result), result.per_ego, target=target,
                             one_step=one_step,
                             reference_per_ego=pd.read_parquet(ref_files.per_ego))
    prof = profile(result.rollouts)
    ref = CultureProfile.from_json(json.loads(ref_files.profile.read_text()))
    cmp = compare(ref, prof)
    metrics = dict(evaluated["metrics"])  # the registry's metrics only (metric_registry.py)
    # the realism rollouts cost about a third of a run: the first seed's runs get them (every
    # scheme and amount once; docs/experiments.md, "What runs")
    k = int(ctx.sim["realism_rollouts"]) if spec.seed == ctx.sim["realism_seed"] else 0
    t_realism = time.perf_counter()
    if k > 0:
        # K stochastic rollouts (a deterministic scheme is scored with its stochastic
        # variant), seeded by the run so that they repeat
        sto = simulate(policy, dataset, egos=egos, agents=spec.agents,  # type: ignore[arg-type]
                       stochastic=True, rollouts=k, seed=spec.seed, progress=False)
        metrics.update(realism_score(reference, drives_table(sto), sto.per_ego))
    t_end = time.perf_counter()
    res = RunResult(spec=spec, label=spec.label, key=key, amount=amount, metrics=metrics,
                    ego_stats=evaluated["ego_stats"], comparison=cmp, sim_totals=result.totals,
                    one_step=one_step, w=w)
    timing = {"run_wall_s": t_end - t_start, "fit_s": t_fit - t_start,
              "simulate_s": t_sim - t_fit, "realism_s": t_end - t_realism if k > 0 else 0.0,
              "sim": result.timing}
    with atomic_dir(run_dir.path) as tmp:
        staged = RunDir.at(tmp)
        if model_dir == staging:
            staging.rename(staged.model)
        result.write(staged.rollouts)
        write_json(staged.profile, prof.to_json())
        write_json(staged.result, res.to_json())
        write_json(staged.timing, timing)
    return res


def tuple_key(key: str) -> tuple[str, int]:
    rec, _, track = key.rpartition("/")
    return rec, int(track)


# ---------------------------------------------------------------------------- executor
#: What executes one run in a worker (execute_run; the tests pass their own).
Executor = Callable[[RunSpec, Context], RunResult]

#: A run whose worker process (or Ray node) dies is run again at most this many times; a run
#: that raises is not retried. Its folder is written atomically, so a retry starts clean, and
#: a run whose result.json exists is never run again (docs/experiments.md, "Workers that die").
RUN_RETRIES = 3


def _run_once(execute: Executor, spec: RunSpec, ctx: Context) -> RunResult:
    """A run in a worker: its result on disk where a former attempt finished it."""
    return ctx.finished(spec) or execute(spec, ctx)


def _run_on_node(execute: Executor, spec: RunSpec, ctx: Context) -> tuple[RunResult, str]:
    """A Ray task: the run's result and the id of the Ray node that ran it."""
    import ray

    return _run_once(execute, spec, ctx), ray.get_runtime_context().get_node_id()


def _gave_up(specs: list[RunSpec]) -> DlirlError:
    names = ", ".join(f"{s.target} {s.label} seed {s.seed}" for s in specs)
    return DlirlError(f"the worker process died {RUN_RETRIES + 1} times running: {names}")


def run_all(specs: list[RunSpec], ctx: Context, *, backend: str = "local", workers: int = 1,
            address: str | None = None, progress: bool = True,
            on_result: Callable[[RunResult], None] | None = None,
            nodes: dict[str, str] | None = None,
            execute: Executor | None = None) -> list[RunResult]:
    """Execute ``specs`` (skipping finished ones) and return their results in spec order.
    ``nodes`` collects, on Ray, the node that ran each run (run key -> node id). A run whose
    worker dies is retried up to RUN_RETRIES times (on Ray, and on the local pool: ``workers``
    > 1 and more than one run to do; otherwise the runs execute in this process)."""
    execute = execute or execute_run  # looked up now: tests replace runner.execute_run
    results: dict[int, RunResult] = {}
    todo = []
    for i, spec in enumerate(specs):
        cached = ctx.finished(spec)
        if cached is not None:
            results[i] = cached
        else:
            todo.append(i)
    bar = tqdm(total=len(specs), initial=len(specs) - len(todo), desc="runs", unit="run",
               disable=not progress)

    def done(i: int, res: RunResult) -> None:
        results[i] = res
        bar.update(1)
        if on_result is not None:
            on_result(res)

    if backend == "ray":
        _run_ray(execute, specs, todo, ctx, workers, address, done, nodes)
    elif workers > 1 and len(todo) > 1:
        _run_pool(execute, specs, todo, ctx, workers, done)
    else:
        for i in todo:
            done(i, execute(specs[i], ctx))
    bar.close()
    return [results[i] for i in range(len(specs))]


def _run_ray(execute: Executor, specs: list[RunSpec], todo: list[int], ctx: Context,
             workers: int, address: str | None, done: Callable[[int, RunResult], None],
             nodes: dict[str, str] | None) -> None:
    import ray
    from ray.exceptions import NodeDiedError, WorkerCrashedError

    if not ray.is_initialized():
        ray.init(address=address, num_cpus=None if address else workers,
                 include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
    # Ray runs a task again when its worker process or node dies (max_retries), not when it
    # raises (retry_exceptions is off)
    remote = ray.remote(num_cpus=1, max_retries=RUN_RETRIES)(_run_on_node)
    pending = {remote.remote(execute, specs[i], ctx): i for i in todo}
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            i = pending.pop(ref)
            try:
                res, node = ray.get(ref)
            except (WorkerCrashedError, NodeDiedError):
                raise _gave_up([specs[i]]) from None
            if nodes is not None:
                nodes[res.key] = node
            done(i, res)


def _run_pool(execute: Executor, specs: list[RunSpec], todo: list[int], ctx: Context,
              workers: int, done: Callable[[int, RunResult], None]) -> None:
    """A process pool. A worker that dies breaks the pool and every run still in it: the pool
    is rebuilt and those runs resubmitted, each at most RUN_RETRIES times (a run that finished
    before the break is read from its folder, never run again)."""
    broken_in: Counter[int] = Counter()  # run -> pools that broke while it was in them
    left = list(todo)
    while left:
        broken: list[int] = []
        with ProcessPoolExecutor(max_workers=min(workers, len(left)),
                                 mp_context=get_context("spawn"), initializer=die_with_parent,
                                 initargs=(os.getpid(),)) as pool:
            futures = {pool.submit(_run_once, execute, specs[i], ctx): i for i in left}
            for fut in as_completed(futures):
                try:
                    res = fut.result()
                except BrokenProcessPool:
                    broken.append(futures[fut])
                    continue
                done(futures[fut], res)
        broken.sort()
        broken_in.update(broken)
        over = [specs[i] for i in broken if broken_in[i] > RUN_RETRIES]
        if over:
            raise _gave_up(over)
        left = broken


# ------------------------------------------------------------------------- experiment
#: [train] keys that do not change the archetype, and keys left out at their defaults (added
#: later: an archetype cached before they existed keeps its key)
_NOT_ARCHETYPE = ("recalibration_prior", "device", "localized_ensemble")
_LATER_DEFAULTS = {k: default(f"train.{k}")
                   for k in ("lane_change_weight", "lane_changes", "groups",
                             "localized_ensemble")}


def at_later_default(key: str, value: Any) -> bool:
    """Whether [train] ``key`` is one added after caches existed, at its default (left out of
    the cache keys, so that those caches stay valid)."""
    return key in _LATER_DEFAULTS and value == _LATER_DEFAULTS[key]


def archetype_train_key(train: dict[str, Any]) -> dict[str, Any]:
    """The [train] settings in the archetype's cache key: the recalibration prior and the
    device do not change it (the device changes where, not what, is computed)."""
    return {k: v for k, v in train.items()
            if k not in _NOT_ARCHETYPE and not at_later_default(k, v)}


def sample_groups(dataset_path: Path, samples: Samples, column: str, *,
                  what: str | None = None) -> tuple[np.ndarray, list[str]]:
    """The group of each sample: the index, in ``names`` (sorted), of its vehicle's value of
    the dataset's track column ``column`` (e.g. driver_type: the driver types of a synthetic
    culture). A vehicle with several values takes its first row's. ``what`` names the dataset
    in errors (default: its path)."""
    what = what or str(dataset_path)
    ds = Dataset.open(dataset_path, validate=False)
    if column not in ds.tracks.columns:
        raise ConfigError(f"{what}: [train] groups = {column!r}, but the dataset has no "
                          f"{column!r} column")
    per = ds.tracks[["recording_id", "track_id", column]].drop_duplicates(
        ["recording_id", "track_id"])
    keys = (per["recording_id"].astype(str) + "/" + per["track_id"].astype(str)).to_numpy()
    value = dict(zip(keys.tolist(), per[column].astype(str).tolist(), strict=True))
    vk, run = samples.vehicle_runs()
    missing = [k for k in vk.tolist() if k not in value]
    if missing:
        raise ConfigError(f"{what}: vehicle {missing[0]} of the samples is not in the dataset")
    names = sorted({value[k] for k in vk.tolist()})
    index = {n: i for i, n in enumerate(names)}
    return np.array([index[value[k]] for k in vk.tolist()], dtype=np.int64)[run], names


def prepare(cfg: ExperimentConfig, out: Path, *, progress: bool = True,
            stages: list[dict[str, Any]] | None = None) -> Context:
    """Cultures, features, archetypes, and the reference drives and profiles of the targets'
    test egos. ``stages`` collects each step's wall time and size (OUT/timing.json, the input
    of the rates behind ``dlirl experiment --plan``: dlirl.experiments.plan)."""
    from dlirl.models.checkpoint import load_policy
    from dlirl.models.dlirl import DlirlConfig
    from dlirl.train import train_archetype

    stages = [] if stages is None else stages
    cache = Workspace(out).cache
    schema = FeatureSchema.named(cfg.train.feature_schema)
    cultures: dict[str, tuple[str, str, bool]] = {}
    steps = [cfg.source, *cfg.targets]
    for spec in tqdm(steps, desc="cultures", unit="culture", disable=not progress):
        t0 = time.perf_counter()
        ds_path = prepare_culture(spec, cache.root, progress=False)
        t1 = time.perf_counter()
        feat_path = prepare_features(ds_path, cache.root, schema=schema,
                                     split_seed=cfg.split_seed, test_share=cfg.test_share)
        stages += [{"stage": "culture", "name": spec.name, "s": t1 - t0,
                    "source": spec.to_json()},
                   {"stage": "features", "name": spec.name, "s": time.perf_counter() - t1}]
        if spec is not cfg.source and cfg.schemes.vehicles:  # checkable only now, before any run
            train = Samples.load(FeaturesDir(feat_path).split("train"))
            have = len(set(train.vehicle_keys().tolist()))
            if max(cfg.schemes.vehicles) > have:
                raise ConfigError(f"schemes.vehicles: {max(cfg.schemes.vehicles)} vehicles asked "
                                  f"for, but target {spec.name!r} has {have} training vehicles")
        cultures["__source__" if spec is cfg.source else spec.name] = (
            str(ds_path), str(feat_path), spec.longitudinal_only)
    src = load_culture_data(cfg.source.name, Path(cultures["__source__"][0]),
                            Path(cultures["__source__"][1]), cfg.source.longitudinal_only)
    archetypes: dict[str, str] = {}
    for mode in cfg.schemes.cumulants:
        train_key = archetype_train_key(cfg.train.__dict__)
        key = content_hash({"data": Path(cultures["__source__"][1]).name, "mode": mode,
                            "train": train_key, "v": CODE_VERSION})
        path = cache.archetype(key)
        if not is_model(path):
            t0 = time.perf_counter()
            ckpt = cache.archetype_checkpoints(key)
            # closed-loop selection on the source's validation vehicles
            options = trainer_options(cfg.train.__dict__, src.dataset_path, src.val,
                                      longitudinal_only=cfg.source.longitudinal_only,
                                      seed=cfg.train.archetype_seed)
            if cfg.train.lane_changes == "hazard" and options.get("dataset") is None:
                # the hazard scale is fitted in closed loop on the source's training vehicles
                options["dataset"] = Dataset.open(src.dataset_path)
            groups: dict[str, Any] = {}
            if cfg.train.groups != "none":  # one w per driver group of the source
                where = cfg.source.dataset or cfg.source.preset or cfg.source.builtin
                ids, names = sample_groups(src.dataset_path, src.train, cfg.train.groups,
                                           what=f"source {cfg.source.name!r} ({where})")
                groups = {"n_groups": len(names), "group_ids": ids}
            model = train_archetype(src.train, src.val, cumulants=mode,
                                    epochs=cfg.train.archetype_epochs,
                                    lane_change_weight=float(cfg.train.lane_change_weight),
                                    lane_changes=cfg.train.lane_changes,
                                    batch_size=cfg.train.batch_size,
                                    seed=cfg.train.archetype_seed, checkpoint_dir=ckpt,
                                    config=DlirlConfig(encoder=cfg.train.encoder),
                                    device=cfg.train.device,
                                    resume=ckpt.exists(), progress=progress, **groups,
                                    **options)
            if groups:
                model.meta["groups"] = {"column": cfg.train.groups, "names": names}
            model.save(path)
            shutil.rmtree(ckpt, ignore_errors=True)
            stages.append({"stage": "archetype", "name": mode, "s": time.perf_counter() - t0,
                           "samples": len(src.train), "epochs": cfg.train.archetype_epochs})
        load_policy(path)  # fail early on a bad archetype
        archetypes[mode] = str(path)
    egos: dict[str, list[str]] = {}
    targets: dict[str, dict[str, Any]] = {}
    for tgt in cfg.targets:
        data = load_culture_data(tgt.name, Path(cultures[tgt.name][0]),
                                 Path(cultures[tgt.name][1]), tgt.longitudinal_only)
        test_keys = sorted(set(data.test.vehicle_keys().tolist()))
        if not test_keys:
            raise DlirlError(f"target {tgt.name!r}: its test split has no vehicles")
        rng = np.random.default_rng(cfg.split_seed)
        n = len(test_keys) if cfg.sim.egos == 0 else min(cfg.sim.egos, len(test_keys))
        chosen = sorted(rng.choice(test_keys, size=n, replace=False).tolist())
        egos[tgt.name] = chosen
        ds = Dataset.open(cultures[tgt.name][0])
        lanes = max((max(len(rm.lane_boundaries) - 1, 1) for rm in ds.meta.recordings.values()),
                    default=1)
        targets[tgt.name] = {"name": tgt.name, "lanes": lanes,
                             "lateral": not tgt.longitudinal_only}
        t0 = time.perf_counter()
        prepare_reference(ds, Path(cultures[tgt.name][1]).name, tgt.name, chosen, schema,
                          cache)
        stages.append({"stage": "reference", "name": tgt.name, "s": time.perf_counter() - t0})
    sim = {"egos": cfg.sim.egos, "stochastic": bool(cfg.sim.stochastic),
           "realism_rollouts": cfg.metrics.realism_rollouts,
           "realism_seed": cfg.seeds[0]}
    return Context(out=out, cultures=cultures, archetypes=archetypes, egos=egos,
                   train=dict(cfg.train.__dict__), sim=sim, targets=targets)


def prepare_reference(ds: Dataset, data_key: str, target: str, egos: list[str],
                      schema: FeatureSchema, cache: Cache) -> None:
    """The target's reference files (``Cache.reference``): the logged drives of the test egos,
    measured as the rollouts are (the log replayed in the simulator, dlirl.sim.drives), their
    profile, and the replay's per-ego table (the log's own collisions). Rebuilt when the data,
    the egos or the code change (the key file, written last)."""
    from dlirl.culture.profile import profile
    from dlirl.sim.drives import reference_drives

    key = content_hash({"data": data_key, "egos": egos, "schema": schema.to_json(),
                        "v": CODE_VERSION})
    files = cache.reference(target)
    if (files.key.is_file() and files.key.read_text() == key
            and files.per_ego.is_file()):
        return
    drives, replay = reference_drives(ds, [tuple_key(k) for k in egos], schema)
    with atomic_file(files.drives, "wb") as fh:
        drives.to_parquet(fh, index=False)
    with atomic_file(files.per_ego, "wb") as fh:
        replay.per_ego.to_parquet(fh, index=False)
    write_json(files.profile, profile(replay.rollouts).to_json())
    with atomic_file(files.key) as fh:  # last: the files above are complete
        fh.write(key)


def logged_egos(ds: Dataset, keys: list[str], rate_hz: float) -> Dataset:
    """The logged drives of the egos at the decision rate, as a canonical dataset (for the
    sample-case figure)."""
    from dlirl.features.resample import resample_dataset

    return resample_dataset(ds.filter(tracks=[tuple_key(k) for k in keys]), rate_hz)


#: How run_experiment writes the report: (OUT, config, context, metrics) -> its path.
ReportWriter = Callable[[Path, ExperimentConfig, Context, dict[str, Any]], object]


def run_experiment(cfg: ExperimentConfig, out: str | Path, *, backend: str = "local",
                   workers: int | None = None, address: str | None = None,
                   progress: bool = True, report: ReportWriter | None = None) -> dict[str, Any]:
    """Run (or resume) the whole experiment; write metrics.json, then OUT/report.html with
    ``report`` where given (dlirl.report.html.write_report: the report sits above the
    experiments in the flow, so its caller passes it in)."""
    from dlirl.torchdevice import resolve_device

    resolve_device(cfg.train.device, what="train.device")  # before anything is written
    out = Path(out)
    ws = Workspace(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(ws.config, cfg.to_json())
    workers = workers or max(1, min(2, os.cpu_count() or 1))
    stages: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    ctx = prepare(cfg, out, progress=progress, stages=stages)
    specs = plan_runs(cfg)
    t1 = time.perf_counter()
    nodes: dict[str, str] = {}
    results = run_all(specs, ctx, backend=backend, workers=workers, address=address,
                      progress=progress, nodes=nodes)
    t2 = time.perf_counter()
    metrics = build_metrics(cfg, ctx, [r.to_json() for r in results])
    write_json(ws.metrics, metrics)
    if report is not None:
        report(out, cfg, ctx, metrics)
    t3 = time.perf_counter()
    # wall times of this invocation (a resumed one skips what the cache holds)
    write_json(ws.timing, {"prepare_s": t1 - t0, "stages": stages, "runs_s": t2 - t1,
                           "runs": len(specs), "workers": workers, "backend": backend,
                           "nodes": nodes, "finish_s": t3 - t2, "wall_s": t3 - t0})
    return metrics
