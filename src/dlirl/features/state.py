"""Per-frame state values from a world snapshot: the one function that the feature extractor
(all frames of a dataset at once) and the simulator (every step) both call.

CONTRACT (shared by features, simulator and models; docs/profile.md, "Features"):

``World`` holds N vehicles in any number of independent snapshots; vehicles see neighbours
only within the same ``group`` (e.g. one group per recording × frame in feature extraction,
one per ego world in the simulator). ``compute_state(world, schema)`` returns a
``StateFrame`` whose ``values[i]`` are the schema's columns for vehicle i (the per-frame
values i_t; callers stack 4 frames into a window), plus the gap (m, bumper to bumper) and
closing speed (m/s, positive = approaching) per direction of ``DIRECTIONS`` (NaN = no
neighbour). TTC = gap / closing speed where closing speed > 0, TTC_CAP where a neighbour
exists but does not close in, 0 on overlap, TTC_ABSENT (-1) where there is none.

Details of this implementation:

* Neighbours come from ``world.neighbour_ids`` where given (track ids looked up within the
  same group; an id absent from the snapshot counts as no neighbour), otherwise from lanes and
  positions: front/back = nearest vehicle ahead/behind by centre x in the same lane; the left
  lane is ``lane_id - 1`` and the right lane ``lane_id + 1`` (lane 1 = leftmost);
  ``*_front`` = the vehicle of that lane whose rear bumper is the nearest one ahead of the
  ego's front bumper, ``*_back`` = the one whose front bumper is the nearest behind the ego's
  rear bumper, ``*_alongside`` = a vehicle overlapping the ego longitudinally (the nearest by
  centre distance among the two nearest on each side). Vehicles in lane 0 (off the marked
  lanes) neither have nor are position-path neighbours.
* Sensing range: a neighbour whose centre lies more than ``SENSING_RANGE`` metres ahead or
  behind the vehicle's centre counts as none (whichever way it was found). The simulator's
  worlds hold the logged vehicles within this range, so that features, the logs' reference
  drives and the rollouts see the same neighbours.
* Gaps are bumper to bumper: longitudinal for front/back and the four diagonal directions,
  lateral (side to side) for the two alongside directions, with the closing speed along the
  same axis. TTC is capped at TTC_CAP.
* Lane state: ``lane_offset = y - lane_centre_y``, ``dist_left_edge = road_left_y - (y +
  width/2)``, ``dist_right_edge = (y - width/2) - road_right_y`` (negative = over the edge).
* Neighbour values of the driving schemas (``gap_d``, ``rel_speed_d``, ``vx_d``, ``ax_d``,
  ``headway_d``, ``d_valid``; conventions and fill values of an absent neighbour in
  dlirl.features.schema): the same gap and closing speed as the TTCs, the neighbour's vx and
  ax_prev from the world, headway = gap / ego vx.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dlirl.data.dataset import NEIGHBOUR_COLUMNS, DatasetMeta, lane_centres
from dlirl.errors import DataFormatError, SchemaError
from dlirl.features.schema import (
    DIRECTIONS,
    GAP_MAX,
    HEADWAY_MAX,
    SENSING_RANGE,
    TTC_ABSENT,
    TTC_CAP,
    FeatureSchema,
    neighbour_columns,
)

if TYPE_CHECKING:  # pandas is imported where a frame is used (dlirl features: during its read)
    import pandas as pd


@dataclass
class World:
    group: np.ndarray  # int64 [N], snapshot id; neighbours only within a group
    track_id: np.ndarray  # int64 [N]
    x: np.ndarray  # float64 [N], m, centre, along travel
    y: np.ndarray  # float64 [N], m, centre, to the left
    vx: np.ndarray  # float64 [N], m/s
    vy: np.ndarray  # float64 [N], m/s
    ax_prev: np.ndarray  # float64 [N], m/s², action of the previous decision step
    ay_prev: np.ndarray  # float64 [N], m/s²
    length: np.ndarray  # float64 [N], m
    width: np.ndarray  # float64 [N], m
    lane_id: np.ndarray  # int64 [N], 1 = leftmost, 0 = off the lanes
    lane_centre_y: np.ndarray  # float64 [N], m, centre of the vehicle's lane (its y if lane 0)
    road_left_y: np.ndarray  # float64 [N], m, left road edge (first lane boundary)
    road_right_y: np.ndarray  # float64 [N], m, right road edge (last lane boundary)
    neighbour_ids: np.ndarray | None = None  # int64 [N, 8] track ids per direction, 0 = none

    def __len__(self) -> int:
        return int(np.shape(self.x)[0])


@dataclass
class StateFrame:
    values: np.ndarray  # float32 [N, F], schema.columns order
    gaps: np.ndarray  # float32 [N, 8], m, NaN = none
    closing_speeds: np.ndarray  # float32 [N, 8], m/s, NaN = none
    neighbours: np.ndarray  # int64 [N, 8], world row of the neighbour per direction, -1 = none

    def ttc(self) -> np.ndarray:
        """TTC [N, 8] (s) from the gaps and closing speeds, with the module's conventions."""
        return ttc_from_gaps(self.gaps, self.closing_speeds)


