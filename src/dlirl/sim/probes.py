"""Behavioural probes: scripted scenarios that read a driver's preferences off its driving.

Every probe is a small synthetic canonical dataset driven by the closed-loop simulator
(``dlirl.sim.simulate``, with its motion limits), one recording per scenario, so that a
single ``simulate`` call drives every scenario of a probe at once (docs/simulator.md,
"Behavioural probes"). Any Policy can be probed; its actions are the deterministic ones.

* **free-road speed**: alone on a straight three-lane road, started at a few speeds (the
  preference is unknown, so one start is below and one above any plausible one) and driven for
  ``duration`` s: the speed it settles at, per start.
* **equilibrium time headway**: behind a leader at constant speed, started at the leader's
  speed with a 2 s headway: the settled bumper gap over the ego's speed, per leader speed.
* **accepted lane-change gap**: behind a slow leader, with both adjacent lanes holding
  platoons at the ego's speed whose bumper-to-bumper gaps are all ``g``: the smallest ``g``
  into which it changes lanes. A log-replay world can show this because every adjacent gap is
  ``g`` wherever the ego is; the platoons do not yield, so what is read is the gap the driver
  takes, not one it negotiates.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from dlirl.data.dataset import Dataset, DatasetMeta, RecordingMeta, assign_lanes, sort_tracks
from dlirl.models.policy import Policy
from dlirl.sim.rollout import simulate

#: Three lanes of 3.75 m, left to right; the ego drives in the middle one, centred at y = 0.
LANE_BOUNDARIES: tuple[float, ...] = (5.625, 1.875, -1.875, -5.625)
LANE_WIDTH = 3.75
EGO_LENGTH, EGO_WIDTH = 4.6, 1.9
FREE_START_SPEEDS: tuple[float, ...] = (15.0, 27.0, 40.0)  # m/s
LEADER_SPEEDS: tuple[float, ...] = (10.0, 15.0, 20.0)  # m/s
START_HEADWAY = 2.0  # s, the ego's headway when it takes over behind the leader
LANE_CHANGE_GAPS: tuple[float, ...] = (8.0, 12.0, 18.0, 25.0, 35.0, 50.0, 70.0, 100.0)  # m
LANE_CHANGE_SPEED = 25.0  # m/s, the ego's and the platoons' speed
SLOW_LEADER_SPEED = 15.0  # m/s, the leader that makes a lane change worth it
SLOW_LEADER_GAP = 40.0  # m bumper gap to it at the start
DURATION = 60.0  # s driven by the free-road and headway probes
LANE_CHANGE_DURATION = 20.0  # s
SETTLE_WINDOW = 10.0  # s at the end over which the settled values are averaged
#: m/s: a run counts as settled where its speed moved less than this over the settle window
SETTLED_DRIFT = 0.5
#: m/s: the free-road speed is read only where every run settled within this of the others
SPREAD_MAX = 1.0
#: m/s: a run counts as following where its speed is within this of the leader's
FOLLOWING_TOLERANCE = 0.5


@dataclass
class ProbeReport:
    """A driver's probes. Per run: ``free_road`` (start speed, settled speed, its drift over
    the settle window, settled), ``headway`` (leader speed, settled gap, headway, following)
    and ``lane_change`` (platoon gap, lane changes). The summaries: ``free_road_speed`` (mean
    settled speed, m/s; None unless every run settled within SPREAD_MAX of the others),
    ``free_road_spread`` (max - min of the runs' speeds: near 0 for a driver with one
    preferred speed), ``time_headway`` (mean over the leader speeds it follows at, s),
    ``accepted_gap`` (m, None where it changed lanes into no gap) and ``notes``: why a summary
    is missing."""

    free_road: list[dict[str, Any]]
    headway: list[dict[str, Any]]
    lane_change: list[dict[str, Any]]
    free_road_speed: float | None
    free_road_spread: float
    time_headway: float | None
    accepted_gap: float | None
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _track(rec: str, track: int, t: np.ndarray, x0: float | np.ndarray, v: float,
           y: float | np.ndarray) -> pd.DataFrame:
    """Vehicles at constant speed ``v`` along x from ``x0`` at lateral ``y`` (scalars, or arrays
    of one value per vehicle), numbered from ``track`` on."""
    x0, y = np.broadcast_arrays(np.atleast_1d(np.asarray(x0, np.float64)),
                                np.atleast_1d(np.asarray(y, np.float64)))
    n, k = x0.size, t.size
    tt = np.tile(t, n)
    return pd.DataFrame({
        "recording_id": rec, "track_id": np.repeat(np.arange(track, track + n), k),
        "frame": np.tile(np.arange(k, dtype=np.int64), n), "t": tt,
        "x": np.repeat(x0, k) + v * tt, "y": np.repeat(y, k), "vx": v, "vy": 0.0, "ax": 0.0,
        "ay": 0.0, "length": EGO_LENGTH, "width": EGO_WIDTH,
        "lane_id": np.repeat(assign_lanes(y, LANE_BOUNDARIES), k), "vehicle_class": "car"})


def _scenarios(parts: list[pd.DataFrame], rate: float, road_length: float) -> Dataset:
    """One dataset of scenarios, each its own recording (so their vehicles never meet)."""
    df = sort_tracks(pd.concat(parts, ignore_index=True))
    rm = RecordingMeta(frame_rate=rate, lane_boundaries=LANE_BOUNDARIES, road_length=road_length,
                       speed_limit=None, x_start=-1000.0)
    recs = {str(r): rm for r in df["recording_id"].unique()}
    ds = Dataset(tracks=df, meta=DatasetMeta(source_format="probe", culture="probe",
                                             recordings=recs))
    ds.validate()
    return ds


def _times(policy: Policy, duration: float) -> tuple[np.ndarray, float]:
    """The scenario's time grid at the policy's decision rate: its window, then ``duration``."""
    rate = policy.schema.decision_rate_hz
    n = policy.schema.window + round(duration * rate)
    return np.arange(n) / rate, rate


def _drive(policy: Policy, ds: Dataset, egos: list[str]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The simulated rows of the egos (track 1 of each recording) and their per-ego metrics."""
    res = simulate(policy, ds, egos=egos, progress=False)
    rows = res.rollouts.tracks
    return rows[rows["simulated"].to_numpy(bool)], res.per_ego


