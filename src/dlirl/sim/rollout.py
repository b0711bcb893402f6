"""Closed-loop runs: ``simulate`` chooses the egos, drives them in batches of
dlirl.sim.batch.BatchSim and assembles the rollouts, the per-ego table (dlirl.sim.events) and
the totals into a ``SimResult`` (docs/simulator.md "Output").
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from dlirl.data.dataset import PART_ROWS, Dataset, DatasetMeta, RecordingMeta
from dlirl.errors import ConfigError, DataFormatError
from dlirl.features.resample import resample
from dlirl.features.schema import DIRECTIONS, FeatureSchema
from dlirl.features.state import headway_from_gaps
from dlirl.io import atomic_dir, write_json
from dlirl.models.policy import Policy
from dlirl.sim.batch import DEFAULT_WORLD_RANGE, Agents, BatchSim, MotionLimits, check_schema
from dlirl.sim.events import run_totals
from dlirl.sim.idm import IDMParams
from dlirl.sim.log import LogIndex
from dlirl.sim.references import LogAware

#: Columns added to the rollout rows beside the canonical ones: the car-following facts of
#: the drives table (gap_front: bumper gap to the leader, m; dv_front: ego speed minus leader
#: speed, m/s; thw: gap_front / vx, s; NaN without a leader in sensing range, thw also NaN
#: below dlirl.features.state.MIN_HEADWAY_SPEED), the TTC per direction (-1 = none) and the paper's averaged TTC
#: (dlirl.features.state.paper_ttc; NaN without neighbours).
TTC_COLUMNS: tuple[str, ...] = tuple(f"ttc_{d}" for d in DIRECTIONS)
FOLLOWING_COLUMNS: tuple[str, ...] = ("gap_front", "dv_front", "thw")
ROLLOUT_EXTRA_COLUMNS: tuple[str, ...] = ("rollout", "simulated", *FOLLOWING_COLUMNS,
                                          *TTC_COLUMNS, "ttc_paper")


@dataclass
class ObservedStates:
    """What the egos observed at each decision (``simulate(..., record_states=True)``), one row
    per ego and decision: its recording and track, the log's time ``t`` of the decision frame,
    ``step`` (0 = the first decision, taken at the logged place), the rollout, and the
    policy's input (states [M, W, F], gaps and closing speeds [M, 8])."""

    recording_id: np.ndarray
    track_id: np.ndarray
    t: np.ndarray
    step: np.ndarray
    rollout: np.ndarray
    states: np.ndarray
    gaps: np.ndarray
    closing_speeds: np.ndarray


@dataclass
class SimResult:
    """What ``simulate`` returns: rollouts (a canonical dataset at the decision rate), one row
    of metrics per ego and rollout, the totals, every collision event, and the timing (wall
    time and speeds: kept apart so that identical runs give identical totals)."""

    rollouts: Dataset
    per_ego: pd.DataFrame
    totals: dict[str, Any]
    collisions: pd.DataFrame = field(default_factory=pd.DataFrame)
    timing: dict[str, Any] = field(default_factory=dict)
    observed: ObservedStates | None = None

    def write(self, out_dir: str | Path) -> Path:
        """Write atomically: the rollouts dataset folder (tracks.parquet, meta.json) holding
        also per_ego.parquet, collisions.parquet, totals.json and timing.json."""
        out = Path(out_dir)
        with atomic_dir(out) as tmp:
            self.rollouts.write(tmp)
            pq.write_table(pa.Table.from_pandas(self.per_ego, preserve_index=False),
                           tmp / "per_ego.parquet")
            pq.write_table(pa.Table.from_pandas(self.collisions, preserve_index=False),
                           tmp / "collisions.parquet")
            write_json(tmp / "totals.json", self.totals)
            write_json(tmp / "timing.json", self.timing)
        return out


def vehicle_key_set(vehicles: Iterable[Any]) -> set[tuple[str, int]]:
    """(recording, track) of each vehicle, given as such a pair or as a 'recording/track'
    key; a key that is not one is a ConfigError naming it."""
    out = set()
    for v in vehicles:
        if isinstance(v, str):
            rec, _, track = v.rpartition("/")
            if not rec or not track.lstrip("-").isdigit():
                raise ConfigError(f"vehicle key {v!r} is not 'recording/track'")
            out.add((rec, int(track)))
        else:
            rec, track = v
            out.add((str(rec), int(track)))
    return out


