"""IDM-shaped cumulants: the ``idm`` cumulant mode (docs/models.md, "Cumulant modes").

Ψ(s, a) is computed from the last frame of the raw state, one decision step, as the action
times a term of the Intelligent Driver Model's acceleration law, so that Q = Ψ·w is a
quadratic in the action whose maximiser is an IDM-shaped mean action. Per axis the policy is a
Gaussian on the grid: log π(a|s) = r_0·a² + a·Σ_k r_k f_k(s) + const (r = w in SI units, w /
the term's std), of precision β = −2 r_0 and mean μ(s) = Σ_k r_k f_k(s) / β. Treiber's IDM,

    a = A·[1 − (v/v0)⁴ − (s*/s)²],   s* = s0 + v·T + v·Δv / (2√(A·B)),

with the bumper gap s and the closing speed Δv = v − v_leader, expands to the longitudinal
terms below (κ = 1 / (2√(A·B)); the one cross term 2·s0·κ·v·Δv/s² is left out so that the
terms fit the 8 longitudinal entries of w; it is the smallest at highway speeds):

==  ============  =======================  ==========================================
 0  ax2           a²                       r_0 = −β/2: the precision, w's scale
 1  ax            a                        r_1 = β·A
 2  ax_v4         a·v⁴                     r_2 = −β·A / v0⁴: the desired speed
 3  ax_inv_s2     a / s²                   r_3 = −β·A·s0²: the standstill gap
 4  ax_v_s2       a·v / s²                 r_4 = −2β·A·s0·T
 5  ax_v2_s2      a·v² / s²                r_5 = −β·A·T²: the time headway
 6  ax_v2dv_s2    a·v²·Δv / s²             r_6 = −2β·A·T·κ
 7  ax_v2dv2_s2   a·v²·Δv² / s²            r_7 = −β·A·κ²: the comfortable deceleration
 8  ay2           ay²                      lateral precision
 9  ay_offset     ay·lane_offset           lane keeping (pull to the lane centre)
10  ay_vy         ay·vy                    lateral damping
11  ay_ay_prev    ay·ay_prev               lateral smoothness
==  ============  =======================  ==========================================

The gap terms are 0 without a leader (``front_valid``); the gap is floored at GAP_FLOOR m.
The lateral terms are 0 where the schema has no vy (``car-following``). Q is linear in w, so w
is identified by the likelihood alone, and the IDM's parameters read off it in SI units
(``derived_quantities``): a different w drives visibly differently from the same Ψ. The
model divides Ψ by the source's std of each term (``phi_std``), as the rollout mode does.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from dlirl.errors import ConfigError
from dlirl.features.schema import FeatureSchema
from dlirl.models.rollout import scale_and_direction

IDM_TERMS: tuple[str, ...] = (
    "ax2", "ax", "ax_v4", "ax_inv_s2", "ax_v_s2", "ax_v2_s2", "ax_v2dv_s2", "ax_v2dv2_s2",
    "ay2", "ay_offset", "ay_vy", "ay_ay_prev",
)
#: The state columns the IDM terms need (the ``driving`` and ``car-following`` schemas hold them).
IDM_COLUMNS: tuple[str, ...] = ("vx", "gap_front", "vx_front", "front_valid")
#: The smallest gap (m) the 1/s² terms see: a touching leader is a strong, finite brake.
GAP_FLOOR = 0.5


def check_idm_schema(schema: FeatureSchema) -> None:
    """ConfigError naming the columns the IDM terms need that ``schema`` lacks."""
    missing = [c for c in IDM_COLUMNS if c not in schema.columns]
    if missing:
        raise ConfigError(f"idm cumulants need the state columns {missing}, which this "
                          "schema lacks; use --schema driving or car-following")


def idm_features(states: torch.Tensor, schema: FeatureSchema) -> tuple[torch.Tensor, torch.Tensor]:
    """The state parts of the terms, float64: longitudinal [B, 8] (1 for ax2's slot, whose
    action part is a², then 1, v⁴, 1/s², v/s², v²/s², v²Δv/s², v²Δv²/s²) and lateral [B, 4]
    (1, lane_offset, vy, ay_prev; zeros without vy)."""
    cur = torch.nan_to_num(states[:, -1, :].to(torch.float64))
    ix = schema.index
    v = cur[:, ix("vx")].clamp(min=0.0)
    valid = (cur[:, ix("front_valid")] > 0.5).to(torch.float64)
    inv_s2 = valid / cur[:, ix("gap_front")].clamp(min=GAP_FLOOR) ** 2
    dv = (v - cur[:, ix("vx_front")]) * valid
    one = torch.ones_like(v)
    v2 = v * v
    lon = torch.stack([one, one, v2 * v2, inv_s2, v * inv_s2, v2 * inv_s2, v2 * dv * inv_s2,
                       v2 * dv * dv * inv_s2], dim=-1)
    if "vy" in schema.columns:
        def col(name: str) -> torch.Tensor:
            return cur[:, ix(name)] if name in schema.columns else torch.zeros_like(v)

        lat = torch.stack([one, col("lane_offset"), col("vy"), col("ay_prev")], dim=-1)
    else:
        lat = torch.zeros(len(v), 4, dtype=torch.float64)
    return lon, lat


def idm_grids(states: torch.Tensor, lon_grid: torch.Tensor, lat_grid: torch.Tensor,
              schema: FeatureSchema) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw Ψ over both grids ([B, A_lon, 12], [B, A_lat, 12], IDM_TERMS, SI units) of raw
    states [B, W, F]; each axis' terms are 0 on the other axis' grid (its action moves none)."""
    lon_f, lat_f = idm_features(states, schema)
    out = []
    for k, (grid, feats) in enumerate(((lon_grid, lon_f), (lat_grid, lat_f))):
        a = grid.to(torch.float64)[None, :, None]  # [1, A, 1]
        own = a * feats[:, None, :]  # [B, A, 4 or 8]: the action times each state part
        own[..., 0] = a[..., 0] * a[..., 0]  # the first term is a² (precision), not a·1
        psi = torch.zeros(feats.shape[0], grid.shape[0], 12, dtype=torch.float64)
        if k == 0:
            psi[..., :8] = own
        else:
            psi[..., 8:] = own
        out.append(psi.to(states.dtype))
    return out[0], out[1]