def _settled(rows: pd.DataFrame, recs: list[str], window: float) -> dict[str, np.ndarray]:
    """Per recording of ``recs``, in order: the mean speed and gap over the last ``window`` s,
    the speed drift over it, and whether a leader was sensed throughout."""
    t_end = rows.groupby("recording_id")["t"].transform("max")
    tail = rows[rows["t"] >= t_end - window + 1e-9]
    g = tail.groupby("recording_id")
    return {
        "speed": g["vx"].mean().reindex(recs).to_numpy(np.float64),
        "gap": g["gap_front"].mean().reindex(recs).to_numpy(np.float64),
        "drift": (g["vx"].last() - g["vx"].first()).reindex(recs).to_numpy(np.float64),
        "leader": g["gap_front"].count().reindex(recs).to_numpy(np.int64)
        == g["vx"].size().reindex(recs).to_numpy(np.int64),
    }


def _lane_changes(per_ego: pd.DataFrame, recs: list[str]) -> np.ndarray:
    return per_ego.set_index("recording_id")["lane_changes"].reindex(recs).to_numpy(np.int64)


def free_road(policy: Policy, speeds: Sequence[float] = FREE_START_SPEEDS, *,
              duration: float = DURATION) -> list[dict[str, Any]]:
    """Alone on the road from each start speed: the speed the policy settles at."""
    t, rate = _times(policy, duration)
    recs = [f"free-{i}" for i in range(len(speeds))]
    ds = _scenarios([_track(r, 1, t, 0.0, v, 0.0) for r, v in zip(recs, speeds, strict=True)],
                    rate, road_length=1000.0 + 80.0 * duration)
    rows, _ = _drive(policy, ds, [f"{r}/1" for r in recs])
    s = _settled(rows, recs, SETTLE_WINDOW)
    return [{"start_speed": float(v), "speed": float(s["speed"][i]),
             "drift": float(s["drift"][i]), "settled": bool(abs(s["drift"][i]) < SETTLED_DRIFT)}
            for i, v in enumerate(speeds)]


