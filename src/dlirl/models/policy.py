"""The policy interface: what the simulator and the experiments drive with.

Every model kind (DLIRL, localized LSTM, IDM, the simulator's references) implements
``Policy``: a batch of raw (not standardised) state windows in, a batch of (ax, ay) out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from dlirl.errors import ConfigError, SchemaError
from dlirl.features.samples import Samples
from dlirl.features.schema import FeatureSchema


@dataclass
class Observation:
    """What a policy sees for B egos at one decision step."""

    states: np.ndarray  # float32 [B, W, F], raw state values of the schema, oldest frame first
    gaps: np.ndarray  # float32 [B, 8], bumper gap (m) per direction at the last frame, NaN = none
    closing_speeds: np.ndarray  # float32 [B, 8], m/s, positive = approaching, NaN = none


@runtime_checkable
class Policy(Protocol):
    schema: FeatureSchema

    def act(
        self,
        obs: Observation,
        *,
        stochastic: bool = False,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """Actions [B, 2] = (ax, ay) in m/s²: the expected action, or a sample if stochastic."""
        ...


def one_step_errors(policy: Policy, samples: Samples, *, batch: int = 8192) -> dict[str, float]:
    """RMSE (m/s²) of the policy's deterministic action against the recorded one, per axis
    (NaN for no samples)."""
    if len(samples) == 0:
        return {"rmse_ax": float("nan"), "rmse_ay": float("nan")}
    pred = np.concatenate([
        policy.act(Observation(states=samples.states[i:i + batch], gaps=samples.gaps[i:i + batch],
                               closing_speeds=samples.closing_speeds[i:i + batch]))
        for i in range(0, len(samples), batch)
    ])
    err = pred.astype(np.float64) - samples.actions.astype(np.float64)
    return {"rmse_ax": float(np.sqrt(np.mean(err[:, 0] ** 2))),
            "rmse_ay": float(np.sqrt(np.mean(err[:, 1] ** 2)))}


class LongitudinalOnly:
    """Drives a policy's ax and holds the lane (ay = 0): for targets whose data has no lateral
    motion (NGSIM I-80 lane 1), where a lateral model has nothing to be judged on."""

    def __init__(self, policy: Policy) -> None:
        self.inner = policy
        self.schema: FeatureSchema = policy.schema

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        a = np.array(self.inner.act(obs, stochastic=stochastic, rng=rng), dtype=np.float32)
        a[:, 1] = 0.0
        return a


class EnsemblePolicy:
    """K independently trained policies acting as one (a deep ensemble, Lakshminarayanan et
    al. 2017): the deterministic action is the mean of the members' deterministic actions per
    axis, batched over egos like the members; a stochastic action draws, per ego, one member
    uniformly and takes its sample (a draw from the members' equal mixture).

    Where every member has ``probs`` (DLIRL policies) on the same action grids, ``probs`` is
    the mean of their π per axis, so the ensemble's expected action is the expected action
    under the mean π, and the ensemble can be wrapped like a member (the lane-change hazard,
    dlirl.models.lane_hazard.HazardLaneChanges). Members must share one schema; members whose
    deterministic ay is a drawn lane-change decision (``lane_change_scale``) are refused, since
    an average of drawn decisions is none: wrap the ensemble in the hazard instead. An ensemble
    of one acts exactly as its member."""

    def __init__(self, policies: Sequence[Policy]) -> None:
        members = tuple(policies)
        if not members:
            raise ConfigError("an ensemble needs at least one member policy")
        schema = members[0].schema
        for k, p in enumerate(members[1:], start=1):
            if p.schema != schema:
                raise SchemaError(f"ensemble member {k} has state columns {list(p.schema.columns)} "
                                  f"at {p.schema.decision_rate_hz:g} Hz, window "
                                  f"{p.schema.window}; member 0 has {list(schema.columns)} at "
                                  f"{schema.decision_rate_hz:g} Hz, window {schema.window}")
        for k, p in enumerate(members):
            if getattr(p, "lane_change_scale", None) is not None:
                raise ConfigError(f"ensemble member {k} draws its lane changes "
                                  "(lane_change_scale); ensemble members without it and wrap "
                                  "the ensemble in dlirl.models.lane_hazard.HazardLaneChanges")
        self.members = members
        self.schema: FeatureSchema = schema
        self.has_probs = all(callable(getattr(p, "probs", None)) for p in members)
        if self.has_probs:  # the action grids, as the hazard wrapper reads them from a member
            grids = [(np.asarray(p._lon), np.asarray(p._lat)) for p in members]  # type: ignore[attr-defined]
            for k, (lon, lat) in enumerate(grids[1:], start=1):
                for axis, mine, first in (("ax", lon, grids[0][0]), ("ay", lat, grids[0][1])):
                    if mine.shape != first.shape or not np.array_equal(mine, first):
                        raise SchemaError(
                            f"ensemble member {k} has another {axis} grid ({mine.size} bins, "
                            f"{float(mine.min()):g} to {float(mine.max()):g} m/s²) than member "
                            f"0 ({first.size} bins, {float(first.min()):g} to "
                            f"{float(first.max()):g} m/s²): their π cannot be averaged")
            self._lon, self._lat = grids[0]

    def __len__(self) -> int:
        return len(self.members)

    def probs(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """The mean π of the members per axis ([B, A_lon], [B, A_lat]); members without
        ``probs`` make this a ConfigError."""
        if not self.has_probs:
            raise ConfigError("ensemble members without probs (not DLIRL policies) have no π "
                              "to average")
        if len(self.members) == 1:
            return self.members[0].probs(obs)  # type: ignore[attr-defined, no-any-return]
        parts = [p.probs(obs) for p in self.members]  # type: ignore[attr-defined]
        return (_mean([lon for lon, _ in parts]), _mean([lat for _, lat in parts]))

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        if len(self.members) == 1:
            return self.members[0].act(obs, stochastic=stochastic, rng=rng)
        if not stochastic:
            return _mean([np.asarray(p.act(obs), np.float32) for p in self.members])
        rng = rng or np.random.default_rng()
        pick = rng.integers(len(self.members), size=obs.states.shape[0])
        out = np.zeros((obs.states.shape[0], 2), np.float32)
        for k, p in enumerate(self.members):
            rows = pick == k
            if rows.any():  # every member samples its own rows only
                sub = Observation(states=obs.states[rows], gaps=obs.gaps[rows],
                                  closing_speeds=obs.closing_speeds[rows])
                out[rows] = p.act(sub, stochastic=True, rng=rng)
        return out


def _mean(parts: list[np.ndarray]) -> np.ndarray:
    """The mean of same-shape arrays, summed in float64, as float32 (one part: itself)."""
    return (np.sum(np.stack(parts).astype(np.float64), axis=0) / len(parts)).astype(np.float32)