def idm_weights(*, a_max: float, b: float, v0: float, t: float, s0: float,
                precision: float) -> np.ndarray:
    """The raw (SI) longitudinal weights [8] of the IDM (A = ``a_max``, B = ``b``, ``v0``,
    T = ``t``, ``s0``) with an action precision β (1/(m/s²)²): the inverse of
    derived_quantities, for tests and for reading a w."""
    kappa = 1.0 / (2.0 * math.sqrt(a_max * b))
    ba = precision * a_max
    return np.array([-precision / 2.0, ba, -ba / v0**4, -ba * s0**2, -2 * ba * s0 * t,
                     -ba * t**2, -2 * ba * t * kappa, -ba * kappa**2])


def _root(num: float, den: float, power: float) -> float | None:
    """(num / den)^power where the ratio is positive, else None (the term has the wrong sign:
    no such IDM parameter)."""
    if not (den > 0 and num > 0):
        return None
    return float((num / den) ** power)


def derived_quantities(w_lon: np.ndarray, w_lat: np.ndarray, scale: np.ndarray
                       ) -> dict[str, Any]:
    """The IDM parameters an idm model's w says, in SI units (None where a weight has the sign
    no IDM has): the action precision β = −2 r_0 and its sd, the maximum acceleration A =
    r_1 / β, the desired speed v0 = (r_1 / −r_2)^¼ ("preferred_speed"), the time headway T =
    √(−r_5 / r_1) ("preferred_headway"), the standstill gap s0 = √(−r_3 / r_1) and the
    comfortable deceleration B = 1 / (4 κ² A), κ = √(−r_7 / r_1); w's scale per axis (‖w‖ on
    the axis' terms) and its direction (w / ‖w‖, by term name)."""
    r = np.asarray(w_lon, np.float64) / np.asarray(scale, np.float64)
    beta = -2.0 * r[0]
    a_max = r[1] / beta if beta > 0 else None
    kappa = _root(-r[7], r[1], 0.5)
    out: dict[str, Any] = {
        "precision": beta if beta > 0 else None,
        "action_sd": 1.0 / math.sqrt(beta) if beta > 0 else None,
        "max_acceleration": a_max if a_max is not None and a_max > 0 else None,
        "preferred_speed": _root(r[1], -r[2], 0.25),
        "preferred_headway": _root(-r[5], r[1], 0.5),
        "standstill_gap": _root(-r[3], r[1], 0.5),
        "comfortable_deceleration": (1.0 / (4.0 * kappa**2 * a_max)
                                     if kappa and a_max and a_max > 0 else None),
    }
    return {**out, **scale_and_direction(w_lon, w_lat, IDM_TERMS)}