def headway(policy: Policy, leader_speeds: Sequence[float] = LEADER_SPEEDS, *,
            duration: float = DURATION) -> list[dict[str, Any]]:
    """Behind a leader at each constant speed: the settled gap and headway (gap / own speed).
    ``following`` where the leader stayed sensed ahead, no lane change was made and the ego's
    settled speed is the leader's; headway is None otherwise."""
    t, rate = _times(policy, duration)
    recs = [f"follow-{i}" for i in range(len(leader_speeds))]
    parts = []
    for r, v in zip(recs, leader_speeds, strict=True):
        parts.append(_track(r, 1, t, 0.0, v, 0.0))
        parts.append(_track(r, 2, t, EGO_LENGTH + START_HEADWAY * v, v, 0.0))
    ds = _scenarios(parts, rate, road_length=1000.0 + 80.0 * duration)
    rows, per_ego = _drive(policy, ds, [f"{r}/1" for r in recs])
    s = _settled(rows, recs, SETTLE_WINDOW)
    changes = _lane_changes(per_ego, recs)
    out = []
    for i, v in enumerate(leader_speeds):
        following = bool(s["leader"][i] and changes[i] == 0
                         and abs(s["speed"][i] - v) < FOLLOWING_TOLERANCE)
        gap = float(s["gap"][i])
        out.append({"leader_speed": float(v), "gap": gap if np.isfinite(gap) else None,
                    "headway": gap / float(s["speed"][i]) if following else None,
                    "following": following})
    return out


def lane_change(policy: Policy, gaps: Sequence[float] = LANE_CHANGE_GAPS, *,
                duration: float = LANE_CHANGE_DURATION) -> list[dict[str, Any]]:
    """Behind a slow leader with platoons of bumper gap ``g`` in both adjacent lanes (and one
    run with empty adjacent lanes, ``gap`` None): the lane changes made in each run."""
    t, rate = _times(policy, duration)
    v = LANE_CHANGE_SPEED
    # the platoons reach far enough behind and ahead that the ego always has one beside it
    behind, ahead = 100.0 + duration * v, 200.0 + duration * v
    runs: list[float | None] = [*gaps, None]
    recs = [f"lane-change-{i}" for i in range(len(runs))]
    parts = []
    for r, g in zip(recs, runs, strict=True):
        parts.append(_track(r, 1, t, 0.0, v, 0.0))
        parts.append(_track(r, 2, t, EGO_LENGTH + SLOW_LEADER_GAP, SLOW_LEADER_SPEED, 0.0))
        if g is None:
            continue
        pitch = g + EGO_LENGTH
        # the ego sits in the middle of a gap: its bumpers (g - L) / 2 from the platoon's
        x0 = np.arange(-np.ceil(behind / pitch), np.ceil(ahead / pitch) + 1) * pitch + pitch / 2
        lanes = np.repeat([LANE_WIDTH, -LANE_WIDTH], x0.size)
        parts.append(_track(r, 3, t, np.tile(x0, 2), v, lanes))
    ds = _scenarios(parts, rate, road_length=1000.0 + 80.0 * duration)
    _, per_ego = _drive(policy, ds, [f"{r}/1" for r in recs])
    changes = _lane_changes(per_ego, recs)
    return [{"gap": None if g is None else float(g), "lane_changes": int(changes[i])}
            for i, g in enumerate(runs)]