def _choose_egos(cands: pd.DataFrame, egos: int | Sequence[Any] | None, seed: int,
                 everyone: pd.DataFrame) -> tuple[pd.DataFrame, int]:
    """The egos among the candidates, and how many listed egos are not among them (too short
    to start, or outside ``vehicles``); those are skipped and counted (``egos_skipped``)."""
    if egos is None:
        return cands, 0
    if isinstance(egos, int | np.integer):
        if egos < 1:
            raise ConfigError(f"egos: expected a positive number, got {egos}")
        n = min(int(egos), len(cands))
        pick = np.sort(np.random.default_rng(seed).choice(len(cands), size=n, replace=False))
        return cands.iloc[pick].reset_index(drop=True), 0
    wanted = vehicle_key_set(egos)
    known = set(zip(everyone["recording_id"], everyone["track_id"].astype(int)))
    unknown = wanted - known
    if unknown:
        rec, track = sorted(unknown)[0]
        raise ConfigError(f"ego {rec}/{track} is not a vehicle of the dataset "
                          f"({len(unknown)} of {len(wanted)} egos unknown)")
    sel = _isin(cands, wanted)
    return cands[sel].reset_index(drop=True), len(wanted) - int(sel.sum())


def _isin(cands: pd.DataFrame, keys: set[tuple[str, int]]) -> np.ndarray:
    """Mask of the candidate rows whose (recording_id, track_id) is in ``keys``."""
    if not keys:
        return np.zeros(len(cands), dtype=bool)
    idx = pd.MultiIndex.from_arrays([cands["recording_id"].astype(str), cands["track_id"].astype(np.int64)])
    return np.asarray(idx.isin(list(keys)), dtype=bool)


def _runs(path: str | Path, schema: FeatureSchema, recordings: Iterable[str] | None,
          max_rows: int | None) -> Iterator[Dataset]:
    """The dataset folder ``path`` (its ``recordings`` only, where given) as runs of whole
    recordings of at most ``max_rows`` rows (``Dataset.recording_groups``; default
    dlirl.data.dataset.PART_ROWS), in file order, each checked against ``schema``."""
    wanted = None if recordings is None else set(recordings)
    for group in Dataset.recording_groups(path, PART_ROWS if max_rows is None else max_rows):
        group = [r for r in group if wanted is None or r in wanted]
        if group:
            ds = Dataset.open(path, recordings=group)
            check_schema(schema, ds)
            yield ds


def read_log(path: str | Path, schema: FeatureSchema, *, recordings: Iterable[str] | None = None,
             max_rows: int | None = None) -> LogIndex:
    """The decision-rate log of the dataset folder ``path`` (its ``recordings`` only, where
    given) that ``simulate`` drives in, read and resampled a run of recordings at a time
    (see ``_runs``): the same log as from the whole Dataset, without every native-rate row in
    memory at once (resampling works recording by recording)."""
    rate = schema.decision_rate_hz
    rows = [resample(ds, rate) for ds in _runs(path, schema, recordings, max_rows)]
    if not rows:
        raise DataFormatError("none of the recordings to simulate is in the dataset", file=path)
    meta = Dataset.open_meta(path)
    if recordings is not None:
        meta = replace(meta, recordings={r: m for r, m in meta.recordings.items()
                                         if r in set(recordings)})
    return LogIndex.build(pd.concat(rows, ignore_index=True), meta, rate)


def choose_egos(path: str | Path, schema: FeatureSchema, egos: int, *, seed: int = 0,
                vehicles: Iterable[Any] | None = None, max_rows: int | None = None
                ) -> list[tuple[str, int]]:
    """The (recording, track) keys of the egos that ``simulate`` chooses for ``egos`` (a
    number), ``seed`` and ``vehicles`` in the whole dataset folder ``path``, found reading a
    run of recordings at a time (see ``_runs``). ``simulate`` in the log of only their
    recordings (``read_log(path, schema, recordings=...)``) with these keys as ``egos``
    drives the same rollouts. Empty where no vehicle can start."""
    rate = schema.decision_rate_hz
    parts = []
    for ds in _runs(path, schema, None, max_rows):
        log = LogIndex.build(resample(ds, rate), ds.meta, rate)
        parts.append(log.vehicle_segments(schema.window + 1)[["recording_id", "track_id"]])
    # simulate's candidates: one per vehicle, sorted by recording name, then track
    cands = pd.concat(parts).sort_values(["recording_id", "track_id"], kind="stable")
    if vehicles is not None:
        cands = cands[_isin(cands, vehicle_key_set(vehicles))]
    chosen, _ = _choose_egos(cands.reset_index(drop=True), egos, seed, cands)
    return [(str(r), int(t)) for r, t in zip(chosen["recording_id"], chosen["track_id"])]


