"""Who is in an ego's world: its logged neighbours and, with ``agents="idm"``, its reactive
followers (the rule in dlirl.sim.idm, docs/simulator.md "How it drives").

``neighbours`` finds the logged vehicles of each ego's world at its frame; ``Followers`` holds
the logged vehicles that stopped replaying their longitudinal log to follow the ego with IDM:
per ego up to ``IDMParams.max_followers`` slots, filled nearest first, kept until the
follower's log ends.
"""

from __future__ import annotations

import numpy as np

from dlirl.sim.idm import IDMParams, idm_accel
from dlirl.sim.log import LogIndex


def neighbours(log: LogIndex, slot: np.ndarray, x: np.ndarray, reach: float | None,
               track: np.ndarray, lane: np.ndarray,
               followers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ego position, logged row) of the logged vehicles in the worlds of egos at log slots
    ``slot``, positions ``x``, own tracks ``track``, lanes ``lane`` (one entry per ego):
    within ``reach`` m along x (None = all), the ego's own log and its followers' segments
    ``followers`` [B, M] (-1 = free slot) left out."""
    if reach is None:
        lo = np.searchsorted(log.f_slot, slot, side="left")
        hi = np.searchsorted(log.f_slot, slot, side="right")
    else:
        base = slot * log.span - log.x_lo
        lo = np.searchsorted(log.f_key, base + (x - reach), side="left")
        hi = np.searchsorted(log.f_key, base + (x + reach), side="right")
    counts = hi - lo
    grp = np.repeat(np.arange(slot.size), counts)
    starts = np.cumsum(counts) - counts
    pos = np.arange(grp.size) - np.repeat(starts - lo, counts)
    rows = log.f_rows[pos]
    keep = log.track_id[rows] != track[grp]  # the ego replaces its own log
    # two or more lanes away a vehicle can neither be a neighbour nor touch the ego's box
    # (a whole lane lies between them); off the lanes (lane 0) the ego keeps everyone
    ego_lane = lane[grp]
    keep &= (np.abs(log.lane_id[rows] - ego_lane) <= 1) | (ego_lane == 0) | (log.lane_id[rows] == 0)
    if followers.shape[1]:
        keep &= ~(log.seg[rows][:, None] == followers[grp]).any(axis=1)
    return grp[keep], rows[keep]


class Followers:
    """The IDM followers of ``b`` egos, slot arrays [B, M] (M = 0 unless ``enabled``): logged
    segment (-1 = free slot), x, vx, previous ax, desired speed v0 (the segment's highest
    logged speed), gap to and closing speed on its leader; ``captured`` counts per ego."""

    def __init__(self, log: LogIndex, b: int, params: IDMParams, enabled: bool) -> None:
        self.log, self.params = log, params
        m = params.max_followers if enabled else 0
        self.seg = np.full((b, m), -1, dtype=np.int64)
        self.x = np.zeros((b, m))
        self.vx = np.zeros((b, m))
        self.axp = np.zeros((b, m))
        self.v0 = np.zeros((b, m))
        self.gap = np.full((b, m), np.nan)
        self.close = np.full((b, m), np.nan)
        self.captured = np.zeros(b, dtype=np.int64)

    @property
    def enabled(self) -> bool:
        return self.seg.shape[1] > 0

    def live(self, a: np.ndarray, slot: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Drop followers whose log has ended, compact the slots; return (ego position in a,
        slot column, logged row) of the live followers of egos ``a`` at log slots ``slot``."""
        log = self.log
        fs = self.seg[a]
        fsc = np.maximum(fs, 0)
        off = slot[:, None] - log.seg_slot0[fsc]
        valid = (fs >= 0) & (off >= 0) & (off < log.seg_n[fsc])
        order = np.argsort(~valid, axis=1, kind="stable")  # live ones first
        for arr in (self.seg, self.x, self.vx, self.axp, self.v0, self.gap, self.close):
            arr[a] = np.take_along_axis(arr[a], order, 1)
        valid = np.take_along_axis(valid, order, 1)
        off = np.take_along_axis(off, order, 1)
        self.seg[a] = np.where(valid, self.seg[a], -1)
        fg, fm = np.nonzero(valid)
        frow = log.seg_row0[self.seg[a][fg, fm]] + off[fg, fm]
        return fg, fm, frow

    def sensed(self, e: np.ndarray, m: np.ndarray, gaps: np.ndarray, closing: np.ndarray) -> None:
        """The gap to and closing speed on the leader (``compute_state``'s front direction) of
        the followers in slots (e, m)."""
        self.gap[e, m] = gaps[:, 0]
        self.close[e, m] = closing[:, 0]

    def capture(self, a: np.ndarray, x_ego: np.ndarray, lane: np.ndarray, gaps: np.ndarray,
                closing: np.ndarray, nb0: int, ng: np.ndarray, nrow: np.ndarray) -> None:
        """Logged vehicles behind an ego in its lane, within capture range, become IDM
        followers. ``x_ego``, ``lane``: of egos ``a``; ``ng``, ``nrow``: their logged neighbours
        (ego position, row), whose states are rows ``nb0`` on of ``gaps`` / ``closing``."""
        log, p = self.log, self.params
        xe = x_ego[ng]
        xn = log.x[nrow]
        cand = (lane[ng] != 0) & (log.lane_id[nrow] == lane[ng]) & (xn < xe) & (xe - xn <= p.capture_range)
        ci = np.flatnonzero(cand)
        if ci.size == 0:
            return
        order = np.lexsort((-xn[ci], ng[ci]))  # per ego, nearest first
        ci = ci[order]
        g = ng[ci]
        rank = np.arange(g.size) - np.searchsorted(g, g, side="left")
        count = (self.seg[a] >= 0).sum(axis=1)
        pos = count[g] + rank
        ok = pos < self.seg.shape[1]
        ci, g, pos = ci[ok], g[ok], pos[ok]
        e, r = a[g], nrow[ci]
        self.seg[e, pos] = log.seg[r]
        self.x[e, pos] = log.x[r]
        self.vx[e, pos] = log.vx[r]
        self.axp[e, pos] = log.ax_prev[r]
        self.v0[e, pos] = log.seg_v0[log.seg[r]]
        self.gap[e, pos] = gaps[nb0 + ci, 0]
        self.close[e, pos] = closing[nb0 + ci, 0]
        np.add.at(self.captured, e, 1)

    def drive(self, a: np.ndarray, dt: float) -> None:
        """One IDM step of the followers of egos ``a`` (semi-implicit Euler, as the egos)."""
        live = self.seg[a] >= 0
        v = self.vx[a]
        acc = idm_accel(v, self.v0[a], self.gap[a], self.close[a], self.params)
        v_new = np.maximum(v + acc * dt, 0.0)  # followers do not reverse
        self.axp[a] = np.where(live, (v_new - v) / dt, self.axp[a])
        self.vx[a] = np.where(live, v_new, v)
        self.x[a] = np.where(live, self.x[a] + v_new * dt, self.x[a])
