"""Successor features by short model-based rollouts: the ``rollout`` cumulant mode.

Ψ(s, a) is not learned but computed: from the last frame of the raw state, the ego is rolled
forward ``steps`` decision steps with the action held (a constant-acceleration lookahead, on
the axis of the grid; the other axis' action is 0), integrated as the simulator integrates
(semi-implicit Euler at the schema's dt: v += a·dt, then x += v·dt; the speed never below 0, so
that a braking ego stops and its effective acceleration is (v_k − v_{k−1}) / dt). The front
leader keeps its current acceleration (its speed clipped at 0). Ψ is the discounted sum
Σ_{k=1..H} γ^{k−1} φ(s_k) of 12 terms a traffic engineer reads (SI units):

==  ===========  ====================================================================
 0  vx           ego speed v (m/s); with vx² a linear reward says a preferred speed
 1  vx2          v²
 2  ax2          a², the effective longitudinal acceleration (comfort)
 3  jerk_x2      ((a_k − a_{k−1}) / dt)², a_0 = the state's ax_prev: only the first step
                 (and a stop) has jerk
 4  headway      front time headway gap / v (s), at most HEADWAY_MAX; 0 without a leader
 5  headway2     its square: with headway a preferred headway
 6  risk_front   1 / (1 + TTC) of the front leader (TTC = gap / closing speed; 0 where the ego
                 does not close in or there is no leader; 1 at contact)
 7  closing2     (v − v_leader)², 0 without a leader
 8  ay2          lateral acceleration²
 9  jerk_y2      ((ay_k − ay_{k−1}) / dt)², ay_0 = ay_prev
10  lane_offset2 lane_offset² (y − lane centre, moved by vy·dt per step)
11  vy2          lateral speed²
==  ===========  ====================================================================

The lateral terms are 0 where the schema has no vy (``car-following``). Q = Ψ·w is linear in
w, and softmax-invariant to a term that does not depend on the action, so each axis' w is
identified on the terms its action moves (lon: 0–7, lat: 8–11). The model divides Ψ by the
source's std of each term (``phi_std``, saved with the model), so the entries of w share one
scale; the weight in SI units is w / std (``raw_weights``), which is what the derived
quantities read.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from dlirl.errors import ConfigError
from dlirl.features.schema import HEADWAY_MAX, FeatureSchema

ROLLOUT_TERMS: tuple[str, ...] = (
    "vx", "vx2", "ax2", "jerk_x2", "headway", "headway2", "risk_front", "closing2",
    "ay2", "jerk_y2", "lane_offset2", "vy2",
)
#: The state columns a rollout needs (the ``driving`` and ``car-following`` schemas hold them).
ROLLOUT_COLUMNS: tuple[str, ...] = ("vx", "ax_prev", "gap_front", "vx_front", "ax_front",
                                    "front_valid")
#: Speeds (m/s) below which the headway is that of a stopped ego (HEADWAY_MAX).
_STOPPED = 1e-3


def check_rollout_schema(schema: FeatureSchema) -> None:
    """ConfigError naming the columns a rollout needs that ``schema`` lacks."""
    missing = [c for c in ROLLOUT_COLUMNS if c not in schema.columns]
    if missing:
        raise ConfigError(f"rollout cumulants need the state columns {missing}, which this "
                          "schema lacks; use --schema driving or car-following")


def rollout_steps(horizon: float, schema: FeatureSchema) -> int:
    """Decision steps of a ``horizon`` (s) lookahead at the schema's dt (at least 1)."""
    return max(round(horizon / schema.dt), 1)


def rollout_psi(states: torch.Tensor, ax: torch.Tensor, ay: torch.Tensor, schema: FeatureSchema,
                *, gamma: float, steps: int) -> torch.Tensor:
    """Raw Ψ [B, A, 12] (ROLLOUT_TERMS, SI units) of raw states [B, W, F] under the actions
    ``ax``, ``ay`` [A] (or [B, A]) each held for ``steps`` decision steps; see the module doc.
    Float64 inside, returned in the states' dtype."""
    cur = torch.nan_to_num(states[:, -1, :].to(torch.float64))
    ix = schema.index
    dt = schema.dt
    b = cur.shape[0]

    def col(name: str) -> torch.Tensor:  # [B, 1, 1]
        return cur[:, ix(name)].view(b, 1, 1)

    def lift(a: torch.Tensor) -> torch.Tensor:  # [B or 1, A, 1]
        a = a.to(torch.float64)
        return (a if a.dim() == 2 else a[None]).unsqueeze(-1)

    ax_, ay_ = lift(ax), lift(ay)
    k = torch.arange(1, steps + 1, dtype=torch.float64)  # [H]
    disc = gamma ** (k - 1)
    # ego longitudinal: v_k = max(v_0 + a k dt, 0), x_k = Σ_{j<=k} v_j dt
    v0 = col("vx")
    v = (v0 + ax_ * k * dt).clamp(min=0.0)  # [B, A, H]
    prev_v = torch.cat([v0.expand(-1, v.shape[1], 1), v[..., :-1]], dim=-1)
    acc = (v - prev_v) / dt
    prev_acc = torch.cat([col("ax_prev").expand(-1, v.shape[1], 1), acc[..., :-1]], dim=-1)
    jerk = (acc - prev_acc) / dt
    x = torch.cumsum(v, dim=-1) * dt
    # the front leader at its current acceleration, its speed clipped at 0
    vl = (col("vx_front") + col("ax_front") * k * dt).clamp(min=0.0)  # [B, 1, H]
    xl = torch.cumsum(vl, dim=-1) * dt
    valid = (col("front_valid") > 0.5).to(torch.float64)
    gap = (col("gap_front") + xl - x).clamp(min=0.0)
    headway = torch.where(v > _STOPPED, gap / v.clamp(min=_STOPPED), HEADWAY_MAX
                          ).clamp(max=HEADWAY_MAX) * valid
    closing = v - vl
    ttc_inv = torch.where(closing > 0, closing / (closing + gap).clamp(min=1e-9), 0.0)
    # 1 / (1 + gap / closing) = closing / (closing + gap): 1 at contact, no division by 0
    risk = ttc_inv * valid
    terms = [v, v * v, acc * acc, jerk * jerk, headway, headway * headway, risk,
             closing * closing * valid]
    # lateral: vy_k = vy_0 + ay k dt, offset_k = offset_0 + Σ vy_j dt
    if "vy" in schema.columns:
        vy0 = col("vy")
        vy = vy0 + ay_ * k * dt
        shape = vy.shape
        ay_prev = col("ay_prev") if "ay_prev" in schema.columns else torch.zeros_like(vy0)
        lat_acc = ay_.expand(shape)
        jerk_y = torch.cat([(ay_ - ay_prev).expand(-1, shape[1], 1) / dt,
                            torch.zeros(shape[0], shape[1], steps - 1, dtype=torch.float64)],
                           dim=-1)
        if "lane_offset" in schema.columns:
            off = col("lane_offset") + torch.cumsum(vy, dim=-1) * dt
        else:
            off = torch.zeros(shape, dtype=torch.float64)
        terms += [lat_acc * lat_acc, jerk_y * jerk_y, off * off, vy * vy]
        full = torch.broadcast_shapes(v.shape, shape)
    else:
        full = v.shape
        terms += [torch.zeros(full, dtype=torch.float64)] * 4
    # the discounted sum over the horizon, term by term ([B, A] each: no [B, A, H, 12] tensor)
    return torch.stack([(t.expand(full) * disc).sum(-1) for t in terms], dim=-1).to(states.dtype)