def probe(policy: Policy, *, free_start_speeds: Sequence[float] = FREE_START_SPEEDS,
          leader_speeds: Sequence[float] = LEADER_SPEEDS,
          lane_change_gaps: Sequence[float] = LANE_CHANGE_GAPS,
          duration: float = DURATION) -> ProbeReport:
    """Every probe of ``policy``, with its summaries (see ProbeReport)."""
    fr = free_road(policy, free_start_speeds, duration=duration)
    hw = headway(policy, leader_speeds, duration=duration)
    lc = lane_change(policy, lane_change_gaps)
    notes = []
    speeds = [r["speed"] for r in fr]
    spread = float(np.ptp(speeds))
    unsettled = sum(not r["settled"] for r in fr)
    if unsettled:
        notes.append(f"free road: {unsettled} of {len(fr)} runs still changed speed "
                     f"by {SETTLED_DRIFT} m/s or more over the last {SETTLE_WINDOW:g} s")
    elif spread > SPREAD_MAX:
        notes.append(f"free road: no one preferred speed, it settles at {min(speeds):.1f} to "
                     f"{max(speeds):.1f} m/s depending on its start")
    one_speed = not unsettled and spread <= SPREAD_MAX
    heads = [r["headway"] for r in hw if r["headway"] is not None]
    if len(heads) < len(hw):
        notes.append(f"headway: behind {len(hw) - len(heads)} of {len(hw)} leaders it did not "
                     "settle into following (fell behind, closed in or changed lanes)")
    taken = [r["gap"] for r in lc if r["gap"] is not None and r["lane_changes"] > 0]
    if not taken:
        free = lc[-1]["lane_changes"] > 0
        notes.append("lane change: it changed lanes into none of the platoon gaps"
                     + (" (it does with empty adjacent lanes)" if free else
                        ", nor with empty adjacent lanes: no gap acceptance to read"))
    return ProbeReport(
        free_road=fr, headway=hw, lane_change=lc,
        free_road_speed=float(np.mean(speeds)) if one_speed else None,
        free_road_spread=spread,
        time_headway=float(np.mean(heads)) if heads else None,
        accepted_gap=float(min(taken)) if taken else None, notes=notes)


def describe_change(before: ProbeReport, after: ProbeReport) -> str:
    """In words, what changed from ``before`` to ``after`` ("prefers 12 % lower speed, keeps
    0.4 s longer headways"). Headways are compared over the leader speeds both follow at."""
    words = []
    if before.free_road_speed and after.free_road_speed is not None:
        rel = after.free_road_speed / before.free_road_speed - 1.0
        words.append(f"prefers {abs(rel) * 100:.0f} % {'higher' if rel > 0 else 'lower'} speed"
                     if abs(rel) >= 0.005 else "prefers the same speed")
    pairs = [(b["headway"], a["headway"]) for b, a in zip(before.headway, after.headway,
                                                          strict=True)
             if b["headway"] is not None and a["headway"] is not None]
    if pairs:
        d = float(np.mean([a - b for b, a in pairs]))
        words.append(f"keeps {abs(d):.1f} s {'longer' if d > 0 else 'shorter'} headways"
                     if abs(d) >= 0.05 else "keeps the same headways")
    if before.accepted_gap is not None and after.accepted_gap is not None:
        d = after.accepted_gap - before.accepted_gap
        words.append(f"accepts {abs(d):.0f} m {'larger' if d > 0 else 'smaller'} lane-change gaps"
                     if d else "accepts the same lane-change gaps")
    elif (before.accepted_gap is None) != (after.accepted_gap is None):
        words.append("now changes lanes into platoon gaps" if after.accepted_gap is not None
                     else "no longer changes lanes into platoon gaps")
    return ", ".join(words) if words else "no probe could be compared"


def format_report(r: ProbeReport, label: str = "") -> str:
    """A few human lines for a ProbeReport."""

    def q(x: float | None, spec: str, unit: str) -> str:
        return "n/a" if x is None else f"{x:{spec}} {unit}"

    head = f"{label}: " if label else ""
    speeds = ", ".join(f"{x['start_speed']:g} -> {x['speed']:.1f}" for x in r.free_road)
    heads = ", ".join(f"{x['leader_speed']:g} m/s: {q(x['headway'], '.2f', 's')}" for x in r.headway)
    lines = [f"{head}free-road speed {q(r.free_road_speed, '.1f', 'm/s')} (from start speeds "
             f"{speeds} m/s), time headway {q(r.time_headway, '.2f', 's')} ({heads}), accepted "
             f"lane-change gap {q(r.accepted_gap, '.0f', 'm')}"]
    lines += [f"  note: {n}" for n in r.notes]
    return "\n".join(lines)


# ------------------------------------------------------------------ what the probes should read
@dataclass(frozen=True)
class PresetTruth:
    """What a synthetic culture's cars want, from its preset (the truth the probes are read
    against): per driver type and weighted by the types' shares. ``desired_speed`` (m/s):
    speedFactor x the speed limit; ``tau`` (s): the IDM desired time headway; ``probe_headway``
    (s): the headway the headway probe reads of an IDM driver with these parameters, the
    equilibrium bumper gap (s0 + v tau) / sqrt(1 - (v / v0)^delta) over v, averaged over the
    probe's leader speeds below the driver's desired speed; ``accel``, ``decel`` (m/s²)."""

    desired_speed: float
    tau: float
    probe_headway: float
    accel: float
    decel: float

    def to_json(self) -> dict[str, float]:
        return asdict(self)


