"""The experiment runner: prepare the cultures, train the archetypes once, then run every
scheme x amount x seed for every target in closed loop, each run cached by a hash of its inputs.

Layout of an experiment folder::

    OUT/cache/cultures/<hash>/       canonical datasets (synthetic, built-in or ingested)
    OUT/cache/features/<hash>/       samples per split + manifest + vehicle table
    OUT/cache/archetypes/<hash>/     archetype models, one per cumulant mode
    OUT/cache/reference/<target>.*   the test egos' logged drives (parquet), their profile (json)
    OUT/runs/<hash>/                 result.json, timing.json, profile.json, rollouts/ of one run
    OUT/metrics.json, OUT/report.html

The schemes and their labels come from dlirl.experiments.schemes; every scheme runs once per
entry of ``sim.agents``. result.json holds no timing (timing.json beside it does), so that two
runs of the same spec give identical bytes.

A run whose result.json exists is not run again: an interrupted experiment resumes where it
stopped. Runs execute in a local process pool or on Ray, with identical results.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from dlirl import __version__
from dlirl.data.dataset import Dataset
from dlirl.errors import ConfigError, DlirlError
from dlirl.experiments.config import CultureSpec, ExperimentConfig
from dlirl.experiments.metrics import build_metrics, culture_vector
from dlirl.experiments.schemes import AGENTS_SUFFIX, SCHEMES, FitInput, scheme, trainer_options
from dlirl.features.samples import Samples
from dlirl.features.schema import FeatureSchema
from dlirl.io import atomic_dir, atomic_file, write_json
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


def prepare_culture(spec: CultureSpec, cache: Path, *, progress: bool = False) -> Path:
    path = cache / "cultures" / content_hash({"spec": spec.to_json(), "v": CODE_VERSION})
    if not (path / "meta.json").is_file():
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

    meta_hash = hashlib.sha256((dataset_path / "tracks.parquet").read_bytes()).hexdigest()[:16]
    key = {"data": meta_hash, "schema": schema.to_json(), "split_seed": split_seed,
           "test": test_share, "v": CODE_VERSION}
    path = cache / "features" / content_hash(key)
    if (path / "vehicles.json").is_file():
        return path
    ds = Dataset.open(dataset_path)
    samples = extract_samples(ds, schema)
    split = make_split(samples, method="vehicle", test=test_share, val=0.1, seed=split_seed)
    veh = ds.vehicles()
    km = dict(zip(veh["recording_id"].astype(str) + "/" + veh["track_id"].astype(str),
                  (veh["distance"].to_numpy() / 1000.0).tolist(), strict=True))
    keys = samples.vehicle_keys()
    with atomic_dir(path) as tmp:
        for name in ("train", "val", "test"):
            samples.select(np.isin(keys, list(split.keys(name)))).save(tmp / f"{name}.npz")
        split.save(tmp / "manifest.json")
        write_json(tmp / "vehicles.json", km)
    return path


def load_culture_data(name: str, dataset_path: Path, features_path: Path,
                      longitudinal_only: bool) -> CultureData:
    return CultureData(
        name=name, dataset_path=dataset_path,
        train=Samples.load(features_path / "train.npz"),
        val=Samples.load(features_path / "val.npz"),
        test=Samples.load(features_path / "test.npz"),
        vehicle_km=json.loads((features_path / "vehicles.json").read_text()),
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


def run_key(spec: RunSpec, ctx: Context) -> str:
    # Folder names (content hashes), not full paths: the key survives moving OUT.
    return content_hash({"run": spec.to_json(),
                         "archetypes": {k: Path(v).name for k, v in ctx.archetypes.items()},
                         "data": Path(ctx.cultures[spec.target][1]).name,
                         "egos": ctx.egos[spec.target],
                         "train": {k: v for k, v in ctx.train.items() if k != "device"},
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


def execute_run(spec: RunSpec, ctx: Context) -> dict[str, Any]:
    """Fit (or load) the run's policy, drive the target's test egos, evaluate the rollouts
    against the logged drives through the metric registry.

    Returns the run's result; cached in OUT/runs/<key>/result.json (timing.json beside it).
    """
    import torch

    torch.set_num_threads(1)  # one thread per worker: deterministic and no oversubscription
    from dlirl.culture.compare import compare
    from dlirl.culture.profile import CultureProfile, profile
    from dlirl.experiments.metric_registry import TargetInfo, evaluate_run, realism_score
    from dlirl.models.checkpoint import load_model, load_policy
    from dlirl.models.policy import LongitudinalOnly, one_step_errors
    from dlirl.sim import simulate
    from dlirl.sim.drives import drives_table
    from dlirl.torchdevice import policy_to, resolve_device

    key = run_key(spec, ctx)
    run_dir = ctx.out / "runs" / key
    if (run_dir / "result.json").is_file():
        return dict(json.loads((run_dir / "result.json").read_text()))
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
    staging = ctx.out / "runs" / f".{key}.model"  # the run's trained model, kept beside it
    model_dir = fitted.model_dir
    if fitted.model is not None:
        fitted.model.save(staging)
        model_dir = staging
    t_fit = time.perf_counter()
    info: dict[str, Any] = {}
    if fitted.policy is not None:
        policy: Any = fitted.policy
    else:
        assert model_dir is not None
        policy = load_policy(model_dir)
    if sch.dlirl:
        assert model_dir is not None
        info["w"] = culture_vector(load_model(model_dir, kind="dlirl"))
    policy = policy_to(policy, resolve_device(ctx.train.get("device", "cpu")))
    if lon_only and not sch.reference:  # the references drive the log / a = 0 as they are
        policy = LongitudinalOnly(policy)
    one_step = one_step_errors(policy, data.test) if sch.one_step else None
    info["one_step"] = one_step
    dataset = Dataset.open(ds_path)
    egos = [tuple_key(k) for k in ctx.egos[spec.target]]
    result = simulate(policy, dataset, egos=egos, agents=spec.agents,  # type: ignore[arg-type]
                      stochastic=bool(ctx.sim["stochastic"]), seed=spec.seed, progress=False)
    t_sim = time.perf_counter()
    ref_dir = ctx.out / "cache" / "reference"
    reference = pd.read_parquet(ref_dir / f"{spec.target}.parquet")
    target = TargetInfo(**ctx.targets[spec.target])
    evaluated = evaluate_run(reference, drives_table(result), result.per_ego, target=target,
                             one_step=one_step,
                             reference_per_ego=pd.read_parquet(
                                 ref_dir / f"{spec.target}.per_ego.parquet"))
    prof = profile(result.rollouts)
    ref = CultureProfile.from_json(json.loads((ref_dir / f"{spec.target}.json").read_text()))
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
    doc = {
        "run": spec.to_json(), "label": spec.label, "key": key, "amount": amount,
        "metrics": metrics, "ego_stats": evaluated["ego_stats"],
        "comparison": cmp, "sim_totals": result.totals, **info,
    }
    timing = {"run_wall_s": t_end - t_start, "fit_s": t_fit - t_start,
              "simulate_s": t_sim - t_fit, "realism_s": t_end - t_realism if k > 0 else 0.0,
              "sim": result.timing}
    with atomic_dir(run_dir) as tmp:
        if model_dir == staging:
            staging.rename(tmp / "model")
        result.write(tmp / "rollouts")
        write_json(tmp / "profile.json", prof.to_json())
        write_json(tmp / "result.json", doc)
        write_json(tmp / "timing.json", timing)
    return doc


def tuple_key(key: str) -> tuple[str, int]:
    rec, _, track = key.rpartition("/")
    return rec, int(track)


# ---------------------------------------------------------------------------- executor
def _execute_on_node(spec: RunSpec, ctx: Context) -> tuple[dict[str, Any], str]:
    """A Ray task: the run's result and the id of the Ray node that ran it."""
    import ray

    return execute_run(spec, ctx), ray.get_runtime_context().get_node_id()


#: Ray retries a run whose worker process or node dies this many times (the run's folder is
#: written atomically, so a retry starts clean); a run that raises is not retried.
RAY_RETRIES = 3


def run_all(specs: list[RunSpec], ctx: Context, *, backend: str = "local", workers: int = 1,
            address: str | None = None, progress: bool = True,
            on_result: Callable[[dict[str, Any]], None] | None = None,
            nodes: dict[str, str] | None = None) -> list[dict[str, Any]]:
    """Execute ``specs`` (skipping cached ones) and return their results in spec order.
    ``nodes`` collects, on Ray, the node that ran each run (run key -> node id)."""
    results: dict[int, dict[str, Any]] = {}
    todo = []
    for i, spec in enumerate(specs):
        cached = ctx.out / "runs" / run_key(spec, ctx) / "result.json"
        if cached.is_file():
            results[i] = json.loads(cached.read_text())
        else:
            todo.append(i)
    bar = tqdm(total=len(specs), initial=len(specs) - len(todo), desc="runs", unit="run",
               disable=not progress)

    def done(i: int, res: dict[str, Any]) -> None:
        results[i] = res
        bar.update(1)
        if on_result is not None:
            on_result(res)

    if backend == "ray":
        import ray

        if not ray.is_initialized():
            ray.init(address=address, num_cpus=None if address else workers,
                     include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
        remote = ray.remote(num_cpus=1, max_retries=RAY_RETRIES)(_execute_on_node)
        pending = {remote.remote(specs[i], ctx): i for i in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                res, node = ray.get(ref)
                if nodes is not None:
                    nodes[res["key"]] = node
                done(pending.pop(ref), res)
    elif workers > 1 and len(todo) > 1:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                                 initializer=die_with_parent,
                                 initargs=(os.getpid(),)) as pool:
            futures = {pool.submit(execute_run, specs[i], ctx): i for i in todo}
            for fut in as_completed(futures):
                done(futures[fut], fut.result())
    else:
        for i in todo:
            done(i, execute_run(specs[i], ctx))
    bar.close()
    return [results[i] for i in range(len(specs))]


# ------------------------------------------------------------------------- experiment
def prepare(cfg: ExperimentConfig, out: Path, *, progress: bool = True,
            stages: list[dict[str, Any]] | None = None) -> Context:
    """Cultures, features, archetypes, and the reference drives and profiles of the targets'
    test egos. ``stages`` collects each step's wall time and size (OUT/timing.json, the input
    of the rates behind ``dlirl experiment --plan``: dlirl.experiments.plan)."""
    from dlirl.models.checkpoint import load_policy
    from dlirl.models.dlirl import DlirlConfig
    from dlirl.train import train_archetype

    stages = [] if stages is None else stages
    cache = out / "cache"
    schema = FeatureSchema.named(cfg.train.feature_schema)
    cultures: dict[str, tuple[str, str, bool]] = {}
    steps = [cfg.source, *cfg.targets]
    for spec in tqdm(steps, desc="cultures", unit="culture", disable=not progress):
        t0 = time.perf_counter()
        ds_path = prepare_culture(spec, cache, progress=False)
        t1 = time.perf_counter()
        feat_path = prepare_features(ds_path, cache, schema=schema, split_seed=cfg.split_seed,
                                     test_share=cfg.test_share)
        stages += [{"stage": "culture", "name": spec.name, "s": t1 - t0,
                    "source": spec.to_json()},
                   {"stage": "features", "name": spec.name, "s": time.perf_counter() - t1}]
        if spec is not cfg.source and cfg.schemes.vehicles:  # checkable only now, before any run
            have = len(set(Samples.load(feat_path / "train.npz").vehicle_keys().tolist()))
            if max(cfg.schemes.vehicles) > have:
                raise ConfigError(f"schemes.vehicles: {max(cfg.schemes.vehicles)} vehicles asked "
                                  f"for, but target {spec.name!r} has {have} training vehicles")
        cultures["__source__" if spec is cfg.source else spec.name] = (
            str(ds_path), str(feat_path), spec.longitudinal_only)
    src = load_culture_data(cfg.source.name, Path(cultures["__source__"][0]),
                            Path(cultures["__source__"][1]), cfg.source.longitudinal_only)
    archetypes: dict[str, str] = {}
    for mode in cfg.schemes.cumulants:
        # the recalibration prior does not change the archetype
        # nor does the device (it changes where, not what, is computed)
        train_key = {k: v for k, v in cfg.train.__dict__.items()
                     if k not in ("recalibration_prior", "device")}
        key = content_hash({"data": Path(cultures["__source__"][1]).name, "mode": mode,
                            "train": train_key, "v": CODE_VERSION})
        path = cache / "archetypes" / key
        if not (path / "model.json").is_file():
            t0 = time.perf_counter()
            ckpt = cache / "archetypes" / f"{key}.checkpoints"
            # closed-loop selection on the source's validation vehicles
            options = trainer_options(cfg.train.__dict__, src.dataset_path, src.val,
                                      longitudinal_only=cfg.source.longitudinal_only,
                                      seed=cfg.train.archetype_seed)
            model = train_archetype(src.train, src.val, cumulants=mode,
                                    epochs=cfg.train.archetype_epochs,
                                    batch_size=cfg.train.batch_size,
                                    seed=cfg.train.archetype_seed, checkpoint_dir=ckpt,
                                    config=DlirlConfig(encoder=cfg.train.encoder),
                                    device=cfg.train.device,
                                    resume=ckpt.exists(), progress=progress, **options)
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
                          cache / "reference")
        stages.append({"stage": "reference", "name": tgt.name, "s": time.perf_counter() - t0})
    sim = {"egos": cfg.sim.egos, "stochastic": bool(cfg.sim.stochastic),
           "realism_rollouts": cfg.metrics.realism_rollouts,
           "realism_seed": cfg.seeds[0]}
    return Context(out=out, cultures=cultures, archetypes=archetypes, egos=egos,
                   train=dict(cfg.train.__dict__), sim=sim, targets=targets)


