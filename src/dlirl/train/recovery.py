"""Training that survives its own mistakes: recovery samples for the states a cloned policy
drifts into (docs/models.md, "Recovery training").

One-step behaviour cloning only ever sees the logged states; in closed loop the model's own
errors take it elsewhere, where nothing taught it to come back. Two methods add samples of such
states with recovery targets (``recovery=`` of ``train_archetype`` and ``train_localized``):

* ``perturb``: perturbed histories (ChauffeurNet, Bansal et al. 2018). A seeded share of the
  training samples gets a copy in which the ego's speed deviates from the log by a smooth ramp
  that grows into frame t, with its position (gaps, relative speeds, headways, TTCs) and its
  previous action moved consistently, recomputed in state space (``shift_states``).
* ``dagger``: DAgger-style aggregation (Ross et al. 2011). Between epochs the current policy
  drives training vehicles in the log-replay simulator; the states it visits join the
  training set.

``perturb+unroll`` trains on the perturbed histories and adds the multi-step loss of
dlirl.train.unroll (``unroll``) to every minibatch (or every k-th, ``unroll_every``).

Both label with one rule (``recovery_targets``), spacing- and speed-based, not "return to the
logged position" (which teaches catch-up surges): the logged action plus the change that a
car-following model makes for the changed gap and speeds, a* = a_log + IDM(s) - IDM(s_log),
with an IDM calibrated on the training samples, clipped to the simulator's action box and to
zero speed; the lateral action stays the logged one. Augmented samples have no human next
action: ``has_next`` is False, which keeps them out of the inverse-TD term. ``recalibrate``
(w) never sees them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dlirl.errors import ConfigError, DlirlError
from dlirl.features.samples import Samples
from dlirl.features.schema import (
    DIRECTIONS,
    GAP_MAX,
    LONGITUDINAL_DIRECTIONS,
    TTC_ABSENT,
    FeatureSchema,
)
from dlirl.features.state import state_headway, ttc_from_gaps
from dlirl.models.idm import IDMParams, calibrate_idm, idm_acceleration
from dlirl.models.policy import Policy
from dlirl.train.choices import RECOVERY_METHODS, recovery_parts

if TYPE_CHECKING:
    from dlirl.data.dataset import Dataset

__all__ = [
    "RECOVERY_METHODS",
    "Recovery",
    "RecoveryOptions",
    "check_recovery",
    "dagger_samples",
    "labelling_idm",
    "perturbed_samples",
    "recovery_targets",
    "shift_states",
]
#: Methods that move the ego against its leader, so the state must hold the front gap.
NEEDS_GAP = ("perturb", "dagger", "unroll")
#: Methods that drive in the training culture's dataset.
NEEDS_DATASET = ("dagger", "unroll")

#: The labelling IDM where the training samples cannot calibrate one (dlirl.models.idm's
#: defaults: v0 30 m/s, T 1.5 s, s0 2 m, a_max 1 m/s², b 1.5 m/s²).
DEFAULT_IDM = IDMParams()
#: m: a perturbed copy whose front or back bumper gap falls below this in any frame is not kept.
MIN_PERTURBED_GAP = 1.0
_TAG = 12  # seeds the draws of this module apart from the others of a run


def check_recovery(method: str, schema: FeatureSchema, dataset: Dataset | None) -> str:
    """``method`` if it is one of RECOVERY_METHODS that ``schema`` and ``dataset`` allow;
    ConfigError (one line, naming the value and the choices) otherwise."""
    if method not in RECOVERY_METHODS:
        raise ConfigError(f"recovery: unknown method {method!r} (choose from "
                          f"{', '.join(RECOVERY_METHODS)})")
    parts = recovery_parts(method)
    if any(m in NEEDS_GAP for m in parts) and "gap_front" not in schema.columns:
        raise ConfigError(f"recovery {method!r} needs the front gap in the state (the driving or "
                          f"car-following schema); the schema {schema.name or 'given'} has none")
    if any(m in NEEDS_DATASET for m in parts) and dataset is None:
        raise ConfigError(f"recovery {method!r} drives the training vehicles in their dataset: "
                          "pass the canonical dataset (a features folder has no world)")
    return method


@dataclass(frozen=True)
class RecoveryOptions:
    """Settings of the recovery methods (defaults in brackets).

    perturb: ``share`` [0.5] of the training samples get one perturbed copy each; the ego's
    speed at frame t deviates by N(0, ``speed_std`` [2 m/s]), reached along a quadratic ramp
    that starts ``ramp_s`` [2 s] earlier (so its previous action deviates too, by at most
    2·Δv/ramp_s at t), and its position by a further N(0, ``gap_std`` [3 m]).

    dagger: ``rounds`` [2] rounds, one before each epoch from the second on; each drives up to
    ``egos`` [64] training vehicles (a seeded draw per round) to the end of their logs and
    labels up to ``steps`` [50] of each ego's visited states (a seeded draw).

    ``idm``: the labeller's IDM; None [default] calibrates it on the training samples
    (``labelling_idm``).
    """

    share: float = 0.5
    speed_std: float = 2.0
    gap_std: float = 3.0
    ramp_s: float = 2.0
    rounds: int = 2
    egos: int = 64
    steps: int = 50
    idm: IDMParams | None = None

    def check(self) -> RecoveryOptions:
        """These options, or ConfigError naming the first bad one."""
        if not 0.0 < self.share <= 1.0:
            raise ConfigError(f"recovery share must lie in (0, 1], not {self.share!r}")
        for name in ("speed_std", "gap_std"):
            if not getattr(self, name) >= 0.0:
                raise ConfigError(f"recovery {name} must be >= 0, not {getattr(self, name)!r}")
        if not self.ramp_s > 0.0:
            raise ConfigError(f"recovery ramp_s must be > 0, not {self.ramp_s!r}")
        for name in ("rounds", "egos", "steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"recovery {name} must be a positive integer, not {v!r}")
        return self

    def to_json(self, method: str) -> dict[str, Any]:
        """The options ``method`` uses."""
        keys = {"perturb": ("share", "speed_std", "gap_std", "ramp_s"),
                "dagger": ("rounds", "egos", "steps")}
        return {k: getattr(self, k) for m in recovery_parts(method) for k in keys.get(m, ())}


def labelling_idm(train: Samples) -> tuple[IDMParams, str]:
    """The IDM of the labeller: calibrated on the spacing of ``train``'s car-following episodes
    (dlirl.models.idm, "spacing"), or DEFAULT_IDM where the samples have no episode to fit;
    and which of the two it is ("spacing" | "default")."""
    try:
        return calibrate_idm(train, lateral=False, method="spacing").params, "spacing"
    except DlirlError:  # too few samples or no car-following episode
        return DEFAULT_IDM, "default"


def recovery_targets(vx: np.ndarray, gap: np.ndarray, closing: np.ndarray,
                     log_vx: np.ndarray, log_gap: np.ndarray, log_closing: np.ndarray,
                     log_ax: np.ndarray, idm: IDMParams, dt: float) -> np.ndarray:
    """Recovery target ax (m/s²) of states that differ from the logged ones: the logged action
    plus IDM's change for the changed speed ``vx``, bumper gap ``gap`` to the leader (NaN = no
    leader) and closing speed ``closing``, a* = a_log + IDM(s) - IDM(s_log); held within the
    simulator's action box and at most the braking that stops the ego within ``dt``."""
    from dlirl.sim.engine import ACTION_HIGH, ACTION_LOW

    f64 = np.float64
    a = (np.asarray(log_ax, f64) + idm_acceleration(np.asarray(vx, f64), np.asarray(gap, f64),
                                                    np.asarray(closing, f64), idm)
         - idm_acceleration(np.asarray(log_vx, f64), np.asarray(log_gap, f64),
                            np.asarray(log_closing, f64), idm))
    a = np.clip(a, ACTION_LOW[0], ACTION_HIGH[0])
    return np.maximum(a, -np.maximum(np.asarray(vx, f64), 0.0) / dt)


