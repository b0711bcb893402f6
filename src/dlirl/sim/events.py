"""What the simulator records per ego, and the totals over egos (docs/simulator.md "What it
measures").

Per ego: collisions (axis-aligned box overlap with any vehicle of its world at a simulated
frame; every (frame, partner) event is kept), off-road (the ego's centre beyond the outermost
lane boundary, i.e. more than half its box over the road edge, lane 0), lane changes (changes
between two non-zero lane ids), distance driven (path length), the actions the motion limits
changed, and the divergence from its log (ADE: mean, FDE: final position error over the
simulated frames). Egos are not stopped by a collision or by leaving the road; they drive on
to the end.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from dlirl.features.state import World


class EgoMetrics:
    """The per-ego records of ``b`` egos, filled frame by frame by dlirl.sim.batch.BatchSim."""

    def __init__(self, b: int) -> None:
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
        self.last_lane = np.zeros(b, dtype=np.int64)  # the latest non-zero lane
        self.clipped = np.zeros(b, dtype=np.int64)  # actions the motion limits changed
        self.last_collided = np.zeros(b, dtype=bool)  # collided at the latest observed frame
        self.last_offroad = np.zeros(b, dtype=bool)
        self.events: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # ego, t, partner

    def frame(self, a: np.ndarray, t: np.ndarray, world: World, ba: int, logged_x: np.ndarray,
              logged_y: np.ndarray, offroad: np.ndarray) -> None:
        """One simulated frame of egos ``a`` at log times ``t``: the egos are the first ``ba``
        vehicles of ``world`` (the vehicles of ego g's world have group g), ``logged_x`` /
        ``logged_y`` their logged positions, ``offroad`` whether each is off the road."""
        self.steps[a] += 1
        x, y = world.x[:ba], world.y[:ba]
        err = np.hypot(x - logged_x, y - logged_y)
        self.err_sum[a] += err
        self.fde[a] = err
        og = world.group[ba:]
        hit = (np.abs(world.x[ba:] - x[og]) < (world.length[ba:] + world.length[:ba][og]) / 2) & (
            np.abs(world.y[ba:] - y[og]) < (world.width[ba:] + world.width[:ba][og]) / 2)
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
            ahead = world.x[ba:][hit][first_i] > x[first_g]
            self.collision_ahead[e[new]] = ahead[new]
            self.collision_frames[e] += 1
            self.last_collided[e] = True
        self.last_offroad[a] = offroad
        eo = a[offroad]
        self.offroad_frames[eo] += 1
        first = np.isnan(self.offroad_t[eo])
        self.offroad_t[eo[first]] = t[offroad][first]

    def lanes(self, a: np.ndarray, lane: np.ndarray, simulated: bool) -> None:
        """Egos ``a`` are in ``lane`` (0 = off the lanes); a change counts at a simulated frame."""
        last = self.last_lane[a]
        if simulated:
            self.lane_changes[a] += (lane != 0) & (last != 0) & (lane != last)
        self.last_lane[a] = np.where(lane != 0, lane, last)

    def drove(self, s: np.ndarray, distance: np.ndarray, clipped: np.ndarray) -> None:
        """Egos ``s`` moved ``distance`` m by an action that the limits changed (``clipped``)."""
        self.clipped[s] += clipped  # counted like ``steps``: the actions that moved the ego
        self.distance[s] += distance

    def columns(self, dt: float) -> dict[str, np.ndarray]:
        """The per-ego table's metric columns (docs/simulator.md), decision step ``dt`` s."""
        steps = np.maximum(self.steps, 1)
        return {
            "steps": self.steps, "duration_s": self.steps * dt, "distance_m": self.distance,
            "ade_m": np.where(self.steps > 0, self.err_sum / steps, np.nan), "fde_m": self.fde,
            "collided": ~np.isnan(self.collision_t), "collision_t": self.collision_t,
            "collision_with": self.collision_with, "collision_frames": self.collision_frames,
            "collision_ahead": self.collision_ahead,
            "offroad": ~np.isnan(self.offroad_t), "offroad_t": self.offroad_t,
            "offroad_frames": self.offroad_frames, "lane_changes": self.lane_changes,
            "clipped_actions": self.clipped,
        }


def run_totals(per_ego: pd.DataFrame, rollouts: int, info: dict[str, Any]) -> dict[str, Any]:
    """The totals of a run over its per-ego table (``rollouts`` runs per ego); ``info`` gives
    egos_skipped, agents and stochastic."""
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