def clip_exempt(policy: Any) -> bool:
    """Whether the motion limits count ``policy``'s actions without changing them: its
    ``clip_exempt`` attribute, by default True for a policy fed the log (the replay reference
    drives the logged actions as they are)."""
    return bool(getattr(policy, "clip_exempt", isinstance(policy, LogAware)))


def simulate(
    policy: Policy,
    dataset: Dataset | LogIndex,
    *,
    egos: int | Sequence[Any] | None = None,
    agents: Agents = "log",
    stochastic: bool = False,
    rollouts: int = 1,
    seed: int = 0,
    vehicles: Iterable[Any] | None = None,
    progress: bool = True,
    world_range: float | None = DEFAULT_WORLD_RANGE,
    idm: IDMParams | None = None,
    batch_size: int = 4096,
    pipeline: bool = False,
    record_states: bool = False,
) -> SimResult:
    """Drive egos with ``policy`` in the logged traffic of ``dataset`` (closed loop): a
    Dataset, or its decision-rate log from ``read_log`` (a large dataset folder read a run of
    recordings at a time; the same rollouts).

    ``egos``: None = every vehicle long enough (W + 1 decision frames), an int = that many,
    a seeded choice, or a list of (recording, track) / "recording/track" keys. ``vehicles``
    restricts the candidates first (e.g. the test split's keys). ``agents``: "log" replays
    every other vehicle; "idm" makes the logged vehicles behind each ego in its lane follow
    it with IDM (``IDMParams``). ``rollouts`` copies of every ego (rollout k of ego e is
    recording ``<rec>~r<k>`` when rollouts > 1; the ``rollout`` column says it always);
    ``stochastic`` samples the policy's actions (seeded by ``seed``). ``world_range``: metres
    ahead and behind the ego within which logged vehicles are in its world (None = all).
    ``batch_size`` egos step together. ``pipeline`` splits each batch in two halves stepped
    in lock-step, the policy deciding for one half in a worker thread while numpy steps the
    other (same results for a deterministic policy; a stochastic one draws its samples in
    another, still seeded, order). Off by default: on the 2-core development machine it did
    not beat the plain loop (the stepping's many small numpy calls hold the GIL).
    ``record_states`` keeps every decision's observation in ``SimResult.observed`` (for
    DAgger, dlirl.train.recovery).
    """
    if agents not in ("log", "idm"):
        raise ConfigError(f"agents: unknown value {agents!r} (known: log, idm)")
    if rollouts < 1:
        raise ConfigError(f"rollouts: expected a positive number, got {rollouts}")
    schema = policy.schema
    rate = schema.decision_rate_hz
    if isinstance(dataset, LogIndex):  # read_log's, checked against the schema there
        if dataset.rate_hz != rate:
            raise ConfigError(f"the log is at {dataset.rate_hz:g} Hz, the policy decides at "
                              f"{rate:g} Hz")
    else:
        check_schema(schema, dataset)
    t_start = time.perf_counter()
    log = (dataset if isinstance(dataset, LogIndex)
           else LogIndex.build(resample(dataset, rate), dataset.meta, rate))
    w = schema.window
    cands = log.vehicle_segments(w + 1)
    if vehicles is not None:
        cands = cands[_isin(cands, vehicle_key_set(vehicles))].reset_index(drop=True)
    if len(cands) == 0:
        raise DataFormatError(f"no vehicle has the {w + 1} consecutive decision frames at "
                              f"{rate:g} Hz needed to start an ego ({w} to fill the policy's "
                              f"window, then one step)" + (" among the selected vehicles"
                                                           if vehicles is not None else ""))
    chosen, too_short = _choose_egos(cands, egos, seed, log.vehicle_segments(1))
    if len(chosen) == 0:
        where = " among the selected vehicles" if vehicles is not None else ""
        raise DataFormatError(f"none of the {too_short} listed egos is a vehicle{where} with the "
                              f"{w + 1} consecutive decision frames at {rate:g} Hz needed to start")
    segs = np.tile(chosen["seg"].to_numpy(np.int64), rollouts)
    rollout = np.repeat(np.arange(rollouts), len(chosen))
    n_steps = log.seg_n[segs] - w
    order = np.argsort(-n_steps, kind="stable")  # similar lengths share a batch
    rng = np.random.default_rng([seed, 1])
    bar = tqdm(total=int(n_steps.sum()), desc="simulate", unit="step", disable=not progress,
               file=None, leave=False)
    ask = _Asker(policy, stochastic, rng)
    exempt = clip_exempt(policy)
    parts: list[tuple[np.ndarray, BatchSim]] = []
    for start in range(0, order.size, batch_size):
        idx = order[start:start + batch_size]
        halves = [idx[0::2], idx[1::2]] if pipeline and idx.size >= 2 else [idx]
        sims = [BatchSim(log, segs[h], schema, agents=agents, idm=idm, world_range=world_range,
                         clip_exempt=exempt, record_states=record_states) for h in halves]
        for sim in sims:
            sim.warmup()
        if len(sims) == 1:
            _drive(sims[0], ask, bar)
        else:
            _drive_pipelined(sims[0], sims[1], ask, bar)
        parts.extend(zip(halves, sims))
    bar.close()
    wall = time.perf_counter() - t_start
    return _assemble(parts, log, log.meta, schema, rollout, segs, rollouts, wall,
                     agents=agents, stochastic=stochastic, seed=seed, world_range=world_range,
                     idm=idm if idm is not None else IDMParams(), policy=policy,
                     egos_skipped=too_short)


