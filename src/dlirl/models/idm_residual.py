"""An IDM-shaped prior for the localized LSTM: a_lon = IDM(gap, v, dv; θ) + r(state history)
(docs/models.md, "An IDM prior with a learned residual").

The IDM of dlirl.models.idm (``idm_formula``), here in torch on the state windows a network
reads: its speed ``vx``, and at the last frame the front gap ``gap_front``, the closing speed
``rel_speed_front`` and ``front_valid``. Where the state has no leader the free-road term alone
is the prior, as in ``idm_formula``. θ is fixed (calibrated before training and kept in the
model's config, so in model.json); the network learns only the residual.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from dlirl.errors import ConfigError
from dlirl.features.schema import FeatureSchema
from dlirl.models import limits
from dlirl.models.idm import BOUNDS, FIXED_BOUNDS, IDMParams

#: The priors a localized model can have: none (the paper's plain LSTM) or the IDM.
PRIORS = ("none", "idm")
#: The IDM parameters a prior holds (the lane-keeping gains are not used: ay has no prior).
PRIOR_FIELDS = ("v0", "T", "s0", "a_max", "b", "delta", "max_decel")
#: The state columns the IDM prior reads.
NEEDED_COLUMNS = ("vx", "gap_front", "rel_speed_front")


def check_prior_schema(prior: str, schema: FeatureSchema) -> None:
    """ConfigError (one line) where ``prior`` is unknown or is "idm" and ``schema`` lacks the
    front gap the IDM needs."""
    limits.choice(prior, "prior", PRIORS)
    missing = [c for c in NEEDED_COLUMNS if c not in schema.columns]
    if prior == "idm" and missing:
        raise ConfigError(f"prior 'idm' needs the front gap in the state ({', '.join(missing)} "
                          f"missing: use the driving or car-following schema); the schema "
                          f"{schema.name or 'given'} has none")


def prior_params(p: IDMParams) -> dict[str, float]:
    """The IDM parameters a prior keeps in its model's config."""
    return {k: float(getattr(p, k)) for k in PRIOR_FIELDS}


def check_params(d: Any) -> dict[str, float]:
    """A prior's IDM parameters from a config: every field of PRIOR_FIELDS, a finite number
    within the bounds the IDM model files have (dlirl.models.idm); ConfigError naming the key."""
    if not isinstance(d, dict) or set(d) != set(PRIOR_FIELDS):
        keys = sorted(d) if isinstance(d, dict) else type(d).__name__
        raise ConfigError(f"idm must be an object with the keys {list(PRIOR_FIELDS)}, got {keys}")
    return {k: limits.number(d[k], f"idm.{k}", *(BOUNDS.get(k) or FIXED_BOUNDS[k]))
            for k in PRIOR_FIELDS}


class IDMPrior(nn.Module):
    """The IDM acceleration [B] (m/s²) of raw state windows [B, W, F]; no parameters."""

    def __init__(self, schema: FeatureSchema, params: dict[str, float] | None) -> None:
        super().__init__()
        check_prior_schema("idm", schema)
        self.params = check_params(params)
        self._ivx, self._igap, self._iclose = (schema.index(c) for c in NEEDED_COLUMNS)
        # an absent leader reads as gap GAP_MAX with valid 0 (dlirl.features.schema)
        self._ivalid = schema.index("front_valid") if "front_valid" in schema.columns else None

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        p = self.params
        last = states[:, -1]
        v = last[:, self._ivx].clamp(min=0.0)
        has = (last[:, self._ivalid] > 0.5) if self._ivalid is not None else \
            torch.ones_like(v, dtype=torch.bool)
        s = torch.where(has, last[:, self._igap].clamp(min=1e-3), torch.ones_like(v))
        dv = torch.where(has, last[:, self._iclose], torch.zeros_like(v))
        brake = 2.0 * float(np.sqrt(p["a_max"] * p["b"]))
        s_star = p["s0"] + (v * p["T"] + v * dv / brake).clamp(min=0.0)
        interaction = torch.where(has, (s_star / s) ** 2, torch.zeros_like(v))
        free = 1.0 - (v / p["v0"]) ** p["delta"]
        return (p["a_max"] * (free - interaction)).clamp(-p["max_decel"], p["a_max"])

