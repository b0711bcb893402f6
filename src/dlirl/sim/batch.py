"""Batched state and stepping of the log-replay simulator: ``BatchSim``, driven by
``simulate`` (dlirl.sim.rollout) and the gymnasium env.

Every ego replaces one logged vehicle. It starts from the vehicle's first W decision frames
(the policy's window; the ego is at its logged place there) and drives from frame W-1 to the
end of its log, or until it passes the end of the observed road. Egos live in independent
worlds: the world of ego k at step j holds the ego, the logged vehicles of its recording at
its frame within ``world_range`` metres of its x (default: the sensing range of the features,
``dlirl.features.state.SENSING_RANGE``, widened by half the longest vehicle so that a long
vehicle's bumper is found exactly as the features find it; its own log excluded; vehicles two
or more lanes away are left out, as they can be neither a neighbour nor touching) and, with
``agents="idm"``, its reactive followers (dlirl.sim.followers). One ``compute_state`` call per
step covers all worlds (group = ego) and one ``policy.act`` call all egos.

Integration is semi-implicit Euler at dt = 1 / decision rate on both axes, v += a·dt then
x += v·dt, which reproduces the resampled log exactly when the actions are the log's
a_t = (v_{t+1} - v_t) / dt. The ego's motion is kept physically possible (``MotionLimits``,
docs/simulator.md "Motion limits"): each action is held within the action box and a jerk limit
of the previous action, and braking never takes the speed below 0. A policy with
``clip_exempt = True`` (the replay reference) is not clipped, only counted. Every clipped
action is counted per ego. NaN or infinite actions are an error. IDM followers clip their
braking at ``IDMParams.max_decel`` and their speed at 0. What is recorded per ego:
dlirl.sim.events.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from dlirl.data.dataset import Dataset
from dlirl.errors import SchemaError
from dlirl.features.schema import KNOWN_COLUMNS, LANE_STATE, FeatureSchema
from dlirl.features.state import SENSING_RANGE, World, compute_state, paper_ttc, ttc_from_gaps
from dlirl.models.policy import Observation
from dlirl.sim.events import EgoMetrics
from dlirl.sim.followers import Followers, neighbours
from dlirl.sim.idm import IDMParams
from dlirl.sim.log import LogIndex

Agents = Literal["log", "idm"]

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
    What each ego did is in ``metrics`` (dlirl.sim.events), its followers in ``followers``.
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
        self.end_reason = np.full(b, "", dtype=object)
        r = self.row0
        self.x, self.y = log.x[r].copy(), log.y[r].copy()
        self.vx, self.vy = log.vx[r].copy(), log.vy[r].copy()
        self.ax_prev, self.ay_prev = log.ax_prev[r].copy(), log.ay_prev[r].copy()
        w, f = schema.window, schema.n_features
        self.window = np.zeros((b, w, f), dtype=np.float32)
        self.gaps = np.full((b, 8), np.nan, dtype=np.float32)
        self.closing = np.full((b, 8), np.nan, dtype=np.float32)
        self.lane = np.zeros(b, dtype=np.int64)
        self.metrics = EgoMetrics(b)
        self.agents = agents
        self.followers = Followers(log, b, idm if idm is not None else IDMParams(),
                                   enabled=agents == "idm")
        self.frames: list[_Frames] = []
        # (egos, j, what they observed) per decision, where the caller wants the states
        self.observed: list[tuple[np.ndarray, int, Observation]] | None = (
            [] if record_states else None)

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
    def observe(self) -> None:
        """Build every alive ego's world at frame j, compute states, record metrics."""
        log, j, fol = self.log, self.j, self.followers
        a = np.flatnonzero(self.alive)
        ba = a.size
        if ba == 0:
            return
        slot = self.slot0[a] + j
        lane, centre, left, right = self._lanes(a, self.y[a])
        self.lane[a] = lane
        fg, fm, frow = fol.live(a, slot)
        ng, nrow = neighbours(log, slot, self.x[a], self.reach, self.track[a], lane, fol.seg[a])
        fe = a[fg]
        cat = np.concatenate
        world = World(
            group=cat([np.arange(ba), fg, ng]),
            track_id=cat([self.track[a], log.track_id[frow], log.track_id[nrow]]),
            x=cat([self.x[a], fol.x[fe, fm], log.x[nrow]]),
            y=cat([self.y[a], log.y[frow], log.y[nrow]]),
            vx=cat([self.vx[a], fol.vx[fe, fm], log.vx[nrow]]),
            vy=cat([self.vy[a], log.vy[frow], log.vy[nrow]]),
            ax_prev=cat([self.ax_prev[a], fol.axp[fe, fm], log.ax_prev[nrow]]),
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
        rows = None if fol.enabled else np.arange(ba)
        sf = compute_state(world, self.schema, rows)
        self.window[a] = np.concatenate([self.window[a][:, 1:], sf.values[:ba, None]], axis=1)
        self.gaps[a] = sf.gaps[:ba]
        self.closing[a] = sf.closing_speeds[:ba]
        nf = fg.size
        if nf:
            fol.sensed(fe, fm, sf.gaps[ba:ba + nf], sf.closing_speeds[ba:ba + nf])
        w = self.schema.window
        if j >= w:  # a simulated frame
            lr = self.row0[a] + j
            self.metrics.frame(a, log.t[lr], world, ba, log.x[lr], log.y[lr],
                               self.has_road[a] & (lane == 0))
        self.metrics.lanes(a, lane, simulated=j >= w)
        if fol.enabled and j >= w - 1:
            fol.capture(a, self.x[a], lane, sf.gaps, sf.closing_speeds, ba + nf, ng, nrow)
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
        if self.followers.enabled:
            self.followers.drive(a, dt)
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
        self.metrics.drove(s, np.hypot(x[stay] - self.x[s], y[stay] - self.y[s]), clipped[stay])
        self.x[s], self.y[s], self.vx[s], self.vy[s] = x[stay], y[stay], vx[stay], vy[stay]
        self.ax_prev[s], self.ay_prev[s] = act[stay, 0], act[stay, 1]
        self.j += 1
        self.observe()

    # -------------------------------------------------------------- results
    def rows(self) -> dict[str, np.ndarray]:
        """Recorded frames of every ego, sorted by (ego, j): ego, j, x, y, vx, vy, ax, ay,
        lane, ttc [.., 8], gap_front, dv_front, ttc_paper; ax/ay = the action taken at that
        frame (the previous one at an ego's final frame, which takes none)."""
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