def preset_truth(preset: Any, leader_speeds: Sequence[float] = LEADER_SPEEDS) -> PresetTruth:
    """The share-weighted preferences of a CulturePreset's cars (see PresetTruth). The trucks
    have their own overrides and are left out: every probe drives a car."""
    limit = float(preset.road["speed_limit"])
    shares = np.array([d.share for d in preset.drivers], np.float64)
    shares = shares / shares.sum()

    def of(key: str) -> np.ndarray:
        return np.array([float(d.params[key]) for d in preset.drivers], np.float64)

    v0, tau, s0, delta = of("speedFactor") * limit, of("tau"), of("minGap"), of("delta")
    v = np.asarray(leader_speeds, np.float64)[None, :]
    free = v < v0[:, None]  # a leader at or above the desired speed is not followed
    with np.errstate(invalid="ignore", divide="ignore"):
        gap = (s0[:, None] + v * tau[:, None]) / np.sqrt(1.0 - (v / v0[:, None]) ** delta[:, None])
    heads = np.where(free, gap / v, np.nan)
    per_type = np.nanmean(heads, axis=1)
    return PresetTruth(desired_speed=float(shares @ v0), tau=float(shares @ tau),
                       probe_headway=float(shares @ per_type), accel=float(shares @ of("accel")),
                       decel=float(shares @ of("decel")))


def log_statistics(drives: pd.DataFrame) -> dict[str, float | None]:
    """The statistics the preference shifts move, of a drives table (dlirl.sim.drives: the
    logged egos replayed, or a scheme's rollouts; its simulated frames where it marks them):
    ``mean_speed`` (m/s), ``median_time_headway`` (s, over the frames behind a leader),
    ``std_ax`` (m/s²) and ``lane_changes_per_km`` (changes of lane between lanes on the road,
    lane 0 being off it). None where there is no frame to measure it on."""
    if "simulated" in drives.columns:
        drives = drives.loc[drives["simulated"].to_numpy(bool)]
    if drives.empty:
        return {"mean_speed": None, "median_time_headway": None, "std_ax": None,
                "lane_changes_per_km": None}
    rollout = drives["rollout"].to_numpy() if "rollout" in drives.columns else np.zeros(len(drives))
    df = drives.assign(_run=rollout).sort_values(["_run", "recording_id", "track_id", "t"],
                                                 kind="stable")
    key = df[["_run", "recording_id", "track_id"]]
    same = np.zeros(len(df), dtype=bool)
    same[1:] = (key.iloc[1:].to_numpy() == key.iloc[:-1].to_numpy()).all(axis=1)
    x, y = df["x"].to_numpy(np.float64), df["y"].to_numpy(np.float64)
    step = np.zeros(len(df))
    step[1:] = np.hypot(np.diff(x), np.diff(y))
    km = float(step[same].sum()) / 1000.0
    # lane changes: consecutive frames of one run on the road (lane > 0) in different lanes
    lane = df["lane_id"].to_numpy(np.int64)
    on = lane > 0
    run = np.cumsum(~same)  # one id per run
    lr, ll = run[on], lane[on]
    changes = int(((lr[1:] == lr[:-1]) & (ll[1:] != ll[:-1])).sum()) if ll.size > 1 else 0
    thw = (df["thw"].to_numpy(np.float64) if "thw" in df.columns
           else df["gap_front"].to_numpy(np.float64) / df["vx"].to_numpy(np.float64))
    thw = thw[np.isfinite(thw)]
    ax = df["ax"].to_numpy(np.float64)
    ax = ax[np.isfinite(ax)]
    return {"mean_speed": float(df["vx"].mean()),
            "median_time_headway": float(np.median(thw)) if thw.size else None,
            "std_ax": float(ax.std()) if ax.size else None,
            "lane_changes_per_km": changes / km if km > 0 else None}