class _Asker:
    """One policy call for one batch: the log hand-over (replay) and ``act``, kept together."""

    def __init__(self, policy: Policy, stochastic: bool, rng: np.random.Generator) -> None:
        self.policy, self.stochastic, self.rng = policy, stochastic, rng
        self.feeds_log = isinstance(policy, LogAware)

    def __call__(self, sim: BatchSim) -> np.ndarray:
        obs = sim.observation()
        if self.feeds_log:
            self.policy.observe_log(sim.log_actions())  # type: ignore[attr-defined]
        return self.policy.act(obs, stochastic=self.stochastic, rng=self.rng)


def _drive(sim: BatchSim, ask: _Asker, bar: tqdm) -> None:  # type: ignore[type-arg]
    while sim.alive.any():
        act = ask(sim)
        sim.step(act)
        bar.update(act.shape[0])


def _drive_pipelined(a: BatchSim, b: BatchSim, ask: _Asker, bar: tqdm) -> None:  # type: ignore[type-arg]
    """Two half batches in lock-step on two cores: while the policy (torch, which releases
    the GIL) decides for one half in a worker thread, numpy steps the other half. Policy
    calls never overlap, so the policy and its random generator are used in a fixed order."""
    act_a = ask(a) if a.alive.any() else None
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="dlirl-policy") as pool:
        while act_a is not None or b.alive.any():
            fut = pool.submit(ask, b) if b.alive.any() else None
            if act_a is not None:
                a.step(act_a)
                bar.update(act_a.shape[0])
            act_b = fut.result() if fut is not None else None
            fut = pool.submit(ask, a) if a.alive.any() else None
            if act_b is not None:
                b.step(act_b)
                bar.update(act_b.shape[0])
            act_a = fut.result() if fut is not None else None