def prepare_reference(ds: Dataset, data_key: str, target: str, egos: list[str],
                      schema: FeatureSchema, ref_dir: Path) -> None:
    """``ref_dir/<target>.parquet``: the logged drives of the test egos, measured as the
    rollouts are (the log replayed in the simulator, dlirl.sim.drives); ``<target>.json``:
    their profile; ``<target>.per_ego.parquet``: the replay's per-ego table (the log's own
    collisions). Rebuilt when the data, the egos or the code change (``<target>.key``)."""
    from dlirl.culture.profile import profile
    from dlirl.sim.drives import reference_drives

    key = content_hash({"data": data_key, "egos": egos, "schema": schema.to_json(),
                        "v": CODE_VERSION})
    key_path = ref_dir / f"{target}.key"
    if (key_path.is_file() and key_path.read_text() == key
            and (ref_dir / f"{target}.per_ego.parquet").is_file()):
        return
    drives, replay = reference_drives(ds, [tuple_key(k) for k in egos], schema)
    with atomic_file(ref_dir / f"{target}.parquet", "wb") as fh:
        drives.to_parquet(fh, index=False)
    with atomic_file(ref_dir / f"{target}.per_ego.parquet", "wb") as fh:
        replay.per_ego.to_parquet(fh, index=False)
    write_json(ref_dir / f"{target}.json", profile(replay.rollouts).to_json())
    with atomic_file(key_path) as fh:  # last: the pair above is complete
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
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", cfg.to_json())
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
    metrics = build_metrics(cfg, ctx, results)
    write_json(out / "metrics.json", metrics)
    if report is not None:
        report(out, cfg, ctx, metrics)
    t3 = time.perf_counter()
    # wall times of this invocation (a resumed one skips what the cache holds)
    write_json(out / "timing.json", {"prepare_s": t1 - t0, "stages": stages, "runs_s": t2 - t1,
                                     "runs": len(specs), "workers": workers, "backend": backend,
                                     "nodes": nodes,
                                     "finish_s": t3 - t2, "wall_s": t3 - t0})
    return metrics
