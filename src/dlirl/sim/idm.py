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

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from dlirl.models.idm import idm_formula


@dataclass(frozen=True)
class IDMParams:
    """IDM parameters (SI units). The desired speed v0 is each follower's own highest logged
    speed (so a follower in free flow drives at its logged pace), floored at ``v0_min``."""

    time_headway: float = 1.5  # T, s
    min_gap: float = 2.0  # s0, m
    max_accel: float = 1.0  # a, m/s²
    comfort_decel: float = 1.5  # b, m/s²
    delta: float = 4.0  # acceleration exponent
    v0_min: float = 1.0  # m/s, floor of the desired speed
    max_decel: float = 9.0  # m/s², IDM braking is clipped here (IDM diverges as the gap -> 0)
    capture_range: float = 100.0  # m, a vehicle this close behind the ego in its lane is captured
    max_followers: int = 4  # reactive followers per ego; further candidates keep replaying

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def idm_accel(v: np.ndarray, v0: np.ndarray, gap: np.ndarray, closing: np.ndarray,
              p: IDMParams) -> np.ndarray:
    """IDM acceleration (m/s²) of the followers: desired speeds ``v0`` floored at v0_min,
    braking clipped at max_decel (the one IDM formula: dlirl.models.idm.idm_formula)."""
    return idm_formula(v, gap, closing, v0=np.maximum(v0, p.v0_min), T=p.time_headway,
                       s0=p.min_gap, a_max=p.max_accel, b=p.comfort_decel, delta=p.delta,
                       a_min=-p.max_decel)