def _assemble(parts: list[tuple[np.ndarray, BatchSim]], log: LogIndex, meta: DatasetMeta,
              schema: FeatureSchema, rollout: np.ndarray, segs: np.ndarray, rollouts: int,
              wall: float, **info: Any) -> SimResult:
    names = np.asarray(log.rec_names, dtype=object)
    tables, egos_tab, events = [], [], []
    for idx, sim in parts:
        r = sim.rows()
        e = r["ego"]
        row = sim.row0[e] + r["j"]
        k = rollout[idx][e]
        rec = names[sim.rec[e]]
        if rollouts > 1:
            rec = np.char.add(np.char.add(rec.astype(str), "~r"), k.astype(str)).astype(object)
        t = log.t[row]
        df = pd.DataFrame({
            "recording_id": rec, "track_id": sim.track[e],
            "frame": log.slot[row] - log.rec_slot0[sim.rec[e]], "t": t,
            "x": r["x"], "y": r["y"], "vx": r["vx"], "vy": r["vy"], "ax": r["ax"], "ay": r["ay"],
            "length": log.length[row], "width": log.width[row], "lane_id": r["lane"],
            "vehicle_class": log.vehicle_class[row], "rollout": k.astype(np.int64),
            "simulated": r["j"] >= schema.window,
            "gap_front": r["gap_front"].astype(np.float64),
            "dv_front": r["dv_front"].astype(np.float64),
            "thw": headway_from_gaps(r["gap_front"], r["vx"]),
        })
        for i, c in enumerate(TTC_COLUMNS):
            df[c] = r["ttc"][:, i]
        df["ttc_paper"] = r["ttc_paper"]
        tables.append(df)
        erec = names[sim.rec]
        egos_tab.append(pd.DataFrame({
            "rollout": rollout[idx], "recording_id": erec, "track_id": sim.track,
            "start_t": log.t[sim.row0], "log_frames": sim.n, **sim.metrics.columns(schema.dt),
            "idm_followers": sim.followers.captured, "end_reason": sim.end_reason.astype(str),
        }))
        for ev_e, ev_t, ev_p in sim.metrics.events:
            events.append(pd.DataFrame({"rollout": rollout[idx][ev_e], "recording_id": erec[ev_e],
                                        "track_id": sim.track[ev_e], "t": ev_t, "partner": ev_p}))
    tracks = pd.concat(tables, ignore_index=True)
    tracks = tracks.sort_values(["recording_id", "track_id", "frame"], kind="stable").reset_index(drop=True)
    per_ego = pd.concat(egos_tab, ignore_index=True).sort_values(
        ["rollout", "recording_id", "track_id"], kind="stable").reset_index(drop=True)
    collisions = (pd.concat(events, ignore_index=True) if events else pd.DataFrame(
        {"rollout": pd.Series(dtype="int64"), "recording_id": pd.Series(dtype=object),
         "track_id": pd.Series(dtype="int64"), "t": pd.Series(dtype="float64"),
         "partner": pd.Series(dtype="int64")}))
    totals = _json_safe(run_totals(per_ego, rollouts, info))
    steps, km = totals["ego_steps"], totals["ego_km"]
    timing = {"wall_s": wall, "ego_steps_per_s": steps / wall if wall > 0 else None,
              "km_per_s": km / wall if wall > 0 else None}
    recs: dict[str, RecordingMeta] = {}
    for rid in sorted(set(per_ego["recording_id"])):
        rm = replace(meta.recordings[rid], frame_rate=schema.decision_rate_hz)
        if rollouts > 1:
            recs.update({f"{rid}~r{k}": rm for k in range(rollouts)})
        else:
            recs[rid] = rm
    extra = {
        "simulator": {
            "schema": schema.to_json(), "agents": info["agents"], "stochastic": info["stochastic"],
            "rollouts": rollouts, "seed": info["seed"], "world_range_m": info["world_range"],
            "idm": info["idm"].to_json() if info["agents"] == "idm" else None,
            "policy": type(info["policy"]).__name__, "source": meta.source_format,
            "motion_limits": MotionLimits().to_json(),
            "clip_exempt": clip_exempt(info["policy"]),
            "columns": {"ax/ay": "action taken at the frame, a_t = (v_{t+1} - v_t)/dt",
                        "simulated": "False for the W logged frames the ego started from",
                        "gap_front/dv_front": "bumper gap (m) to the leader and ego vx minus "
                                              "leader vx (m/s), NaN without one",
                        "thw": "gap_front / vx (s), NaN without a leader or below 1 m/s",
                        "ttc_*": "TTC per direction in the ego's simulated world (s, -1 none)",
                        "ttc_paper": "the paper's averaged TTC (s, NaN without neighbours)"},
        },
        "totals": totals,
        "per_ego": per_ego.to_dict(orient="records"),
    }
    rollout_meta = DatasetMeta(source_format="rollout", culture=meta.culture, recordings=recs,
                               extra=_json_safe(extra))
    ds = Dataset(tracks=tracks, meta=rollout_meta)
    ds.validate()
    return SimResult(rollouts=ds, per_ego=per_ego, totals=totals, collisions=collisions,
                     timing=timing, observed=_observed(parts, log, schema, rollout))


def _observed(parts: list[tuple[np.ndarray, BatchSim]], log: LogIndex, schema: FeatureSchema,
              rollout: np.ndarray) -> ObservedStates | None:
    """The recorded observations of every batch, or None where none were recorded."""
    rec = [(idx, sim, a, j, obs) for idx, sim in parts if sim.observed is not None
           for a, j, obs in sim.observed]
    if not rec:
        return None
    names = np.asarray(log.rec_names, dtype=object)
    cat = np.concatenate
    return ObservedStates(
        recording_id=cat([names[sim.rec[a]] for _, sim, a, _, _ in rec]).astype(str),
        track_id=cat([sim.track[a] for _, sim, a, _, _ in rec]),
        t=cat([log.t[sim.row0[a] + j] for _, sim, a, j, _ in rec]),
        step=cat([np.full(a.size, j - (schema.window - 1), np.int64) for _, _, a, j, _ in rec]),
        rollout=cat([rollout[idx][a] for idx, _, a, _, _ in rec]),
        states=cat([o.states for *_, o in rec]), gaps=cat([o.gaps for *_, o in rec]),
        closing_speeds=cat([o.closing_speeds for *_, o in rec]))


def _json_safe(obj: Any) -> Any:
    """NaN -> None and numpy scalars -> Python, for strict JSON."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj
