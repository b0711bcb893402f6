"""The batched log-replay simulator.

Every ego replaces one logged vehicle. It starts from the vehicle's first W decision frames
(the policy's window; the ego is at its logged place there) and drives from frame W-1 to the
end of its log, or until it passes the end of the observed road. Egos live in independent
worlds: the world of ego k at step j holds the ego, the logged vehicles of its recording at
its frame within ``world_range`` metres of its x (default: the sensing range of the features,
``dlirl.features.state.SENSING_RANGE``, widened by half the longest vehicle so that a long
vehicle's bumper is found exactly as the features find it; its own log excluded; vehicles two
or more lanes away are left out, as they can be neither a neighbour nor touching) and, with
``agents="idm"``, its reactive followers (see dlirl.sim.idm). One ``compute_state`` call per step covers all
worlds (group = ego) and one ``policy.act`` call all egos.

Integration is semi-implicit Euler at dt = 1 / decision rate on both axes, v += a·dt then
x += v·dt, which reproduces the resampled log exactly when the actions are the log's
a_t = (v_{t+1} - v_t) / dt. The ego's motion is kept physically possible (``MotionLimits``,
docs/simulator.md "Motion limits"): each action is held within the action box and a jerk limit
of the previous action, and braking never takes the speed below 0. A policy with
``clip_exempt = True`` (the replay reference) is not clipped, only counted. Every clipped
action is counted per ego. NaN or infinite actions are an error. IDM followers clip their
braking at ``IDMParams.max_decel`` and their speed at 0.

Per ego the simulator records: collisions (axis-aligned box overlap with any vehicle of its
world at a simulated frame; every (frame, partner) event is kept), off-road (the ego's centre
beyond the outermost lane boundary, i.e. more than half its box over the road edge, lane 0),
lane changes (changes between two non-zero lane ids), distance driven (path length) and the
divergence from its log (ADE: mean, FDE: final position error over the simulated frames).
Egos are not stopped by a collision or by leaving the road; they drive on to the end.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from dlirl.data.dataset import Dataset, DatasetMeta, RecordingMeta
from dlirl.errors import ConfigError, DataFormatError, SchemaError
from dlirl.features.resample import resample
from dlirl.features.schema import DIRECTIONS, KNOWN_COLUMNS, LANE_STATE, FeatureSchema
from dlirl.features.state import (
    SENSING_RANGE,
    World,
    compute_state,
    headway_from_gaps,
    paper_ttc,
    ttc_from_gaps,
)
from dlirl.io import atomic_dir, write_json
from dlirl.models.policy import Observation, Policy
from dlirl.sim.idm import IDMParams, idm_accel
from dlirl.sim.log import LogIndex
from dlirl.sim.references import LogAware

Agents = Literal["log", "idm"]

#: Columns added to the rollout rows beside the canonical ones: the car-following facts of
#: the drives table (gap_front: bumper gap to the leader, m; dv_front: ego speed minus leader
#: speed, m/s; thw: gap_front / vx, s; NaN without a leader in sensing range, thw also NaN
#: below dlirl.features.state.MIN_HEADWAY_SPEED), the TTC per direction (-1 = none) and the paper's averaged TTC
#: (dlirl.features.state.paper_ttc; NaN without neighbours).
TTC_COLUMNS: tuple[str, ...] = tuple(f"ttc_{d}" for d in DIRECTIONS)
FOLLOWING_COLUMNS: tuple[str, ...] = ("gap_front", "dv_front", "thw")
ROLLOUT_EXTRA_COLUMNS: tuple[str, ...] = ("rollout", "simulated", *FOLLOWING_COLUMNS,
                                          *TTC_COLUMNS, "ttc_paper")

#: m ahead and behind the ego: the features' sensing range, so that an ego sees the neighbours
#: its training samples saw.
DEFAULT_WORLD_RANGE = SENSING_RANGE

#: The action box (ax, ay) in m/s², shared by the simulator's limits and the gymnasium env.
ACTION_LOW: tuple[float, float] = (-8.0, -3.0)
ACTION_HIGH: tuple[float, float] = (5.0, 3.0)
#: m/s³ per axis: hard human braking builds up at about this rate (docs/simulator.md).
JERK_MAX = 10.0
#: An action that moved by more than this (m/s²) when limited counts as clipped.
CLIP_TOL = 1e-9


@dataclass(frozen=True)
class MotionLimits:
    """What an ego's action may be: within [low, high] (ax, ay) m/s², within ``jerk_max``·dt of
    the previous action per axis, and never braking below zero speed."""

    low: tuple[float, float] = ACTION_LOW
    high: tuple[float, float] = ACTION_HIGH
    jerk_max: float = JERK_MAX

    def apply(self, act: np.ndarray, prev: np.ndarray, vx: np.ndarray, dt: float) -> np.ndarray:
        """The limited actions [B, 2] for requested ``act``, previous actions ``prev`` [B, 2] and
        speeds ``vx`` [B]. The box wins over the jerk band (a previous action outside the box
        is pulled back in), and the speed floor over both: an ego about to stop gets exactly
        the braking that stops it."""
        step = self.jerk_max * dt
        out = np.clip(act, prev - step, prev + step)
        out = np.clip(out, self.low, self.high)
        out[:, 0] = np.maximum(out[:, 0], -vx / dt)
        return out

    def to_json(self) -> dict[str, Any]:
        return {"low": list(self.low), "high": list(self.high), "jerk_max": self.jerk_max}


def check_schema(schema: FeatureSchema, dataset: Dataset) -> None:
    """Raise SchemaError unless the simulator can build ``schema``'s states from ``dataset``."""
    unknown = [c for c in schema.columns if c not in KNOWN_COLUMNS]
    if unknown:
        raise SchemaError(f"feature schema of the model has state columns the simulator cannot "
                          f"build: {unknown}")
    if schema.window < 1 or schema.decision_rate_hz <= 0:
        raise SchemaError(f"feature schema of the model has window {schema.window} and decision "
                          f"rate {schema.decision_rate_hz} Hz")
    needs_lanes = any(c in LANE_STATE for c in schema.columns)
    for rid, rm in dataset.meta.recordings.items():
        ratio = rm.frame_rate / schema.decision_rate_hz
        if ratio < 1 - 1e-9 or abs(ratio - round(ratio)) > 1e-6:
            raise SchemaError(f"feature schema of the model does not match the dataset: decision "
                              f"rate {schema.decision_rate_hz} Hz does not divide recording "
                              f"{rid!r}'s frame rate {rm.frame_rate} Hz")
        if needs_lanes and rm.n_lanes < 1:
            raise SchemaError(f"feature schema of the model does not match the dataset: it needs "
                              f"lane-state values but recording {rid!r} has no lane boundaries")


