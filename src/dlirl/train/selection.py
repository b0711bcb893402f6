"""Model selection by driving: a policy's closed-loop score on fixed validation egos.

A validation loss on recorded actions cannot choose the epoch: more epochs of one-step cloning
lower it while the model drives worse (BENCHMARKS.md, "Car following on I-80"), and the
inverse-TD part of the DLIRL loss grows with Ψ. ``ClosedLoopValidator`` drives the
deterministic policy in the log-replay simulator instead and scores what a user relies on, in
metres, whose scale does not drift with the model. See docs/models.md, "Model selection".
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import pandas as pd

from dlirl.data.dataset import Dataset
from dlirl.errors import ConfigError, DataFormatError
from dlirl.features.schema import FeatureSchema
from dlirl.models.policy import Policy

#: Metres added to an ego's error when it runs into the vehicle ahead (beyond what its own log
#: does): a crash costs as much as drifting 20 m from the log, about the spacing RMSE of
#: driving at constant velocity on the built-in I-80 test egos (21 m, BENCHMARKS.md).
COLLISION_PENALTY_M = 20.0
#: At most this many validation egos, a seeded choice: enough to rank epochs, cheap per epoch.
VALIDATION_EGOS = 20
#: With fewer validation egos the score says little: no early stopping, a fixed number of
#: epochs, the last kept (``usable`` is False; docs/models.md).
MIN_VALIDATION_EGOS = 2
#: The history key of the epoch criterion under closed-loop selection (lower is better).
CRITERION = "val_closed_loop"
#: Seconds of log kept around the egos' span when the dataset is cut to their time window.
_MARGIN_S = 5.0


def _keys(df: pd.DataFrame) -> np.ndarray:
    return (df["recording_id"].astype(str) + "/" + df["track_id"].astype(str)).to_numpy()


class ClosedLoopValidator:
    """The closed-loop validation score of a policy (lower is better), a ``validate=`` of
    ``train_archetype`` and ``train_localized``.

    ``vehicles`` ("recording/track" keys, e.g. the validation split's; None = every vehicle)
    are replayed once; of those long enough to start, a seeded choice of at most ``egos``
    become the fixed validation egos. Each call drives them with the policy's deterministic
    action, every other vehicle replaying its log (``dlirl.sim.simulate``, agents="log"), and
    scores

        error (m) + ``collision_penalty`` x (at-fault egos / egos)

    where the error is the mean ADE (m) or, with ``longitudinal_only`` (the policy's ay held at
    0, as the experiments drive such data), the spacing RMSE: the RMSE of the logged minus the
    simulated position over the frames where the log follows a leader (with logged neighbours
    that is the simulated minus the logged gap), over every simulated frame where the log has
    no leader at all. An at-fault ego ran into the vehicle ahead; one whose log already
    overlaps there (measurement noise) is not counted, so the log replayed scores 0. The
    figures of the last call are in ``last``.
    """

    def __init__(self, dataset: Dataset, vehicles: Iterable[str] | None = None, *,
                 egos: int = VALIDATION_EGOS, seed: int = 0, longitudinal_only: bool = False,
                 collision_penalty: float = COLLISION_PENALTY_M,
                 schema: FeatureSchema | None = None) -> None:
        from dlirl.sim.drives import reference_drives

        if egos < 1:
            raise ConfigError(f"egos: expected a positive number, got {egos}")
        if not collision_penalty >= 0:
            raise ConfigError(f"collision_penalty must be >= 0, not {collision_penalty!r}")
        self.schema = schema or FeatureSchema()
        self.longitudinal_only = longitudinal_only
        self.collision_penalty = float(collision_penalty)
        self.last: dict[str, float] = {}
        keys = sorted(set(_keys(dataset.tracks).tolist()) if vehicles is None
                      else {str(k) for k in vehicles})
        self.egos: list[str] = []
        self.dataset = dataset
        if not keys:
            return
        ds = self._cut(dataset, keys)
        try:
            _, replay = reference_drives(ds, keys, self.schema)
        except DataFormatError:  # not one of them is long enough to start
            return
        started = replay.per_ego[replay.per_ego["steps"] > 0]
        able = sorted(_keys(started).tolist())
        if not able:
            return
        rng = np.random.default_rng(seed)
        self.egos = sorted(rng.choice(able, size=min(egos, len(able)), replace=False).tolist())
        self.dataset = self._cut(ds, self.egos)
        drives, replay = reference_drives(self.dataset, self.egos, self.schema)
        drives = drives[drives["simulated"].to_numpy(bool)]
        self._log = pd.DataFrame({"key": _keys(drives), "step": self._step(drives),
                                  "x_log": drives["x"].to_numpy(np.float64),
                                  "led": np.isfinite(drives["gap_front"].to_numpy(np.float64))})
        self._log_at_fault = dict(zip(_keys(replay.per_ego),
                                      replay.per_ego["collision_ahead"].to_numpy(bool),
                                      strict=True))

    @property
    def usable(self) -> bool:
        """Enough validation egos to choose an epoch by (MIN_VALIDATION_EGOS)."""
        return len(self.egos) >= MIN_VALIDATION_EGOS

    def _step(self, df: pd.DataFrame) -> np.ndarray:
        """A key per decision frame, in half decision steps: an ego whose decision grid sits
        half a step off the whole seconds (t = 172.5, 172.7, ... at 5 Hz) would get repeated
        keys from rint(t x rate), which rounds halves to even."""
        return np.rint(df["t"].to_numpy(np.float64) * self.schema.decision_rate_hz * 2
                       ).astype(np.int64)

    @staticmethod
    def _cut(ds: Dataset, keys: list[str]) -> Dataset:
        """The recordings and time span of the vehicles ``keys`` (with a margin): every vehicle
        that can share a frame with them, so that driving them there is driving them in ``ds``."""
        k = _keys(ds.tracks)
        rows = ds.tracks.loc[np.isin(k, keys)]
        if rows.empty:
            return ds
        return ds.filter(recordings=sorted(set(rows["recording_id"].astype(str))),
                         t_min=float(rows["t"].min()) - _MARGIN_S,
                         t_max=float(rows["t"].max()) + _MARGIN_S)

    def evaluate(self, policy: Policy) -> dict[str, float]:
        """The figures of ``policy`` on the validation egos: ``score``, ``ade_m``,
        ``spacing_rmse_m``, ``at_fault`` (count), ``egos``, ``min_speed_mps``."""
        from dlirl.models.policy import LongitudinalOnly
        from dlirl.sim import simulate

        if not self.egos:
            raise ConfigError("closed-loop validation has no validation egos (no vehicle of the "
                              "validation split is long enough to start)")
        s = policy.schema
        if s.window != self.schema.window or s.decision_rate_hz != self.schema.decision_rate_hz:
            raise ConfigError(f"closed-loop validation: the policy's window {s.window} at "
                              f"{s.decision_rate_hz:g} Hz differs from the validator's "
                              f"{self.schema.window} at {self.schema.decision_rate_hz:g} Hz")
        driven: Policy = LongitudinalOnly(policy) if self.longitudinal_only else policy
        res = simulate(driven, self.dataset, egos=self.egos, agents="log", progress=False)
        pe = res.per_ego
        ran = pe["steps"].to_numpy() > 0
        ade = float(pe.loc[ran, "ade_m"].mean()) if ran.any() else float("nan")
        log_fault = np.array([self._log_at_fault.get(k, False) for k in _keys(pe)])
        at_fault = int((pe["collision_ahead"].to_numpy(bool) & ~log_fault).sum())
        tr = res.rollouts.tracks
        tr = tr.loc[tr["simulated"].to_numpy(bool)]
        sim = pd.DataFrame({"key": _keys(tr), "step": self._step(tr),
                            "x": tr["x"].to_numpy(np.float64)})
        m = sim.merge(self._log, on=["key", "step"], how="inner", validate="one_to_one")
        err = (m["x_log"] - m["x"]).to_numpy()
        led = m["led"].to_numpy(bool)
        pick = err[led] if led.any() else err
        spacing = float(np.sqrt(np.mean(pick ** 2))) if pick.size else float("nan")
        error = spacing if self.longitudinal_only else ade
        n = len(self.egos)
        figures = {"score": error + self.collision_penalty * at_fault / n, "ade_m": ade,
                   "spacing_rmse_m": spacing, "at_fault": float(at_fault), "egos": float(n),
                   "min_speed_mps": float(tr["vx"].min()) if len(tr) else float("nan")}
        self.last = figures
        return figures

    def __call__(self, policy: Policy) -> float:
        return self.evaluate(policy)["score"]


def epoch_selection(validate: Callable[[Policy], float] | None, model: Any
                    ) -> tuple[Callable[[], dict[str, float]] | None, bool]:
    """What ``dlirl.train.loop.fit`` gets for a trainer's ``validate``: the epoch's figures
    (``CRITERION`` = ``validate(model.policy())``, plus a ClosedLoopValidator's figures as
    ``val_<name>``), and whether to train a fixed number of epochs instead (a
    ClosedLoopValidator with fewer than MIN_VALIDATION_EGOS egos: nothing to select by)."""
    if validate is None:
        return None, False
    if isinstance(validate, ClosedLoopValidator) and not validate.usable:
        return None, True

    def figures() -> dict[str, float]:
        score = float(validate(model.policy()))
        extra = validate.last if isinstance(validate, ClosedLoopValidator) else {}
        return {CRITERION: score, **{f"val_{k}": v for k, v in extra.items() if k != "score"}}

    return figures, False
