"""The resampled log in flat arrays, indexed for the simulator's per-step gathers.

Rows are kept in canonical order (recording, track, frame). Every (recording, decision frame)
is a *slot*; a *segment* is a run of one vehicle's rows on consecutive slots. A second order
(by slot, then x) lets one ``searchsorted`` per step find, for every ego at once, the logged
vehicles of its recording at its frame within a range of its x.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from dlirl.data.dataset import DatasetMeta
from dlirl.features.resample import decimation
from dlirl.features.state import world_from_rows


@dataclass
class LogIndex:
    meta: DatasetMeta
    rate_hz: float
    rec_names: list[str]
    rec_slot0: np.ndarray  # int64 [R], first slot of each recording
    # per row, canonical order
    rec: np.ndarray  # int64 recording code
    track_id: np.ndarray
    slot: np.ndarray  # int64
    seg: np.ndarray  # int64 segment of the row
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    ax_prev: np.ndarray
    ay_prev: np.ndarray
    action: np.ndarray  # float64 [N, 2], the log's a_t, NaN at a segment's last row
    length: np.ndarray
    width: np.ndarray
    lane_id: np.ndarray
    lane_centre_y: np.ndarray
    road_left_y: np.ndarray
    road_right_y: np.ndarray
    vehicle_class: np.ndarray  # object
    # per segment
    seg_row0: np.ndarray
    seg_n: np.ndarray
    seg_slot0: np.ndarray
    seg_v0: np.ndarray  # highest logged speed, the IDM desired speed
    # per recording
    rec_bounds: np.ndarray  # float64 [R, M] lane boundaries, NaN padded
    rec_nb: np.ndarray  # int64 [R] number of boundaries
    rec_x_end: np.ndarray  # float64 [R] end of the observed road (x_start + road_length)
    # frame order (slot, x)
    f_rows: np.ndarray  # row of each frame-ordered position
    f_slot: np.ndarray
    f_key: np.ndarray  # slot * span + (x - x_lo)
    x_lo: float
    span: float

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @classmethod
    def build(cls, rows: pd.DataFrame, meta: DatasetMeta, rate_hz: float) -> LogIndex:
        """Index decision-rate rows (canonical columns plus ax_prev, ay_prev, action_ax,
        action_ay, as ``dlirl.features.resample.resample`` returns them)."""
        df = rows.sort_values(["recording_id", "track_id", "frame"], kind="stable").reset_index(drop=True)
        codes, names = pd.factorize(df["recording_id"].to_numpy(), sort=True)
        rec = np.asarray(codes, dtype=np.int64)
        rec_names = [str(r) for r in names]
        # slot = decision step on the recording's own grid (resample keeps every k-th native
        # frame counted from the recording's first), offset so recordings never share slots
        frame = df["frame"].to_numpy(np.int64)
        ks = np.array([decimation(meta.recordings[r].frame_rate, rate_hz, recording=r)
                       for r in rec_names], dtype=np.int64)
        f0 = pd.Series(frame).groupby(rec).transform("min").to_numpy(np.int64)
        step = (frame - f0) // ks[rec]
        n_steps = pd.Series(step).groupby(rec).max().to_numpy(np.int64) + 1
        rec_slot0 = np.concatenate([[0], np.cumsum(n_steps)[:-1]]).astype(np.int64)
        slot = rec_slot0[rec] + step
        track = df["track_id"].to_numpy(np.int64)
        n = len(df)
        new_seg = np.ones(n, dtype=bool)
        if n > 1:
            new_seg[1:] = (rec[1:] != rec[:-1]) | (track[1:] != track[:-1]) | (np.diff(slot) != 1)
        seg = np.cumsum(new_seg) - 1
        seg_row0 = np.flatnonzero(new_seg)
        seg_n = np.diff(np.append(seg_row0, n))
        vx = df["vx"].to_numpy(np.float64)
        vy = df["vy"].to_numpy(np.float64)
        action = np.stack([df["action_ax"].to_numpy(np.float64),
                           df["action_ay"].to_numpy(np.float64)], axis=1)
        action[seg_row0 + seg_n - 1] = np.nan  # a segment's last row has no next frame
        world = world_from_rows(df, meta, group=np.zeros(n, dtype=np.int64), use_neighbour_ids=False)
        m = max((len(meta.recordings[r].lane_boundaries) for r in rec_names), default=0)
        bounds = np.full((len(rec_names), max(m, 1)), np.nan)
        nb = np.zeros(len(rec_names), dtype=np.int64)
        x_end = np.zeros(len(rec_names))
        for i, r in enumerate(rec_names):  # loop over recordings, not vehicles
            rm = meta.recordings[r]
            b = np.asarray(rm.lane_boundaries, dtype=np.float64)
            bounds[i, : b.size] = b
            nb[i] = b.size
            x_end[i] = rm.x_start + rm.road_length
        x = df["x"].to_numpy(np.float64)
        order = np.lexsort((x, slot))
        x_lo = float(x.min()) - 1e4
        span = float(x.max()) - x_lo + 2e4  # room for range queries beyond either end
        return cls(
            meta=meta, rate_hz=rate_hz, rec_names=rec_names, rec_slot0=rec_slot0, rec=rec, track_id=track, slot=slot,
            seg=seg, t=df["t"].to_numpy(np.float64), x=x, y=df["y"].to_numpy(np.float64),
            vx=vx, vy=vy, ax_prev=df["ax_prev"].to_numpy(np.float64),
            ay_prev=df["ay_prev"].to_numpy(np.float64), action=action,
            length=df["length"].to_numpy(np.float64), width=df["width"].to_numpy(np.float64),
            lane_id=df["lane_id"].to_numpy(np.int64), lane_centre_y=world.lane_centre_y,
            road_left_y=world.road_left_y, road_right_y=world.road_right_y,
            vehicle_class=df["vehicle_class"].to_numpy(object),
            seg_row0=seg_row0, seg_n=seg_n, seg_slot0=slot[seg_row0],
            seg_v0=np.maximum.reduceat(np.hypot(vx, vy), seg_row0) if n else np.zeros(0),
            rec_bounds=bounds, rec_nb=nb, rec_x_end=x_end,
            f_rows=order, f_slot=slot[order], f_key=slot[order] * span + (x[order] - x_lo),
            x_lo=x_lo, span=span,
        )

    def vehicle_segments(self, min_frames: int) -> pd.DataFrame:
        """The longest segment of each vehicle with at least ``min_frames`` rows:
        recording_id, track_id, seg, n_frames."""
        segs = pd.DataFrame({
            "rec": self.rec[self.seg_row0], "track_id": self.track_id[self.seg_row0],
            "seg": np.arange(self.seg_n.size), "n_frames": self.seg_n,
        })
        segs = segs[segs["n_frames"] >= min_frames]
        segs = segs.sort_values(["rec", "track_id", "n_frames", "seg"],
                                ascending=[True, True, False, True], kind="stable")
        segs = segs.drop_duplicates(["rec", "track_id"], keep="first")
        segs.insert(0, "recording_id", np.asarray(self.rec_names, dtype=object)[segs["rec"].to_numpy()])
        return segs.drop(columns="rec").reset_index(drop=True)