# direction index by name
_D = {d: i for i, d in enumerate(DIRECTIONS)}


#: m/s: below this speed a time headway is not defined.
MIN_HEADWAY_SPEED = 1.0


def headway_from_gaps(gap_front: np.ndarray, vx: np.ndarray) -> np.ndarray:
    """Time headway (s): bumper gap to the leader / speed; NaN without a leader (NaN gap) or at
    vx <= MIN_HEADWAY_SPEED."""
    gap, v = np.asarray(gap_front, np.float64), np.asarray(vx, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(v > MIN_HEADWAY_SPEED, gap / v, np.nan)


def state_headway(gap: np.ndarray, vx: np.ndarray) -> np.ndarray:
    """The state's ``headway_d`` (s): the state's gap (clipped to [0, GAP_MAX]) over the ego's
    speed, at most HEADWAY_MAX (also for a stopped ego)."""
    g, v = np.asarray(gap, np.float64), np.asarray(vx, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(v * HEADWAY_MAX > g, g / v, HEADWAY_MAX)


def ttc_from_gaps(gaps: np.ndarray, closing: np.ndarray) -> np.ndarray:
    """TTC (s): gap/closing where closing > 0, TTC_CAP where not closing (and as upper bound),
    0 where the gap is <= 0 (overlap), TTC_ABSENT where the gap is NaN (no neighbour)."""
    gaps = np.asarray(gaps, dtype=np.float64)
    closing = np.asarray(closing, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ttc = np.where(closing > 0, gaps / closing, TTC_CAP)
    ttc = np.minimum(ttc, TTC_CAP)
    ttc = np.where(gaps <= 0, 0.0, ttc)
    return np.where(np.isnan(gaps), TTC_ABSENT, ttc)


def _key(seg: np.ndarray, val: np.ndarray, lo: float, span: float) -> np.ndarray:
    """One float64 sort key for (segment, value) pairs: seg * span + (val - lo).

    Segments are dense non-negative ints and every value lies in [lo, lo + span), so keys of
    different segments never interleave; at 1e6 segments over a 10 km range the key still
    resolves 1e-4 m.
    """
    return seg.astype(np.float64) * span + (val - lo)


class _Index:
    """Items sorted by (segment, value) for searchsorted lookups within a segment."""

    def __init__(self, rows: np.ndarray, seg: np.ndarray, val: np.ndarray, lo: float,
                 span: float) -> None:
        keys = _key(seg, val, lo, span)
        order = np.argsort(keys, kind="stable")
        self.keys = keys[order]
        self.seg = seg[order]
        self.rows = rows[order]
        self.lo, self.span = lo, span

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    def at(self, i: np.ndarray, q_seg: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """Row at sorted position ``i`` where valid and in segment ``q_seg``, else -1."""
        m = len(self)
        if m == 0:
            return np.full(i.shape, -1, dtype=np.int64)
        ic = np.clip(i, 0, m - 1)
        good = ok & (i >= 0) & (i < m) & (self.seg[ic] == q_seg)
        return np.where(good, self.rows[ic], -1)

    def search(self, q_seg: np.ndarray, q_val: np.ndarray, side: str) -> np.ndarray:
        qk = _key(q_seg, q_val, self.lo, self.span)
        return np.searchsorted(self.keys, qk, side=side)  # type: ignore[call-overload]


def _neighbours_from_positions(
    g: np.ndarray, lane: np.ndarray, x: np.ndarray, length: np.ndarray, q: np.ndarray
) -> np.ndarray:
    """Row index [Q, 8] of the neighbours per direction of the query rows ``q``, -1 = none
    (searched among all N vehicles)."""
    n = x.shape[0]
    out = np.full((q.size, 8), -1, dtype=np.int64)
    if n == 0 or q.size == 0:
        return out
    lane_max = int(lane.max(initial=0))
    nl = lane_max + 2  # lanes 0 .. lane_max + 1 per group
    on_lane = lane >= 1
    seg = g * nl + np.clip(lane, 0, lane_max + 1)
    front_b = x + length / 2.0
    rear_b = x - length / 2.0
    lo = float(rear_b.min()) - 1.0
    span = float(front_b.max()) - lo + 2.0
    rows = np.arange(n)

    # same lane: the next and previous vehicle in centre order
    idx = _Index(rows, seg, x, lo, span)
    pos = np.empty(n, dtype=np.int64)
    pos[idx.rows] = np.arange(n)
    pos, q_lane, q_seg0, q_on = pos[q], lane[q], seg[q], on_lane[q]
    q_x, q_front, q_rear = x[q], front_b[q], rear_b[q]
    out[:, _D["front"]] = idx.at(pos + 1, q_seg0, q_on)
    out[:, _D["back"]] = idx.at(pos - 1, q_seg0, q_on)

    # adjacent lanes: only vehicles on the lanes can be found
    cand = rows[on_lane]
    by_rear = _Index(cand, seg[cand], rear_b[cand], lo, span)
    by_front = _Index(cand, seg[cand], front_b[cand], lo, span)
    by_centre = _Index(cand, seg[cand], x[cand], lo, span)
    for side, dl in (("left", -1), ("right", 1)):
        tl = q_lane + dl
        q_ok = q_on & (tl >= 1) & (tl <= lane_max)
        q_seg = g[q] * nl + np.clip(tl, 0, lane_max + 1)
        # *_front: the first rear bumper strictly ahead of the ego's front bumper
        i = by_rear.search(q_seg, q_front, "right")
        out[:, _D[f"{side}_front"]] = by_rear.at(i, q_seg, q_ok)
        # *_back: the last front bumper strictly behind the ego's rear bumper
        i = by_front.search(q_seg, q_rear, "left") - 1
        out[:, _D[f"{side}_back"]] = by_front.at(i, q_seg, q_ok)
        # *_alongside: overlapping the ego, nearest by centre among 2 candidates each side
        i = by_centre.search(q_seg, q_x, "left")
        best = np.full(q.size, -1, dtype=np.int64)
        best_d = np.full(q.size, np.inf)
        for off in (-2, -1, 0, 1):
            r = by_centre.at(i + off, q_seg, q_ok)
            rc = np.maximum(r, 0)
            ok = (r >= 0) & (rear_b[rc] <= q_front) & (front_b[rc] >= q_rear)
            d = np.where(ok, np.abs(x[rc] - q_x), np.inf)
            better = d < best_d
            best = np.where(better, r, best)
            best_d = np.where(better, d, best_d)
        out[:, _D[f"{side}_alongside"]] = best
    return out


def _neighbours_from_ids(g: np.ndarray, track_id: np.ndarray, ids: np.ndarray,
                         q: np.ndarray) -> np.ndarray:
    """Row index [Q, 8] of the vehicles that the query rows ``q`` name in ``ids`` within their
    group, -1 = none."""
    n = track_id.shape[0]
    ids = np.asarray(ids, dtype=np.int64)
    if ids.shape != (n, 8):
        raise SchemaError(f"world.neighbour_ids has shape {ids.shape}, expected ({n}, 8)")
    if n == 0 or q.size == 0:
        return np.full((q.size, 8), -1, dtype=np.int64)
    tids = np.unique(track_id)
    code = np.searchsorted(tids, track_id)
    key = g * tids.size + code
    order = np.argsort(key, kind="stable")
    sk = key[order]
    flat = ids[q].reshape(-1)
    qc = np.searchsorted(tids, flat)
    qcc = np.minimum(qc, tids.size - 1)
    known = (flat != 0) & (tids[qcc] == flat)
    qkey = np.repeat(g[q], 8) * tids.size + qcc
    i = np.searchsorted(sk, qkey)
    ic = np.minimum(i, n - 1)
    found = known & (i < n) & (sk[ic] == qkey)
    return np.where(found, order[ic], -1).reshape(q.size, 8)


def neighbour_rows(world: World, rows: np.ndarray | None = None, *,
                   sensing_range: float | None = SENSING_RANGE) -> np.ndarray:
    """Row index [Q, 8] of the neighbour per direction of DIRECTIONS (-1 = none) of the
    vehicles ``rows`` (default: all), searched among all vehicles of their group; one whose
    centre is more than ``sensing_range`` m away along x is none (None = no limit)."""
    group = np.asarray(world.group, dtype=np.int64)
    q = np.arange(group.size) if rows is None else np.asarray(rows, dtype=np.int64)
    lo = int(group.min(initial=0))
    if group.size and int(group.max()) - lo <= 4 * group.size:  # already compact: no sort
        g = group - lo
    else:
        g = np.unique(group, return_inverse=True)[1].astype(np.int64).reshape(-1)
    x = np.asarray(world.x, dtype=np.float64)
    if world.neighbour_ids is not None:
        nb = _neighbours_from_ids(g, np.asarray(world.track_id, dtype=np.int64),
                                  world.neighbour_ids, q)
    else:
        nb = _neighbours_from_positions(g, np.asarray(world.lane_id, dtype=np.int64), x,
                                        np.asarray(world.length, dtype=np.float64), q)
    if sensing_range is not None and nb.size:
        far = np.abs(x[np.maximum(nb, 0)] - x[q][:, None]) > sensing_range
        nb = np.where(far, -1, nb)
    return nb


def gaps_and_closing(world: World, nb: np.ndarray, rows: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Bumper-to-bumper gap (m) and closing speed (m/s) [Q, 8] of the vehicles ``rows``
    (default: all) to their neighbours ``nb`` (from ``neighbour_rows(world, rows)``)."""
    x, y = np.asarray(world.x, np.float64), np.asarray(world.y, np.float64)
    vx, vy = np.asarray(world.vx, np.float64), np.asarray(world.vy, np.float64)
    half_l = np.asarray(world.length, np.float64) / 2.0
    half_w = np.asarray(world.width, np.float64) / 2.0
    q = slice(None) if rows is None else np.asarray(rows, dtype=np.int64)
    ex, ey, evx, evy, ehl, ehw = x[q], y[q], vx[q], vy[q], half_l[q], half_w[q]
    present = nb >= 0
    j = np.where(present, nb, 0)
    n = nb.shape[0]
    gaps = np.full((n, 8), np.nan)
    closing = np.full((n, 8), np.nan)
    if n == 0:
        return gaps, closing
    for d, k in _D.items():  # 8 directions, each one gather
        jk = j[:, k]
        if d.endswith("front"):  # neighbour's rear bumper minus ego's front; ego faster closes
            gk = (x[jk] - half_l[jk]) - (ex + ehl)
            ck = evx - vx[jk]
        elif d.endswith("back"):
            gk = (ex - ehl) - (x[jk] + half_l[jk])
            ck = vx[jk] - evx
        elif d == "left_alongside":  # side to side, laterally
            gk = (y[jk] - half_w[jk]) - (ey + ehw)
            ck = evy - vy[jk]
        else:
            gk = (ey - ehw) - (y[jk] + half_w[jk])
            ck = vy[jk] - evy
        pk = present[:, k]
        gaps[:, k] = np.where(pk, gk, np.nan)
        closing[:, k] = np.where(pk, ck, np.nan)
    return gaps, closing


#: m/s: below this relative speed an axis term of the paper's TTC is TTC_CAP.
PAPER_TTC_EPS_DV = 1e-3


def paper_ttc(world: World, nb: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    """The paper's averaged TTC [Q] of the vehicles ``rows`` (default: all) with neighbours
    ``nb`` (from ``neighbour_rows``): per present neighbour, centre distance over absolute
    relative speed on each axis (each capped at TTC_CAP), summed over the two axes, averaged
    over the neighbours; NaN without any."""
    x, y = np.asarray(world.x, np.float64), np.asarray(world.y, np.float64)
    vx, vy = np.asarray(world.vx, np.float64), np.asarray(world.vy, np.float64)
    q = np.arange(nb.shape[0]) if rows is None else np.asarray(rows, dtype=np.int64)
    i, k = np.nonzero(nb >= 0)
    ego, nbr = q[i], nb[i, k]

    def term(p: np.ndarray, v: np.ndarray) -> np.ndarray:
        d = np.abs(p[nbr] - p[ego])
        dv = np.abs(v[nbr] - v[ego])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(dv > PAPER_TTC_EPS_DV, d / dv, TTC_CAP)
        return np.minimum(t, TTC_CAP)

    n = nb.shape[0]
    tot = np.bincount(i, weights=term(x, vx) + term(y, vy), minlength=n)
    n_present = np.bincount(i, minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n_present > 0, tot / np.maximum(n_present, 1), np.nan)


def compute_state(world: World, schema: FeatureSchema, rows: np.ndarray | None = None
                  ) -> StateFrame:
    """State values of the vehicles ``rows`` of ``world`` (default: every vehicle), their
    neighbours searched among all vehicles of their group. Vectorised: no Python loop over
    vehicles. The simulator asks only for its egos' rows."""
    nb = neighbour_rows(world, rows)
    gaps, closing = gaps_and_closing(world, nb, rows)
    ttc = ttc_from_gaps(gaps, closing)
    n = nb.shape[0]
    q = slice(None) if rows is None else np.asarray(rows, dtype=np.int64)

    def col(a: np.ndarray) -> np.ndarray:
        return np.asarray(a, np.float64)[q]

    cols: dict[str, np.ndarray] = {
        "vx": col(world.vx), "vy": col(world.vy),
        "ax_prev": col(world.ax_prev), "ay_prev": col(world.ay_prev),
    }
    for d, k in _D.items():
        cols[f"ttc_{d}"] = ttc[:, k]
    y = col(world.y)
    half_w = col(world.width) / 2.0
    lazy = {
        "lane_offset": lambda: y - col(world.lane_centre_y),
        "dist_left_edge": lambda: col(world.road_left_y) - (y + half_w),
        "dist_right_edge": lambda: (y - half_w) - col(world.road_right_y),
    }
    wanted = set(schema.columns)
    for d, k in _D.items():  # 8 directions, only those the schema asks for
        if wanted.intersection(neighbour_columns(d)):
            cols.update(_neighbour_values(world, d, nb[:, k], gaps[:, k], closing[:, k],
                                          cols["vx"]))
    values = np.empty((n, schema.n_features), dtype=np.float32)
    for i, c in enumerate(schema.columns):
        if c in cols:
            values[:, i] = cols[c]
        elif c in lazy:
            values[:, i] = lazy[c]()
        else:
            raise SchemaError(f"unknown state column {c!r} in the feature schema")
    return StateFrame(values=values, gaps=gaps.astype(np.float32),
                      closing_speeds=closing.astype(np.float32), neighbours=nb)


def _neighbour_values(world: World, d: str, nb: np.ndarray, gap: np.ndarray,
                      closing: np.ndarray, ego_vx: np.ndarray) -> dict[str, np.ndarray]:
    """The neighbour columns of direction ``d`` (neighbour rows ``nb``, -1 = none), with the
    fill values of an absent neighbour (dlirl.features.schema)."""
    present = nb >= 0
    j = np.where(present, nb, 0)
    g = np.where(present, np.clip(np.nan_to_num(gap), 0.0, GAP_MAX), GAP_MAX)
    return {
        f"gap_{d}": g,
        f"rel_speed_{d}": np.where(present, np.nan_to_num(closing), 0.0),
        f"vx_{d}": np.where(present, np.asarray(world.vx, np.float64)[j], ego_vx),
        f"ax_{d}": np.where(present, np.asarray(world.ax_prev, np.float64)[j], 0.0),
        f"headway_{d}": state_headway(g, ego_vx),
        f"{d}_valid": present.astype(np.float64),
    }


def world_from_rows(
    df: pd.DataFrame,
    meta: DatasetMeta,
    *,
    group: np.ndarray | Sequence[str] | None = None,
    use_neighbour_ids: bool = True,
    recording_codes: tuple[np.ndarray, Sequence[str]] | None = None,
) -> World:
    """A World from canonical rows (one vehicle per row).

    ``group``: an int array, column names whose distinct combinations are the snapshots, or
    None for (recording_id, frame). ``ax_prev``/``ay_prev`` come from the columns of those
    names where present (resampled rows), else from ``ax``/``ay``. Lane centres and road edges
    come from ``meta.recordings[rid].lane_boundaries``; a recording without boundaries gets
    the vehicle's own y as lane centre and its sides as road edges. Neighbour ids come from
    NEIGHBOUR_COLUMNS when all are present and ``use_neighbour_ids``. ``recording_codes``
    (codes per row, names) saves factorising recording_id again where the caller has them.
    """
    import pandas as pd

    if recording_codes is None:
        codes, names = pd.factorize(df["recording_id"])
    else:
        codes, names = recording_codes  # type: ignore[assignment]
    rec_codes = np.asarray(codes, dtype=np.int64)
    rec_names = [str(r) for r in names]
    if group is None:  # one snapshot per (recording, frame)
        frame = df["frame"].to_numpy(np.int64)
        f0 = int(frame.min(initial=0))
        g = rec_codes * (int(frame.max(initial=0)) - f0 + 1) + (frame - f0)
    elif isinstance(group, np.ndarray):
        g = group.astype(np.int64)
    else:
        g = df.groupby(list(group), sort=False, observed=True).ngroup().to_numpy(np.int64)
    y = df["y"].to_numpy(np.float64)
    width = df["width"].to_numpy(np.float64)
    lane = df["lane_id"].to_numpy(np.int64)
    centre = y.copy()
    left = y + width / 2.0
    right = y - width / 2.0
    for code, rid in enumerate(rec_names):  # a loop over recordings, not vehicles
        if rid not in meta.recordings:
            raise DataFormatError(f"recording {rid!r} has no entry in meta.json",
                                  column="recording_id")
        bounds = meta.recordings[rid].lane_boundaries
        if len(bounds) < 2:
            continue
        b = np.asarray(bounds, dtype=np.float64)
        sel = rec_codes == code
        c = lane_centres(bounds)
        ln = lane[sel]
        inside = (ln >= 1) & (ln <= c.size)
        centre[sel] = np.where(inside, c[np.clip(ln - 1, 0, c.size - 1)], y[sel])
        left[sel] = b[0]
        right[sel] = b[-1]
    nb_ids = None
    if use_neighbour_ids and all(c in df.columns for c in NEIGHBOUR_COLUMNS):
        nb_ids = df[list(NEIGHBOUR_COLUMNS)].to_numpy(np.int64)
    ax_col = "ax_prev" if "ax_prev" in df.columns else "ax"
    ay_col = "ay_prev" if "ay_prev" in df.columns else "ay"
    return World(
        group=g, track_id=df["track_id"].to_numpy(np.int64), x=df["x"].to_numpy(np.float64),
        y=y, vx=df["vx"].to_numpy(np.float64), vy=df["vy"].to_numpy(np.float64),
        ax_prev=df[ax_col].to_numpy(np.float64), ay_prev=df[ay_col].to_numpy(np.float64),
        length=df["length"].to_numpy(np.float64), width=width, lane_id=lane,
        lane_centre_y=centre, road_left_y=left, road_right_y=right, neighbour_ids=nb_ids,
    )
