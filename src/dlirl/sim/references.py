"""Reference policies that need no training: constant velocity and replay-the-log.

Both implement :class:`dlirl.models.policy.Policy`. The replay policy needs the ego's logged
actions, which a plain observation does not carry: the simulator hands them over before every
``act`` call through ``observe_log`` (see :class:`LogAware`).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from dlirl.features.schema import FeatureSchema
from dlirl.models.policy import Observation

#: Names the ``dlirl simulate`` command accepts instead of a model folder.
REFERENCE_NAMES: tuple[str, ...] = ("constant-velocity", "replay")


@runtime_checkable
class LogAware(Protocol):
    """A policy that wants the logged actions of the egos it is about to drive."""

    def observe_log(self, actions: np.ndarray) -> None:
        """``actions`` [B, 2] float64: the log's a_t = (v_{t+1} - v_t) / dt of the B egos, in
        the order of the next ``act`` call's observation (NaN where the log has no next frame)."""
        ...


class ConstantVelocityPolicy:
    """Zero acceleration on both axes: the ego keeps the velocity it had when it took over."""

    def __init__(self, schema: FeatureSchema | None = None) -> None:
        self.schema = schema if schema is not None else FeatureSchema()

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        """Actions [B, 2] of zeros (stochastic makes no difference)."""
        return np.zeros((obs.states.shape[0], 2), dtype=np.float64)


class ReplayPolicy:
    """Replays the log: returns the logged actions the simulator fed through ``observe_log``.

    Integrated with the simulator's semi-implicit Euler step it reproduces the resampled log
    to rounding error. Actions stay float64 so that no float32 rounding accumulates.
    ``clip_exempt``: the simulator counts, but does not clip, the logged actions its motion
    limits would change (the log is the reference, whatever its noise).
    """

    clip_exempt = True

    def __init__(self, schema: FeatureSchema | None = None) -> None:
        self.schema = schema if schema is not None else FeatureSchema()
        self._actions: np.ndarray | None = None

    def observe_log(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64)

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        """The fed logged actions [B, 2]; raises if the simulator fed none or the wrong number."""
        if self._actions is None or self._actions.shape[0] != obs.states.shape[0]:
            raise RuntimeError("ReplayPolicy.act needs observe_log(actions) for the same egos first")
        actions, self._actions = self._actions, None
        return actions


def reference_policy(name: str, schema: FeatureSchema | None = None) -> ConstantVelocityPolicy | ReplayPolicy:
    """The reference policy called ``name`` (one of REFERENCE_NAMES)."""
    if name == "constant-velocity":
        return ConstantVelocityPolicy(schema)
    if name == "replay":
        return ReplayPolicy(schema)
    raise ValueError(f"unknown reference policy {name!r} (known: {', '.join(REFERENCE_NAMES)})")