def ramp_profile(window: int, dt: float, ramp_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per unit of speed deviation at frame t, over the window's frames (t-W+1 .. t): the
    speed deviation (1 at t, growing as (1 + τ/ramp_s)² from 0 at τ = -ramp_s), the position
    deviation it builds up (m, the simulator's x += v·dt summed from the ramp's start) and the
    deviation of the previous action ((δv_k - δv_{k-1}) / dt)."""
    n = int(np.ceil(ramp_s / dt)) + window
    tau = (np.arange(n) - (n - 1)) * dt  # decision frames up to t, the ramp inside them
    dv = np.clip(1.0 + tau / ramp_s, 0.0, None) ** 2
    dx = np.cumsum(dv) * dt
    dax = np.diff(np.r_[0.0, dv]) / dt
    return dv[-window:], dx[-window:], dax[-window:]


def shift_states(s: Samples, dv: np.ndarray, dx: np.ndarray, dax: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States, gaps and closing speeds of ``s`` with the ego moved: speed + ``dv``, position
    (along x) + ``dx`` and previous ax + ``dax`` per sample and frame ([N, W] each), the
    neighbours where they were. Recomputes what ``compute_state`` derives from the ego's
    motion: vx, ax_prev, per longitudinal direction the gap, closing speed, headway and TTC
    (an absent neighbour keeps its fill values, vx_d = the ego's speed), and the frame-t gaps
    and closing speeds; lateral values and the alongside directions stay. A shift that takes
    a vehicle past another one is not detected here (``perturbed_samples`` drops such copies)."""
    cols = s.schema.columns
    st = np.asarray(s.states, np.float64).copy()
    gaps = np.asarray(s.gaps, np.float64).copy()
    closing = np.asarray(s.closing_speeds, np.float64).copy()
    vx = st[..., cols.index("vx")] + dv
    st[..., cols.index("vx")] = vx
    if "ax_prev" in cols:
        st[..., cols.index("ax_prev")] += dax
    for d in LONGITUDINAL_DIRECTIONS:
        ahead = d.endswith("front")
        sign = -1.0 if ahead else 1.0  # moving ahead shortens the gap to a vehicle ahead
        k = DIRECTIONS.index(d)
        gaps[:, k] += sign * dx[:, -1]  # NaN (no neighbour) stays NaN
        closing[:, k] -= sign * dv[:, -1]  # ego - leader ahead, follower - ego behind
        present = _present(st, cols, d)
        if f"gap_{d}" in cols:
            i = cols.index(f"gap_{d}")
            st[..., i] = np.where(present, np.clip(st[..., i] + sign * dx, 0.0, GAP_MAX), GAP_MAX)
        if f"rel_speed_{d}" in cols:
            i = cols.index(f"rel_speed_{d}")
            st[..., i] = np.where(present, st[..., i] - sign * dv, 0.0)
        if f"vx_{d}" in cols:
            i = cols.index(f"vx_{d}")
            st[..., i] = np.where(present, st[..., i], vx)
        if f"headway_{d}" in cols:
            st[..., cols.index(f"headway_{d}")] = state_headway(st[..., cols.index(f"gap_{d}")], vx)
        if f"ttc_{d}" in cols and f"gap_{d}" in cols:
            g = np.where(present, st[..., cols.index(f"gap_{d}")], np.nan)
            c = (st[..., cols.index(f"rel_speed_{d}")] if f"rel_speed_{d}" in cols
                 else np.zeros_like(g))
            st[..., cols.index(f"ttc_{d}")] = ttc_from_gaps(g, c)
    return st.astype(np.float32), gaps.astype(np.float32), closing.astype(np.float32)


def _present(st: np.ndarray, cols: tuple[str, ...], d: str) -> np.ndarray:
    """Where the neighbour in direction ``d`` exists, per sample and frame."""
    if f"{d}_valid" in cols:
        return st[..., cols.index(f"{d}_valid")] > 0.5
    if f"ttc_{d}" in cols:
        return st[..., cols.index(f"ttc_{d}")] != TTC_ABSENT
    return np.zeros(st.shape[:2], bool)


def perturbed_samples(train: Samples, idm: IDMParams, options: RecoveryOptions, seed: int
                      ) -> tuple[Samples, np.ndarray]:
    """Perturbed copies of a seeded share of ``train`` (RecoveryOptions), labelled with
    ``recovery_targets``, and the row of ``train`` each copy comes from. Copies whose speed
    goes below 0 or whose front or back gap falls below MIN_PERTURBED_GAP in any frame are
    dropped."""
    schema = train.schema
    rng = np.random.default_rng([seed, _TAG, 0])
    src = np.flatnonzero(rng.random(len(train)) < options.share)
    dv_end = rng.normal(0.0, options.speed_std, src.size)
    dx_off = rng.normal(0.0, options.gap_std, src.size)
    pv, px, pa = ramp_profile(schema.window, schema.dt, options.ramp_s)
    dv, dx, dax = dv_end[:, None] * pv, dv_end[:, None] * px + dx_off[:, None], dv_end[:, None] * pa
    base = train.select(src)
    states, gaps, closing = shift_states(base, dv, dx, dax)
    cols = schema.columns
    ok = np.asarray((states[..., cols.index("vx")] >= 0.0).all(axis=1), bool)
    for d in ("front", "back"):
        if f"gap_{d}" in cols:
            present = _present(base.states, cols, d)
            raw = base.states[..., cols.index(f"gap_{d}")] + (-1.0 if d == "front" else 1.0) * dx
            ok &= ~(present & (raw < MIN_PERTURBED_GAP)).any(axis=1)
    src, base = src[ok], base.select(ok)
    states, gaps, closing = states[ok], gaps[ok], closing[ok]
    vx0 = base.states[:, -1, cols.index("vx")]
    ax = recovery_targets(states[:, -1, cols.index("vx")], gaps[:, 0], closing[:, 0], vx0,
                          base.gaps[:, 0], base.closing_speeds[:, 0], base.actions[:, 0], idm,
                          schema.dt)
    return _augmented(base, states, gaps, closing, ax), src


def _augmented(log: Samples, states: np.ndarray, gaps: np.ndarray, closing: np.ndarray,
               ax: np.ndarray) -> Samples:
    """Samples of changed states with target ax and the logged ay of the samples ``log`` of the
    same vehicles and times; no next step (kept out of the inverse-TD term)."""
    actions = np.stack([ax, log.actions[:, 1]], axis=1).astype(np.float32)
    return Samples(schema=log.schema, states=states.astype(np.float32), actions=actions,
                   next_states=states.astype(np.float32), next_actions=actions.copy(),
                   has_next=np.zeros(len(log), bool), gaps=gaps.astype(np.float32),
                   closing_speeds=closing.astype(np.float32), recording_id=log.recording_id,
                   track_id=log.track_id, frame=log.frame, t=log.t)


def _step_keys(recording_id: np.ndarray, track_id: np.ndarray, t: np.ndarray, rate: float
               ) -> Any:
    import pandas as pd

    return pd.MultiIndex.from_arrays([np.asarray(recording_id).astype(str),
                                      np.asarray(track_id, np.int64),
                                      np.rint(np.asarray(t, np.float64) * rate).astype(np.int64)])


def dagger_samples(policy: Policy, dataset: Dataset, train: Samples, idm: IDMParams, *,
                   egos: int, steps: int, seed: int, round_: int = 0
                   ) -> tuple[Samples, np.ndarray]:
    """One DAgger round: ``policy`` drives up to ``egos`` vehicles of ``train`` (a seeded draw)
    in ``dataset``'s log replay (``agents="log"``; the lateral action held at 0 where the
    schema has no lane state); up to ``steps`` of each ego's visited states after its first
    decision (a seeded draw) are labelled by ``recovery_targets`` against the training sample
    of the same vehicle and time (draws seeded by (``seed``, ``round_``)). Returns the labelled samples and the row of ``train`` each
    was labelled against (visited states without such a sample are left out)."""
    from dlirl.sim.engine import simulate

    schema = train.schema
    rng = np.random.default_rng([seed, _TAG, 1, round_])
    keys = np.unique(train.vehicle_keys())
    chosen = np.sort(rng.choice(keys, size=min(egos, keys.size), replace=False))
    driver = policy
    if not schema.lane_state:
        from dlirl.models.policy import LongitudinalOnly

        driver = LongitudinalOnly(policy)
    res = simulate(driver, dataset, egos=chosen.tolist(), agents="log", progress=False,
                   seed=seed, record_states=True)
    obs = res.observed
    assert obs is not None  # record_states=True
    rate = schema.decision_rate_hz
    row = _step_keys(train.recording_id, train.track_id, train.t, rate).get_indexer(
        _step_keys(obs.recording_id, obs.track_id, obs.t, rate))
    keep = np.flatnonzero((row >= 0) & (obs.step > 0))  # step 0 is the logged state itself
    # at most ``steps`` per ego: a random rank within each ego, the lowest kept
    ego = np.unique(np.char.add(obs.recording_id[keep], obs.track_id[keep].astype(str)),
                    return_inverse=True)[1].reshape(-1)
    order = np.lexsort((rng.random(keep.size), ego))
    rank = np.empty(keep.size, np.int64)
    sorted_ego = ego[order]
    rank[order] = np.arange(keep.size) - np.searchsorted(sorted_ego, sorted_ego, side="left")
    keep = np.sort(keep[rank < steps])
    row = row[keep]
    log = train.select(row)
    states, gaps, closing = obs.states[keep], obs.gaps[keep], obs.closing_speeds[keep]
    ivx = schema.index("vx")
    ax = recovery_targets(states[:, -1, ivx], gaps[:, 0], closing[:, 0], log.states[:, -1, ivx],
                          log.gaps[:, 0], log.closing_speeds[:, 0], log.actions[:, 0], idm,
                          schema.dt)
    return _augmented(log, states, gaps, closing, ax), row


class Recovery:
    """The recovery samples of one training run, drawn into its minibatches beside the
    training rows: the pool is permuted each epoch (seeded by (seed, epoch)) and spread over
    the epoch's minibatches in proportion to their rows, so every pool sample is seen once per
    epoch, as every training sample is.

    The trainer calls ``start_epoch(e, policy)`` before epoch e; it returns True where the pool
    changed (the trainer then rebuilds its tensors of ``samples``); ``rows(n)`` gives the pool
    rows of the next minibatch of n training rows. ``source`` holds the training row each pool
    sample comes from. DAgger collects round r before epoch r (1-based: the first after one
    epoch of plain training); a run resumed at epoch e collects the rounds due by then with
    the resumed model, so it is not bit-identical to an uninterrupted one.
    """

    def __init__(self, method: str, train: Samples, *, dataset: Dataset | None, seed: int,
                 options: RecoveryOptions | None = None) -> None:
        self.method = check_recovery(method, train.schema, dataset)
        self.train, self.dataset, self.seed = train, dataset, seed
        self.options = (options or RecoveryOptions()).check()
        self.samples: Samples | None = None
        self.source = np.zeros(0, np.int64)
        self.rounds_done = 0
        self._changed = False
        self._order = np.zeros(0, np.int64)
        self._seen = self._taken = 0
        if not self.active:
            self.idm, self.idm_source = DEFAULT_IDM, "none"
        elif self.options.idm is not None:
            self.idm, self.idm_source = self.options.idm, "given"
        else:
            self.idm, self.idm_source = labelling_idm(train)
        if "perturb" in recovery_parts(self.method):
            self._add(*perturbed_samples(train, self.idm, self.options, seed))

    @property
    def active(self) -> bool:
        """Whether this module adds samples (``unroll`` is dlirl.train.unroll's)."""
        return bool({"perturb", "dagger"} & set(recovery_parts(self.method)))

    def _add(self, s: Samples, source: np.ndarray) -> None:
        self.samples = s if self.samples is None else Samples.concat([self.samples, s])
        self.source = np.r_[self.source, source].astype(np.int64)
        self._changed = True

    def states_for_statistics(self) -> np.ndarray:
        """The states the input transform is standardised on: the training samples and the
        pool known before training (the perturbed copies)."""
        if self.samples is None:
            return self.train.states
        return np.concatenate([self.train.states, self.samples.states])

    def actions_for_statistics(self) -> np.ndarray:
        """The actions a regression's targets are standardised on, likewise."""
        if self.samples is None:
            return self.train.actions
        return np.concatenate([self.train.actions, self.samples.actions])

    def start_epoch(self, epoch: int, policy: Callable[[], Policy]) -> bool:
        if self.method == "dagger" and self.dataset is not None:
            while self.rounds_done < min(epoch, self.options.rounds):
                s, src = dagger_samples(policy(), self.dataset, self.train, self.idm,
                                        egos=self.options.egos, steps=self.options.steps,
                                        seed=self.seed, round_=self.rounds_done)
                self._add(s, src)
                self.rounds_done += 1
        n = 0 if self.samples is None else len(self.samples)
        self._order = np.random.default_rng([self.seed, epoch, _TAG]).permutation(n)
        self._seen = self._taken = 0
        changed, self._changed = self._changed, False
        return changed

    def rows(self, n_batch: int) -> np.ndarray | None:
        """Pool rows for the next minibatch of ``n_batch`` training rows (None: nothing to add)."""
        if self._order.size == 0:
            return None
        self._seen += n_batch
        upto = min(round(self._seen / len(self.train) * self._order.size), self._order.size)
        out = self._order[self._taken:upto]
        self._taken = upto
        return out

    def identity(self) -> dict[str, Any]:
        """What a checkpoint of this run must match on resume (empty without recovery)."""
        if self.method == "none":
            return {}
        idm = None if self.options.idm is None else asdict(self.options.idm)
        return {"recovery": {"method": self.method, "options": self.options.to_json(self.method),
                             "idm": idm}}

    def meta(self) -> dict[str, Any]:
        """model.json's ``recovery``: the method, its options, the labelling IDM and how many
        augmented samples training used."""
        out: dict[str, Any] = {"method": self.method,
                               "augmented_samples": 0 if self.samples is None else len(self.samples)}
        if self.active:
            out["options"] = self.options.to_json(self.method)
            out["idm"] = {**asdict(self.idm), "calibration": self.idm_source}
            if self.method == "dagger":
                out["rounds_done"] = self.rounds_done
        return out