def rollout_grids(states: torch.Tensor, lon_grid: torch.Tensor, lat_grid: torch.Tensor,
                  schema: FeatureSchema, *, gamma: float, steps: int
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw Ψ over both grids ([B, A_lon, 12], [B, A_lat, 12]): each axis' grid held, the other
    axis' action 0."""
    return (rollout_psi(states, lon_grid, torch.zeros_like(lon_grid), schema, gamma=gamma,
                        steps=steps),
            rollout_psi(states, torch.zeros_like(lat_grid), lat_grid, schema, gamma=gamma,
                        steps=steps))


def rollout_scale(psi_lon: torch.Tensor, psi_lat: torch.Tensor) -> np.ndarray:
    """The std [12] of each term over the samples and the grid of the axis whose action moves
    it (lon: 0–7, lat: 8–11), floored at 1e-6: the scale that puts w's entries on one scale."""
    lon = psi_lon.reshape(-1, psi_lon.shape[-1]).double().std(0)
    lat = psi_lat.reshape(-1, psi_lat.shape[-1]).double().std(0)
    std = torch.cat([lon[:8], lat[8:]]).clamp(min=1e-6)
    return std.numpy().astype(np.float32)


def raw_weights(w: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """w in SI units: the weight of each raw term (w / the term's std)."""
    return np.asarray(w, np.float64) / np.asarray(scale, np.float64)


def _vertex(linear: float, square: float) -> float | None:
    """The maximiser −linear / (2·square) of linear·x + square·x² over x > 0 (a speed, a
    headway): None unless square < 0 and the maximiser is positive."""
    if not square < 0:
        return None
    x = float(-linear / (2.0 * square))
    return x if x > 0 else None


def derived_quantities(w_lon: np.ndarray, w_lat: np.ndarray, scale: np.ndarray
                       ) -> dict[str, Any]:
    """What a traffic engineer reads off a rollout model's w (one w per axis, standardised):
    the preferred speed v* = −w_vx / (2 w_vx2) (m/s) and the preferred time headway
    h* = −w_headway / (2 w_headway2) (s), in raw units (None where the square's weight is not
    negative or the maximum is not positive: no preferred value, the reward grows without bound
    one way or falls over every positive value); w's scale per
    axis (‖w‖ on the terms the axis' action moves: the inverse softmax temperature) and its
    direction (w / ‖w‖ there, by term name)."""
    r = raw_weights(w_lon, scale)
    return {"preferred_speed": _vertex(r[0], r[1]), "preferred_headway": _vertex(r[4], r[5]),
            **scale_and_direction(w_lon, w_lat, ROLLOUT_TERMS)}


def scale_and_direction(w_lon: np.ndarray, w_lat: np.ndarray, names: tuple[str, ...]
                        ) -> dict[str, Any]:
    """w's scale per axis of a computed mode (``lon_norm``, ``lat_norm``: ‖w‖ on the terms the
    axis' action moves, lon 0–7 and lat 8–11, the inverse softmax temperature) and its
    direction (``lon_direction``, ``lat_direction``: w / ‖w‖ there, by term ``names``)."""
    out: dict[str, Any] = {}
    for axis, w, terms in (("lon", w_lon, slice(0, 8)), ("lat", w_lat, slice(8, 12))):
        part = np.asarray(w, np.float64)[terms]
        norm = float(np.linalg.norm(part))
        out[f"{axis}_norm"] = norm
        out[f"{axis}_direction"] = dict(zip(names[terms], (part / max(norm, 1e-12)).tolist(),
                                            strict=True))
    return out
