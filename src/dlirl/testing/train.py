"""Hand-built samples and datasets for the training tests:
IDM-like drivers whose cultures differ only in desired speed (a preference), with the same
lane keeping."""

from __future__ import annotations

import numpy as np
import pandas as pd

from dlirl.data.dataset import Dataset, RecordingMeta
from dlirl.features.samples import Samples
from dlirl.features.schema import DIRECTIONS, FeatureSchema
from dlirl.testing import canonical


def idm_samples(desired_speed: float, n_vehicles: int, steps: int, seed: int,
                schema: FeatureSchema | None = None, recording: str = "toy") -> Samples:
    """Vehicles following a leader with IDM (a=1.5, b=2, T=1.2 s, s0=2 m) at 5 Hz.

    Leaders drive at a varying speed; the ego's action is the IDM acceleration towards
    ``desired_speed`` plus noise; laterally it steers back to the lane centre (ay = -0.8 offset
    - 1.2 vy). Each step's state is i_t; the action a_t is what moves t to t+1.
    """
    schema = schema or FeatureSchema.make()
    rng = np.random.default_rng(seed)
    dt = schema.dt
    n, total = n_vehicles, steps + 5
    v = rng.uniform(15, 35, n)
    gap = rng.uniform(20, 80, n)
    lead_v = rng.uniform(18, 34, n)
    has_lead = rng.random(n) < 0.7
    off = rng.uniform(-0.5, 0.5, n)
    vy = np.zeros(n)
    ax_prev = np.zeros(n)
    ay_prev = np.zeros(n)
    F = schema.n_features
    frames = np.zeros((total, n, F), np.float32)
    acts = np.zeros((total, n, 2), np.float32)
    for t in range(total):
        closing = v - lead_v
        ttc = np.where(closing > 0, gap / np.maximum(closing, 1e-6), 100.0)
        st = np.full((n, F), -1.0)
        st[:, schema.index("vx")] = v
        st[:, schema.index("vy")] = vy
        st[:, schema.index("ax_prev")] = ax_prev
        st[:, schema.index("ay_prev")] = ay_prev
        st[:, schema.index("ttc_front")] = np.where(has_lead, np.minimum(ttc, 100.0), -1.0)
        if schema.lane_state:
            st[:, schema.index("lane_offset")] = off
            st[:, schema.index("dist_left_edge")] = 5.25 - off
            st[:, schema.index("dist_right_edge")] = 5.25 + off
        frames[t] = st
        s_star = 2.0 + v * 1.2 + v * closing / (2 * np.sqrt(1.5 * 2.0))
        inter = np.where(has_lead, (np.maximum(s_star, 2.0) / np.maximum(gap, 1.0)) ** 2, 0.0)
        ax = 1.5 * (1 - (v / desired_speed) ** 4 - inter) + rng.normal(0, 0.1, n)
        ax = np.clip(ax, -5, 3)
        ay = np.clip(-0.8 * off - 1.2 * vy + rng.normal(0, 0.05, n), -1.5, 1.5)
        acts[t, :, 0], acts[t, :, 1] = ax, ay
        gap = np.clip(gap + (lead_v - v) * dt, 3.0, 150.0)
        v = np.maximum(v + ax * dt, 0.0)
        vy = vy + ay * dt
        off = off + vy * dt
        lead_v = np.clip(lead_v + rng.normal(0, 0.3, n), 15, 36)
        ax_prev, ay_prev = ax, ay
    W = schema.window
    ts = np.arange(W - 1, total - 1)  # decision steps with a full window and a next state
    win = np.stack([frames[ts - W + 1 + k] for k in range(W)], axis=2)  # [T', n, W, F]
    nwin = np.stack([frames[ts - W + 2 + k] for k in range(W)], axis=2)
    m = len(ts)
    states = win.transpose(1, 0, 2, 3).reshape(n * m, W, F)
    next_states = nwin.transpose(1, 0, 2, 3).reshape(n * m, W, F)
    actions = acts[ts].transpose(1, 0, 2).reshape(n * m, 2)
    next_actions = acts[ts + 1].transpose(1, 0, 2).reshape(n * m, 2)
    has_next = np.tile(ts < ts[-1], n)
    track = np.repeat(np.arange(1, n + 1), m)
    gaps = np.full((n * m, len(DIRECTIONS)), np.nan, np.float32)
    return Samples(schema=schema, states=states, actions=actions, next_states=next_states,
                   next_actions=next_actions, has_next=has_next, gaps=gaps,
                   closing_speeds=gaps.copy(), recording_id=np.full(n * m, recording),
                   track_id=track.astype(np.int64), frame=np.tile(ts * 5, n).astype(np.int64),
                   t=np.tile(ts * dt, n).astype(np.float64))


def split_by_vehicle(s: Samples, val_share: float, seed: int) -> tuple[Samples, Samples]:
    keys = s.vehicle_keys()
    uniq = np.unique(keys)
    rng = np.random.default_rng(seed)
    val = set(rng.choice(uniq, max(1, int(len(uniq) * val_share)), replace=False))
    mask = np.isin(keys, list(val))
    return s.select(~mask), s.select(mask)


def toy_dataset(n_vehicles: int, seconds: float, seed: int, desired_speed: float = 30.0,
                culture: str = "toy") -> Dataset:
    """A canonical dataset at 5 Hz: free-road IDM drivers (desired speed ± 2 m/s) on a 3-lane
    road, 150 m apart along x, centred in their lanes with a small lateral sway."""
    rng = np.random.default_rng(seed)
    n_frames = int(seconds * 5)
    dt = 0.2
    v = rng.uniform(18, 34, n_vehicles)
    v0 = desired_speed + rng.uniform(-2, 2, n_vehicles)
    x = np.arange(n_vehicles) * 150.0
    lane = 1 + np.arange(n_vehicles) % 3
    rows = []
    t_sway = rng.uniform(0, 6, n_vehicles)
    for f in range(n_frames):
        ax = 1.5 * (1 - (v / v0) ** 4) + rng.normal(0, 0.05, n_vehicles)
        y = -3.5 * lane + 1.75 + 0.3 * np.sin(0.5 * (f * dt + t_sway))
        vy = 0.15 * np.cos(0.5 * (f * dt + t_sway))
        rows.append(pd.DataFrame({
            "recording_id": "r1", "track_id": np.arange(1, n_vehicles + 1), "frame": f,
            "t": f * dt, "x": x, "y": y, "vx": v, "vy": vy, "ax": ax,
            "ay": -0.075 * np.sin(0.5 * (f * dt + t_sway)), "length": 4.5, "width": 1.8,
            "lane_id": lane, "vehicle_class": "car"}))
        x = x + v * dt + 0.5 * ax * dt * dt
        v = v + ax * dt
    return canonical(pd.concat(rows, ignore_index=True), {
        "r1": RecordingMeta(frame_rate=5.0, lane_boundaries=(0.0, -3.5, -7.0, -10.5),
                            road_length=float(x.max() + 500))}, culture=culture)
