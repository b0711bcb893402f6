"""A gymnasium environment over the simulator: one ego in logged highway traffic.

Make it with ``gymnasium.make("dlirl/HighwayReplay-v0", dataset=DATASET)`` after
``import dlirl.sim`` (DATASET: a canonical dataset folder or a ``Dataset``).

* Observation: the ego's last W state frames, ``Box(-inf, inf, (W, F), float32)`` in the
  columns of the feature schema (default: the paper's 12 values plus the lane state).
* Action: ``Box([ax_min, ay_min], [ax_max, ay_max], (2,), float32)``, m/s² (default the
  simulator's ``ACTION_LOW``/``ACTION_HIGH``: ax in [-8, 5], ay in [-3, 3]). The simulator
  holds every action within the box, the jerk limit and zero speed (``MotionLimits``, the
  same step as ``simulate``); ``info["clipped_actions"]`` counts the actions it changed.
* Episode: ``reset`` picks an ego (seeded by ``np_random``; ``options={"ego": (rec, track)}``
  picks one) and replays its first W logged frames; each ``step`` advances one decision step
  (dt = 1 / decision rate) in the same code as ``simulate``.
* Reward: ``progress_weight`` · metres driven along x in the step, minus
  ``collision_penalty`` on a collision and ``offroad_penalty`` on leaving the road.
* Terminated on a collision or leaving the road; truncated at the end of the ego's log or of
  the observed road.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from dlirl.data.dataset import Dataset
from dlirl.errors import ConfigError, DataFormatError
from dlirl.features.resample import resample
from dlirl.features.schema import FeatureSchema
from dlirl.sim.batch import (
    ACTION_HIGH,
    ACTION_LOW,
    DEFAULT_WORLD_RANGE,
    Agents,
    BatchSim,
    MotionLimits,
    check_schema,
)
from dlirl.sim.idm import IDMParams
from dlirl.sim.log import LogIndex


class HighwayReplayEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """One ego driven by the agent in log-replay traffic (see the module docstring)."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, dataset: Dataset | str | Path, *, schema: FeatureSchema | None = None,
                 agents: Agents = "log", egos: list[tuple[str, int]] | None = None,
                 world_range: float | None = DEFAULT_WORLD_RANGE, idm: IDMParams | None = None,
                 progress_weight: float = 0.1, collision_penalty: float = 10.0,
                 offroad_penalty: float = 10.0,
                 action_low: tuple[float, float] = ACTION_LOW,
                 action_high: tuple[float, float] = ACTION_HIGH) -> None:
        super().__init__()
        ds = dataset if isinstance(dataset, Dataset) else Dataset.open(dataset)
        if agents not in ("log", "idm"):
            raise ConfigError(f"agents: unknown value {agents!r} (known: log, idm)")
        self.schema = schema if schema is not None else FeatureSchema()
        check_schema(self.schema, ds)
        rate = self.schema.decision_rate_hz
        self.log = LogIndex.build(resample(ds, rate), ds.meta, rate)
        cands = self.log.vehicle_segments(self.schema.window + 1)
        if egos is not None:
            want = {(str(r), int(t)) for r, t in egos}
            sel = [(r, int(t)) in want for r, t in zip(cands["recording_id"], cands["track_id"])]
            cands = cands[np.asarray(sel, dtype=bool)].reset_index(drop=True)
        if len(cands) == 0:
            raise DataFormatError(f"no vehicle has the {self.schema.window + 1} consecutive "
                                  f"decision frames needed to start an ego")
        self.candidates = cands
        self.agents, self.world_range, self.idm = agents, world_range, idm
        self.progress_weight = float(progress_weight)
        self.collision_penalty = float(collision_penalty)
        self.offroad_penalty = float(offroad_penalty)
        w, f = self.schema.window, self.schema.n_features
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(w, f), dtype=np.float32)
        self._low = np.asarray(action_low, np.float32)
        self._high = np.asarray(action_high, np.float32)
        self.action_space = spaces.Box(self._low, self._high, dtype=np.float32)
        self.limits = MotionLimits(low=(float(action_low[0]), float(action_low[1])),
                                   high=(float(action_high[0]), float(action_high[1])))
        self._sim: BatchSim | None = None

    def _info(self) -> dict[str, Any]:
        sim = self._sim
        assert sim is not None
        return {"recording_id": self.log.rec_names[int(sim.rec[0])], "track_id": int(sim.track[0]),
                "t": float(self.log.t[sim.row0[0] + sim.j]), "x": float(sim.x[0]),
                "y": float(sim.y[0]), "lane_id": int(sim.lane[0]),
                "collided": bool(sim.metrics.last_collided[0]),
                "offroad": bool(sim.metrics.last_offroad[0]),
                "distance_m": float(sim.metrics.distance[0]), "end_reason": str(sim.end_reason[0]),
                "clipped_actions": int(sim.metrics.clipped[0])}

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        cands = self.candidates
        if options and "ego" in options:
            rec, track = options["ego"]
            hit = np.flatnonzero((cands["recording_id"] == str(rec)).to_numpy()
                                 & (cands["track_id"] == int(track)).to_numpy())
            if hit.size == 0:
                raise ConfigError(f"ego {rec}/{track} is not a candidate vehicle of the dataset")
            i = int(hit[0])
        else:
            i = int(self.np_random.integers(len(cands)))
        seg = np.array([cands["seg"].iloc[i]], dtype=np.int64)
        self._sim = BatchSim(self.log, seg, self.schema, agents=self.agents, idm=self.idm,
                             world_range=self.world_range, limits=self.limits)
        self._sim.warmup()
        return self._sim.window[0].copy(), self._info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        sim = self._sim
        if sim is None or not sim.alive[0]:
            raise RuntimeError("step() called before reset() or after the episode ended")
        a = np.asarray(action, dtype=np.float64).reshape(1, 2)  # the simulator limits it
        x0 = float(sim.x[0])
        sim.step(a)
        collided = bool(sim.metrics.last_collided[0])
        offroad = bool(sim.metrics.last_offroad[0])
        reward = self.progress_weight * (float(sim.x[0]) - x0)
        reward -= self.collision_penalty * collided + self.offroad_penalty * offroad
        terminated = collided or offroad
        truncated = not terminated and not bool(sim.alive[0])
        return sim.window[0].copy(), float(reward), terminated, truncated, self._info()
