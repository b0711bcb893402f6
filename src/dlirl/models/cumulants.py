"""The 12 readable cumulants of the ``state`` mode: Φ(s, a) as fixed terms of the observed next frame.

With c = the last frame of ``states`` (time t) and n = the last frame of ``next_states`` (t+1,
whose ax_prev/ay_prev are the action a_t), the terms are, in order:

==  ===============  =================================================================
 0  vx               n.vx, speed (m/s); with vx² a linear reward expresses a desired speed
 1  vx2              n.vx², squared speed
 2  ax2              n.ax_prev², squared longitudinal acceleration (comfort)
 3  ay2              n.ay_prev², squared lateral acceleration (comfort)
 4  jerk_x2          ((n.ax_prev - c.ax_prev) / dt)², squared longitudinal jerk
 5  jerk_y2          ((n.ay_prev - c.ay_prev) / dt)², squared lateral jerk
 6  risk_front       1 / (1 + ttc_front) at t+1, 0 without a neighbour (risk ahead)
 7  risk_back        1 / (1 + ttc_back)
 8  risk_left        largest of the left directions' 1 / (1 + ttc) (= the smallest TTC)
 9  risk_right       largest of the right directions' 1 / (1 + ttc)
10  lane_offset2     n.lane_offset², squared offset from the lane centre (vy² in the paper-exact
                     schema, which has no lane position)
11  abs_vy           |n.vy|, lateral speed
==  ===============  =================================================================

They are standardised with the SOURCE culture's mean and std (saved in the model), so the
entries of w are on one scale and comparable between cultures.
"""

from __future__ import annotations

import numpy as np
import torch

from dlirl.features.schema import DIRECTIONS, FeatureSchema

CUMULANT_NAMES: tuple[str, ...] = (
    "vx", "vx2", "ax2", "ay2", "jerk_x2", "jerk_y2", "risk_front", "risk_back", "risk_left",
    "risk_right", "lane_offset2", "abs_vy",
)
N_CUMULANTS = 12


def _risk(frame: np.ndarray, schema: FeatureSchema, dirs: tuple[str, ...]) -> np.ndarray:
    """Largest 1 / (1 + ttc) over ``dirs`` (0 where no neighbour)."""
    idx = [schema.index(f"ttc_{d}") for d in dirs]
    ttc = frame[:, idx]
    inv = np.where(ttc >= 0, 1.0 / (1.0 + np.maximum(ttc, 0.0)), 0.0)
    return np.asarray(inv.max(axis=1))


def state_cumulants(states: np.ndarray, next_states: np.ndarray, schema: FeatureSchema) -> np.ndarray:
    """Raw (unstandardised) cumulants [N, 12] float32 of each transition; see the module doc."""
    c = np.nan_to_num(np.asarray(states[:, -1, :], dtype=np.float64))
    n = np.nan_to_num(np.asarray(next_states[:, -1, :], dtype=np.float64))
    ix = schema.index
    vx, vy = n[:, ix("vx")], n[:, ix("vy")]
    ax, ay = n[:, ix("ax_prev")], n[:, ix("ay_prev")]
    jx = (ax - c[:, ix("ax_prev")]) / schema.dt
    jy = (ay - c[:, ix("ay_prev")]) / schema.dt
    left = tuple(d for d in DIRECTIONS if d.startswith("left"))
    right = tuple(d for d in DIRECTIONS if d.startswith("right"))
    lane = n[:, ix("lane_offset")] ** 2 if "lane_offset" in schema.columns else vy**2
    out = np.stack([
        vx, vx**2, ax**2, ay**2, jx**2, jy**2,
        _risk(n, schema, ("front",)), _risk(n, schema, ("back",)),
        _risk(n, schema, left), _risk(n, schema, right), lane, np.abs(vy),
    ], axis=1)
    return out.astype(np.float32)


def cumulant_statistics(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (floored at 1e-6) of raw cumulants [N, 12]."""
    if phi.shape[0] == 0:
        return np.zeros(N_CUMULANTS, np.float32), np.ones(N_CUMULANTS, np.float32)
    mean = phi.astype(np.float64).mean(axis=0)
    std = np.maximum(phi.astype(np.float64).std(axis=0), 1e-6)
    return mean.astype(np.float32), std.astype(np.float32)


def counterfactual_cumulants(phi: torch.Tensor, current: torch.Tensor, nxt: torch.Tensor,
                             actions: torch.Tensor, grid: torch.Tensor, axis: str,
                             schema: FeatureSchema) -> torch.Tensor:
    """Raw cumulants [B, A, 12] had the ego taken each action of ``grid`` on ``axis`` instead of
    the recorded one (the other axis as recorded).

    The action-dependent terms follow from the kinematics the features use (v_{t+1} = v_t + a dt):
    longitudinal: vx, vx², ax², jerk_x²; lateral: ay², jerk_y², |vy| and the lane offset (moved by
    (a - a_recorded) dt²). Risk terms stay as observed. ``phi`` [B, 12] are the observed raw
    cumulants, ``current``/``nxt`` [B, F] the last frames of the state and of the next state,
    ``actions`` [B, 2] the recorded actions.
    """
    dt = schema.dt
    ix = schema.index
    out = phi[:, None, :].repeat(1, grid.shape[0], 1)
    a = grid[None, :]
    if axis == "lon":
        vx = current[:, ix("vx"), None] + a * dt
        out[..., 0], out[..., 1], out[..., 2] = vx, vx**2, a**2
        out[..., 4] = ((a - current[:, ix("ax_prev"), None]) / dt) ** 2
    else:
        vy = current[:, ix("vy"), None] + a * dt
        out[..., 3] = a**2
        out[..., 5] = ((a - current[:, ix("ay_prev"), None]) / dt) ** 2
        out[..., 11] = vy.abs()
        if "lane_offset" in schema.columns:
            off = nxt[:, ix("lane_offset"), None] + (a - actions[:, 1:2]) * dt * dt
            out[..., 10] = off**2
        else:
            out[..., 10] = vy**2
    return out
