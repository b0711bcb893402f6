"""Intelligent Driver Model (Treiber, Hennecke & Helbing 2000) for the reactive followers.

With ``agents="idm"`` the logged vehicles behind an ego in its lane stop replaying their
longitudinal log and follow with IDM instead (their lateral motion still replays the log).
From the ego's first simulated step on, every frame, the logged vehicles in the ego's lane
behind it within ``capture_range`` become its followers, nearest first, up to
``max_followers`` per ego; a follower stays one until its log ends. Its leader is whatever is
ahead of it in its lane in the ego's world (usually the ego), found by ``compute_state``.
Followers exist only in their ego's world (worlds are independent).
"""

from __future__ import annotations

import numpy as np

from dlirl.models.idm import IDMParams, idm_formula

__all__ = ["IDMParams", "idm_accel"]  # IDMParams: the one IDM parameter type (models/idm.py)


def idm_accel(v: np.ndarray, v0: np.ndarray, gap: np.ndarray, closing: np.ndarray,
              p: IDMParams) -> np.ndarray:
    """IDM acceleration (m/s²) of the followers: their own desired speeds ``v0`` (not p.v0)
    floored at p.v0_min, braking clipped at p.max_decel (the one IDM formula:
    dlirl.models.idm.idm_formula)."""
    return idm_formula(v, gap, closing, v0=np.maximum(v0, p.v0_min), T=p.T, s0=p.s0,
                       a_max=p.a_max, b=p.b, delta=p.delta, a_min=-p.max_decel)