@dataclass
class _Frames:
    """Per-frame records of one observation step (egos ``ego`` at frame ``j``)."""

    ego: np.ndarray
    j: int
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    lane: np.ndarray
    ttc: np.ndarray  # float32 [B, 8]
    gap_front: np.ndarray  # float32 [B], NaN = no leader in sensing range
    dv_front: np.ndarray  # float32 [B], ego vx - leader vx
    ttc_paper: np.ndarray  # float64 [B], the paper's averaged TTC, NaN = no neighbour
    action: np.ndarray  # float64 [B, 2], NaN until the step fills it


class BatchSim:
    """A batch of egos stepping together; ``simulate`` and the gymnasium env drive it.

    Use: ``warmup()`` (the first W logged frames), then while ``alive.any()``:
    ``observation()`` -> actions for the alive egos in index order -> ``step(actions)``.
    """

    def __init__(self, log: LogIndex, segs: np.ndarray, schema: FeatureSchema, *,
                 agents: Agents = "log", idm: IDMParams | None = None,
                 world_range: float | None = DEFAULT_WORLD_RANGE,
                 limits: MotionLimits | None = None, clip_exempt: bool = False,
                 record_states: bool = False) -> None:
        self.log, self.schema = log, schema
        self.limits = limits if limits is not None else MotionLimits()
        self.clip_exempt = clip_exempt  # count the actions the limits would change, apply them raw
        self.dt = schema.dt
        self.idm = idm if idm is not None else IDMParams()
        self.world_range = world_range
        # the query reaches half the longest vehicle further: a long vehicle whose centre is
        # just out of range can still be the nearest bumper, which the sensing rule then drops
        self.reach = (None if world_range is None
                      else world_range + float(log.length.max(initial=0.0)) / 2.0)
        segs = np.asarray(segs, dtype=np.int64)
        b = segs.size
        self.segs = segs
        self.n = log.seg_n[segs]
        self.row0 = log.seg_row0[segs]
        self.slot0 = log.seg_slot0[segs]
        self.rec = log.rec[self.row0]
        self.track = log.track_id[self.row0]
        self.length = log.length[self.row0].copy()
        self.width = log.width[self.row0].copy()
        self.x_end = log.rec_x_end[self.rec]
        self.bounds = log.rec_bounds[self.rec]
        self.nbounds = log.rec_nb[self.rec]
        self.has_road = self.nbounds >= 2
        self.j = 0
        self.alive = np.ones(b, dtype=bool)
        r = self.row0
        self.x, self.y = log.x[r].copy(), log.y[r].copy()
        self.vx, self.vy = log.vx[r].copy(), log.vy[r].copy()
        self.ax_prev, self.ay_prev = log.ax_prev[r].copy(), log.ay_prev[r].copy()
        w, f = schema.window, schema.n_features
        self.window = np.zeros((b, w, f), dtype=np.float32)
        self.gaps = np.full((b, 8), np.nan, dtype=np.float32)
        self.closing = np.full((b, 8), np.nan, dtype=np.float32)
        self.lane = np.zeros(b, dtype=np.int64)
        self.last_lane = np.zeros(b, dtype=np.int64)
        # metrics
        self.steps = np.zeros(b, dtype=np.int64)
        self.distance = np.zeros(b)
        self.err_sum = np.zeros(b)
        self.fde = np.full(b, np.nan)
        self.collision_t = np.full(b, np.nan)
        self.collision_with = np.full(b, -1, dtype=np.int64)
        # First collision with a vehicle ahead of the ego (the ego ran into it), as opposed to
        # a logged follower that cannot react running into the ego (log replay's artefact).
        self.collision_ahead = np.zeros(b, dtype=bool)
        self.collision_frames = np.zeros(b, dtype=np.int64)
        self.offroad_t = np.full(b, np.nan)
        self.offroad_frames = np.zeros(b, dtype=np.int64)
        self.lane_changes = np.zeros(b, dtype=np.int64)
        self.clipped = np.zeros(b, dtype=np.int64)  # actions the motion limits changed
        self.end_reason = np.full(b, "", dtype=object)
        self.last_collided = np.zeros(b, dtype=bool)  # collided at the latest observed frame
        self.last_offroad = np.zeros(b, dtype=bool)
        # reactive followers (agents="idm"): per ego up to M logged segments driven by IDM
        self.agents = agents
        m = self.idm.max_followers if agents == "idm" else 0
        self.fol_seg = np.full((b, m), -1, dtype=np.int64)
        self.fol_x = np.zeros((b, m))
        self.fol_vx = np.zeros((b, m))
        self.fol_axp = np.zeros((b, m))
        self.fol_v0 = np.zeros((b, m))
        self.fol_gap = np.full((b, m), np.nan)
        self.fol_close = np.full((b, m), np.nan)
        self.followers_captured = np.zeros(b, dtype=np.int64)
        self.frames: list[_Frames] = []
        # (egos, j, what they observed) per decision, where the caller wants the states
        self.observed: list[tuple[np.ndarray, int, Observation]] | None = (
            [] if record_states else None)
        self.events: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # ego, t, partner

    # ------------------------------------------------------------------ lanes
    def _lanes(self, a: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, ...]:
        """Lane id, lane centre, left and right road edge of egos ``a`` at lateral ``y``
        (the rule of dlirl.data.dataset.assign_lanes, vectorised over recordings)."""
        bounds, nb = self.bounds[a], self.nbounds[a]
        with np.errstate(invalid="ignore"):
            count = (bounds > y[:, None]).sum(axis=1)  # NaN padding never counts
        lane = np.where((count >= 1) & (count <= nb - 1), count, 0).astype(np.int64)
        cols = bounds.shape[1]
        bl = np.take_along_axis(bounds, np.clip(lane - 1, 0, cols - 1)[:, None], 1)[:, 0]
        br = np.take_along_axis(bounds, np.clip(lane, 0, cols - 1)[:, None], 1)[:, 0]
        centre = np.where(lane > 0, (bl + br) / 2.0, y)
        hw = self.width[a] / 2.0
        has = self.has_road[a]
        left = np.where(has, bounds[:, 0], y + hw)
        right_b = np.take_along_axis(bounds, np.clip(nb - 1, 0, cols - 1)[:, None], 1)[:, 0]
        right = np.where(has, right_b, y - hw)
        return lane, centre, left, right

    # ---------------------------------------------------------- observation
    def _followers(self, a: np.ndarray, slot: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Drop followers whose log has ended, compact the slots; return (ego position in a,
        slot column, logged row) of the live followers of egos ``a``."""
        log = self.log
        fs = self.fol_seg[a]
        fsc = np.maximum(fs, 0)
        off = slot[:, None] - log.seg_slot0[fsc]
        valid = (fs >= 0) & (off >= 0) & (off < log.seg_n[fsc])
        order = np.argsort(~valid, axis=1, kind="stable")  # live ones first
        for arr in (self.fol_seg, self.fol_x, self.fol_vx, self.fol_axp, self.fol_v0,
                    self.fol_gap, self.fol_close):
            arr[a] = np.take_along_axis(arr[a], order, 1)
        valid = np.take_along_axis(valid, order, 1)
        off = np.take_along_axis(off, order, 1)
        self.fol_seg[a] = np.where(valid, self.fol_seg[a], -1)
        fg, fm = np.nonzero(valid)
        frow = log.seg_row0[self.fol_seg[a][fg, fm]] + off[fg, fm]
        return fg, fm, frow

    def _neighbours(self, a: np.ndarray, slot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ego position in a, logged row) of the logged vehicles in each ego's world."""
        log = self.log
        if self.reach is None:
            lo = np.searchsorted(log.f_slot, slot, side="left")
            hi = np.searchsorted(log.f_slot, slot, side="right")
        else:
            base = slot * log.span - log.x_lo
            lo = np.searchsorted(log.f_key, base + (self.x[a] - self.reach), side="left")
            hi = np.searchsorted(log.f_key, base + (self.x[a] + self.reach), side="right")
        counts = hi - lo
        grp = np.repeat(np.arange(a.size), counts)
        starts = np.cumsum(counts) - counts
        pos = np.arange(grp.size) - np.repeat(starts - lo, counts)
        rows = log.f_rows[pos]
        keep = log.track_id[rows] != self.track[a][grp]  # the ego replaces its own log
        # two or more lanes away a vehicle can neither be a neighbour nor touch the ego's box
        # (a whole lane lies between them); off the lanes (lane 0) the ego keeps everyone
        ego_lane = self.lane[a][grp]
        keep &= (np.abs(log.lane_id[rows] - ego_lane) <= 1) | (ego_lane == 0) | (log.lane_id[rows] == 0)
        if self.fol_seg.shape[1]:
            keep &= ~(log.seg[rows][:, None] == self.fol_seg[a][grp]).any(axis=1)
        return grp[keep], rows[keep]

    def observe(self) -> None:
        """Build every alive ego's world at frame j, compute states, record metrics."""
        log, j = self.log, self.j
        a = np.flatnonzero(self.alive)
        ba = a.size
        if ba == 0:
            return
        slot = self.slot0[a] + j
        lane, centre, left, right = self._lanes(a, self.y[a])
        self.lane[a] = lane
        fg, fm, frow = self._followers(a, slot)
        ng, nrow = self._neighbours(a, slot)
        fe = a[fg]
        cat = np.concatenate
        world = World(
            group=cat([np.arange(ba), fg, ng]),
            track_id=cat([self.track[a], log.track_id[frow], log.track_id[nrow]]),
            x=cat([self.x[a], self.fol_x[fe, fm], log.x[nrow]]),
            y=cat([self.y[a], log.y[frow], log.y[nrow]]),
            vx=cat([self.vx[a], self.fol_vx[fe, fm], log.vx[nrow]]),
            vy=cat([self.vy[a], log.vy[frow], log.vy[nrow]]),
            ax_prev=cat([self.ax_prev[a], self.fol_axp[fe, fm], log.ax_prev[nrow]]),
            ay_prev=cat([self.ay_prev[a], log.ay_prev[frow], log.ay_prev[nrow]]),
            length=cat([self.length[a], log.length[frow], log.length[nrow]]),
            width=cat([self.width[a], log.width[frow], log.width[nrow]]),
            lane_id=cat([lane, log.lane_id[frow], log.lane_id[nrow]]),
            lane_centre_y=cat([centre, log.lane_centre_y[frow], log.lane_centre_y[nrow]]),
            road_left_y=cat([left, log.road_left_y[frow], log.road_left_y[nrow]]),
            road_right_y=cat([right, log.road_right_y[frow], log.road_right_y[nrow]]),
        )
        # Only the egos' (and their IDM followers') states are needed; reactive followers'
        # capture also reads the logged vehicles' gaps, so then every row is computed.
        rows = None if self.fol_seg.shape[1] else np.arange(ba)
        sf = compute_state(world, self.schema, rows)
        self.window[a] = np.concatenate([self.window[a][:, 1:], sf.values[:ba, None]], axis=1)
        self.gaps[a] = sf.gaps[:ba]
        self.closing[a] = sf.closing_speeds[:ba]
        nf = fg.size
        if nf:
            self.fol_gap[fe, fm] = sf.gaps[ba:ba + nf, 0]
            self.fol_close[fe, fm] = sf.closing_speeds[ba:ba + nf, 0]
        t = log.t[self.row0[a] + j]
        w = self.schema.window
        if j >= w:  # a simulated frame
            self._metrics(a, j, t, world, lane, ba)
        changed = (lane != 0) & (self.last_lane[a] != 0) & (lane != self.last_lane[a])
        if j >= w:
            self.lane_changes[a] += changed
        self.last_lane[a] = np.where(lane != 0, lane, self.last_lane[a])
        if self.fol_seg.shape[1] and j >= w - 1:
            self._capture(a, world, sf.gaps, sf.closing_speeds, ba + nf, ng, nrow, lane)
        action = np.full((ba, 2), np.nan)
        if j < w - 1:  # history frames: the ego follows its log
            action = log.action[self.row0[a] + j].copy()
        ttc = ttc_from_gaps(sf.gaps[:ba], sf.closing_speeds[:ba]).astype(np.float32)
        self.frames.append(_Frames(ego=a, j=j, x=self.x[a].copy(), y=self.y[a].copy(),
                                   vx=self.vx[a].copy(), vy=self.vy[a].copy(), lane=lane,
                                   ttc=ttc, gap_front=sf.gaps[:ba, 0].copy(),
                                   dv_front=sf.closing_speeds[:ba, 0].copy(),
                                   ttc_paper=paper_ttc(world, sf.neighbours[:ba], np.arange(ba)),
                                   action=action))
        final = a[j >= self.n[a] - 1]
        self.alive[final] = False
        self.end_reason[final] = "log_end"

    def _metrics(self, a: np.ndarray, j: int, t: np.ndarray, world: World, lane: np.ndarray,
                 ba: int) -> None:
        log = self.log
        self.steps[a] += 1
        lr = self.row0[a] + j
        err = np.hypot(self.x[a] - log.x[lr], self.y[a] - log.y[lr])
        self.err_sum[a] += err
        self.fde[a] = err
        og = world.group[ba:]
        hit = (np.abs(world.x[ba:] - self.x[a][og]) < (world.length[ba:] + self.length[a][og]) / 2) & (
            np.abs(world.y[ba:] - self.y[a][og]) < (world.width[ba:] + self.width[a][og]) / 2)
        hg = og[hit]
        self.last_collided[a] = False
        if hg.size:
            partners = world.track_id[ba:][hit]
            self.events.append((a[hg], t[hg], partners))
            first_g, first_i = np.unique(hg, return_index=True)
            e = a[first_g]
            new = np.isnan(self.collision_t[e])
            self.collision_t[e[new]] = t[first_g][new]
            self.collision_with[e[new]] = partners[first_i][new]
            ahead = world.x[ba:][hit][first_i] > self.x[e]
            self.collision_ahead[e[new]] = ahead[new]
            self.collision_frames[e] += 1
            self.last_collided[e] = True
        off = self.has_road[a] & (lane == 0)
        self.last_offroad[a] = off
        eo = a[off]
        self.offroad_frames[eo] += 1
        first = eo[np.isnan(self.offroad_t[eo])]
        self.offroad_t[first] = log.t[self.row0[first] + j]

    def _capture(self, a: np.ndarray, world: World, gaps: np.ndarray, closing: np.ndarray,
                 nb0: int, ng: np.ndarray, nrow: np.ndarray, lane: np.ndarray) -> None:
        """Logged vehicles behind an ego in its lane, within capture range, become IDM followers."""
        log, p = self.log, self.idm
        xe = self.x[a][ng]
        xn = log.x[nrow]
        cand = (lane[ng] != 0) & (log.lane_id[nrow] == lane[ng]) & (xn < xe) & (xe - xn <= p.capture_range)
        ci = np.flatnonzero(cand)
        if ci.size == 0:
            return
        order = np.lexsort((-xn[ci], ng[ci]))  # per ego, nearest first
        ci = ci[order]
        g = ng[ci]
        rank = np.arange(g.size) - np.searchsorted(g, g, side="left")
        count = (self.fol_seg[a] >= 0).sum(axis=1)
        pos = count[g] + rank
        ok = pos < self.fol_seg.shape[1]
        ci, g, pos = ci[ok], g[ok], pos[ok]
        e, r = a[g], nrow[ci]
        self.fol_seg[e, pos] = log.seg[r]
        self.fol_x[e, pos] = log.x[r]
        self.fol_vx[e, pos] = log.vx[r]
        self.fol_axp[e, pos] = log.ax_prev[r]
        self.fol_v0[e, pos] = log.seg_v0[log.seg[r]]
        self.fol_gap[e, pos] = gaps[nb0 + ci, 0]
        self.fol_close[e, pos] = closing[nb0 + ci, 0]
        np.add.at(self.followers_captured, e, 1)

    # ------------------------------------------------------------- stepping
    def warmup(self) -> None:
        """Observe the first W frames with every ego at its logged place."""
        log = self.log
        for j in range(self.schema.window):
            self.j = j
            r = self.row0 + j
            self.x, self.y = log.x[r].copy(), log.y[r].copy()
            self.vx, self.vy = log.vx[r].copy(), log.vy[r].copy()
            self.ax_prev, self.ay_prev = log.ax_prev[r].copy(), log.ay_prev[r].copy()
            self.observe()

    def acting(self) -> np.ndarray:
        """Indices of the egos that act at this step (the alive ones, ascending)."""
        return np.flatnonzero(self.alive)

    def observation(self) -> Observation:
        a = self.acting()
        obs = Observation(states=self.window[a], gaps=self.gaps[a], closing_speeds=self.closing[a])
        if self.observed is not None:  # fancy indexing made copies: nothing to copy again
            self.observed.append((a, self.j, obs))
        return obs

    def log_actions(self) -> np.ndarray:
        """The log's actions [B_alive, 2] at the current frame (for the replay reference)."""
        return self.log.action[self.row0[self.acting()] + self.j]

    def step(self, actions: np.ndarray) -> None:
        """Apply ``actions`` [B_alive, 2] (ax, ay) to the alive egos, move, observe."""
        a = self.acting()
        act = np.asarray(actions, dtype=np.float64)
        if act.shape != (a.size, 2):
            raise ValueError(f"policy returned actions of shape {act.shape}, expected ({a.size}, 2)")
        if not np.isfinite(act).all():
            raise ValueError("policy returned NaN or infinite actions")
        dt = self.dt
        prev = np.stack([self.ax_prev[a], self.ay_prev[a]], axis=1)
        limited = self.limits.apply(act, prev, self.vx[a], dt)
        clipped: np.ndarray = np.any(np.abs(limited - act) > CLIP_TOL, axis=1)
        if not self.clip_exempt:
            act = limited
        last = self.frames[-1]
        last.action[np.searchsorted(last.ego, a)] = act
        if self.fol_seg.shape[1]:
            fs = self.fol_seg[a]
            live = fs >= 0
            v = self.fol_vx[a]
            acc = idm_accel(v, self.fol_v0[a], self.fol_gap[a], self.fol_close[a], self.idm)
            v_new = np.maximum(v + acc * dt, 0.0)  # followers do not reverse
            self.fol_axp[a] = np.where(live, (v_new - v) / dt, self.fol_axp[a])
            self.fol_vx[a] = np.where(live, v_new, v)
            self.fol_x[a] = np.where(live, self.fol_x[a] + v_new * dt, self.fol_x[a])
        vx = self.vx[a] + act[:, 0] * dt
        if not self.clip_exempt:
            vx = np.maximum(vx, 0.0)  # v + (-v/dt)·dt may round to -1e-16
        vy = self.vy[a] + act[:, 1] * dt
        x = self.x[a] + vx * dt
        y = self.y[a] + vy * dt
        beyond = x > self.x_end[a] + 1e-6  # past the observed road: no traffic to drive in
        stay = ~beyond
        self.alive[a[beyond]] = False
        self.end_reason[a[beyond]] = "road_end"
        s = a[stay]
        self.clipped[s] += clipped[stay]  # counted like ``steps``: the actions that moved the ego
        self.distance[s] += np.hypot(x[stay] - self.x[s], y[stay] - self.y[s])
        self.x[s], self.y[s], self.vx[s], self.vy[s] = x[stay], y[stay], vx[stay], vy[stay]
        self.ax_prev[s], self.ay_prev[s] = act[stay, 0], act[stay, 1]
        self.j += 1
        self.observe()

    # -------------------------------------------------------------- results
    def rows(self) -> dict[str, np.ndarray]:
        """Recorded frames of every ego, sorted by (ego, j): ego, j, x, y, vx, vy, ax, ay,
        lane, ttc [.., 8], gap_front, dv_front, ttc_paper; ax/ay = the action taken at that frame (the previous one at an
        ego's final frame, which takes none)."""
        fr = self.frames
        ego = np.concatenate([f.ego for f in fr])
        j = np.concatenate([np.full(f.ego.size, f.j, dtype=np.int64) for f in fr])
        order = np.lexsort((j, ego))
        out = {"ego": ego[order], "j": j[order]}
        for k in ("x", "y", "vx", "vy", "lane", "ttc", "gap_front", "dv_front", "ttc_paper",
                  "action"):
            out[k] = np.concatenate([getattr(f, k) for f in fr])[order]
        act = out.pop("action")
        miss = np.flatnonzero(np.isnan(act[:, 0]))
        act[miss] = act[miss - 1]  # an ego's final frame: never its first (>= W + 1 frames)
        out["ax"], out["ay"] = act[:, 0], act[:, 1]
        return out


# ----------------------------------------------------------------- results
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


def _vehicle_key_set(vehicles: Iterable[Any]) -> set[tuple[str, int]]:
    out = set()
    for v in vehicles:
        if isinstance(v, str):
            rec, _, track = v.rpartition("/")
            try:
                out.add((rec, int(track)))
            except ValueError:
                raise ConfigError(f"vehicle key {v!r} is not 'recording/track'") from None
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
    wanted = _vehicle_key_set(egos)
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


def clip_exempt(policy: Any) -> bool:
    """Whether the motion limits count ``policy``'s actions without changing them: its
    ``clip_exempt`` attribute, by default True for a policy fed the log (the replay reference
    drives the logged actions as they are)."""
    return bool(getattr(policy, "clip_exempt", isinstance(policy, LogAware)))


def simulate(
    policy: Policy,
    dataset: Dataset,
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
    """Drive egos with ``policy`` in the logged traffic of ``dataset`` (closed loop).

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
    check_schema(schema, dataset)
    t_start = time.perf_counter()
    rate = schema.decision_rate_hz
    log = LogIndex.build(resample(dataset, rate), dataset.meta, rate)
    w = schema.window
    cands = log.vehicle_segments(w + 1)
    if vehicles is not None:
        cands = cands[_isin(cands, _vehicle_key_set(vehicles))].reset_index(drop=True)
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
    return _assemble(parts, log, dataset.meta, schema, rollout, segs, rollouts, wall,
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
        steps = np.maximum(sim.steps, 1)
        erec = names[sim.rec]
        egos_tab.append(pd.DataFrame({
            "rollout": rollout[idx], "recording_id": erec, "track_id": sim.track,
            "start_t": log.t[sim.row0], "log_frames": sim.n, "steps": sim.steps,
            "duration_s": sim.steps * schema.dt, "distance_m": sim.distance,
            "ade_m": np.where(sim.steps > 0, sim.err_sum / steps, np.nan), "fde_m": sim.fde,
            "collided": ~np.isnan(sim.collision_t), "collision_t": sim.collision_t,
            "collision_with": sim.collision_with, "collision_frames": sim.collision_frames,
            "collision_ahead": sim.collision_ahead,
            "offroad": ~np.isnan(sim.offroad_t), "offroad_t": sim.offroad_t,
            "offroad_frames": sim.offroad_frames, "lane_changes": sim.lane_changes,
            "clipped_actions": sim.clipped,
            "idm_followers": sim.followers_captured, "end_reason": sim.end_reason.astype(str),
        }))
        for ev_e, ev_t, ev_p in sim.events:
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
    totals = _json_safe(_totals(per_ego, rollouts, info))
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


def _totals(per_ego: pd.DataFrame, rollouts: int, info: dict[str, Any]) -> dict[str, Any]:
    n = len(per_ego)
    steps = int(per_ego["steps"].sum())
    km = float(per_ego["distance_m"].sum() / 1000.0)
    coll = int(per_ego["collided"].sum())
    off = int(per_ego["offroad"].sum())
    sim_ok = per_ego["steps"] > 0
    return {
        "egos": n // rollouts, "egos_skipped": int(info["egos_skipped"]),
        "rollouts": rollouts, "ego_runs": n, "ego_steps": steps,
        "ego_km": km, "ego_hours": float(per_ego["duration_s"].sum()) / 3600.0,
        "collisions": coll, "collision_rate": coll / n if n else 0.0,
        # ego ran into a vehicle ahead of it: the share a reactive world would not excuse
        "at_fault_collision_rate": float(per_ego["collision_ahead"].mean()) if n else 0.0,
        "collisions_per_100km": 100.0 * coll / km if km > 0 else None,
        "offroad": off, "offroad_rate": off / n if n else 0.0,
        "lane_change_share": float((per_ego["lane_changes"] > 0).mean()) if n else 0.0,
        "lane_changes_per_km": float(per_ego["lane_changes"].sum() / km) if km > 0 else None,
        "clipped_actions": int(per_ego["clipped_actions"].sum()),
        "clipped_share": float(per_ego["clipped_actions"].sum() / steps) if steps else 0.0,
        "ade_mean": float(per_ego.loc[sim_ok, "ade_m"].mean()) if sim_ok.any() else None,
        "fde_mean": float(per_ego.loc[sim_ok, "fde_m"].mean()) if sim_ok.any() else None,
        "agents": info["agents"], "stochastic": bool(info["stochastic"]),
    }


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
