"""Calibrated IDM: the classic data-light baseline of traffic engineering.

Longitudinal: the Intelligent Driver Model (Treiber, Hennecke & Helbing 2000),
    a = a_max [1 - (v / v0)^delta - (s* / s)^2],  s* = s0 + v T + v dv / (2 sqrt(a_max b)),
with s the bumper gap to the leader and dv the closing speed. Its five parameters
(v0, T, s0, a_max, b; delta fixed at 4 as usual) are fitted to the target's training vehicles
by bounded least squares, in one of two ways (docs/models.md, "Calibrated IDM"):

* ``one-step``: on the recorded actions, what a regression on the samples gives;
* ``spacing``: on the spacing of the follower simulated in closed loop behind its logged leader
  (Kesting & Treiber 2008), as traffic engineers calibrate car-following models (published
  calibration errors on NGSIM-type data: 11-29 %).

Lateral: lane keeping, a PD law towards the lane centre, ay = -k_p offset - k_d vy, with its two
gains fitted the same way when the schema has the lane state (0 otherwise).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from dlirl.errors import ConfigError, DataFormatError, DlirlError, ModelFileError
from dlirl.features.samples import Samples
from dlirl.features.schema import FeatureSchema
from dlirl.models import limits
from dlirl.models.format import header, model_schema, provenance, write_model_json
from dlirl.models.policy import Observation

#: (lower, upper) bounds of the fitted parameters, SI units.
BOUNDS: dict[str, tuple[float, float]] = {
    "v0": (1.0, 60.0),  # m/s, desired speed
    "T": (0.3, 4.0),  # s, desired time headway
    "s0": (0.5, 10.0),  # m, jam distance
    "a_max": (0.2, 5.0),  # m/s², maximum acceleration
    "b": (0.3, 6.0),  # m/s², comfortable deceleration
}
DELTA = 4.0  # acceleration exponent
A_MIN = -9.0  # m/s², hardest braking IDM may ask for


@dataclass(frozen=True)
class IDMParams:
    """The one IDM parameter set, SI units, for both uses of the model: the calibrated baseline
    (IDMPolicy: v0 ... b fitted, with the lane-keeping gains) and the simulator's reactive
    followers (dlirl.sim.idm: each follower's own highest logged speed replaces v0, floored
    at v0_min; capture_range and max_followers choose the followers). The defaults are the
    usual textbook values and the followers' defaults (docs/simulator.md)."""

    v0: float = 30.0  # m/s, desired speed
    T: float = 1.5  # s, desired time headway
    s0: float = 2.0  # m, jam distance (minimum gap)
    a_max: float = 1.0  # m/s², maximum acceleration
    b: float = 1.5  # m/s², comfortable deceleration
    delta: float = DELTA  # 1, acceleration exponent
    max_decel: float = -A_MIN  # m/s², IDM braking is clipped here (IDM diverges as the gap -> 0)
    k_p: float = 0.0  # 1/s², lane-keeping gain on the lateral offset
    k_d: float = 0.0  # 1/s, damping gain on the lateral speed
    v0_min: float = 1.0  # m/s, followers: floor of the desired speed
    capture_range: float = 100.0  # m, followers: this close behind the ego in its lane
    max_followers: int = 4  # followers per ego; further candidates keep replaying their log

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


#: The fields an IDMPolicy drives with, and so those its model.json holds under "params"
#: (v0_min, capture_range and max_followers are the simulator's followers' alone).
POLICY_FIELDS = ("v0", "T", "s0", "a_max", "b", "delta", "max_decel", "k_p", "k_d")


def idm_formula(v: np.ndarray, gap: np.ndarray, closing: np.ndarray, *, v0: float | np.ndarray,
                T: float, s0: float, a_max: float, b: float, delta: float = DELTA,
                a_min: float = A_MIN) -> np.ndarray:
    """The IDM acceleration (m/s²): speeds ``v``, bumper gaps ``gap`` to the leader (NaN = no
    leader: the free-road term alone), closing speeds ``closing`` (v - v_leader); clipped to
    [a_min, a_max] since IDM diverges as the gap goes to 0."""
    v = np.maximum(v, 0.0)
    free = 1.0 - (v / v0) ** delta
    has_leader = np.isfinite(gap)
    s = np.where(has_leader, np.maximum(gap, 1e-3), 1.0)
    dv = np.where(has_leader, np.nan_to_num(closing), 0.0)
    s_star = s0 + np.maximum(v * T + v * dv / (2.0 * np.sqrt(a_max * b)), 0.0)
    interaction = np.where(has_leader, (s_star / s) ** 2, 0.0)
    return np.clip(a_max * (free - interaction), a_min, a_max)


def idm_acceleration(v: np.ndarray, gap: np.ndarray, closing: np.ndarray,
                     p: IDMParams) -> np.ndarray:
    """IDM acceleration for speeds ``v`` with the parameters ``p``."""
    return idm_formula(v, gap, closing, v0=p.v0, T=p.T, s0=p.s0, a_max=p.a_max, b=p.b,
                       delta=p.delta, a_min=-p.max_decel)


class IDMPolicy:
    """A Policy: IDM longitudinally, PD lane keeping laterally."""

    kind = "idm"

    def __init__(self, params: IDMParams, schema: FeatureSchema,
                 meta: dict[str, Any] | None = None) -> None:
        self.params = params
        self.schema = schema
        self.meta = dict(meta or {})
        self._ivx = schema.index("vx")
        self._ioff = schema.index("lane_offset") if "lane_offset" in schema.columns else None
        # lane keeping needs the lane state; without it (car-following) ay stays 0
        self._ivy = schema.index("vy") if self._ioff is not None else -1

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        last = obs.states[:, -1, :].astype(np.float64)
        ax = idm_acceleration(last[:, self._ivx], obs.gaps[:, 0].astype(np.float64),
                              obs.closing_speeds[:, 0].astype(np.float64), self.params)
        if self._ioff is None:
            ay = np.zeros_like(ax)
        else:
            vy = last[:, self._ivy] if self._ivy is not None else 0.0
            ay = -self.params.k_p * last[:, self._ioff] - self.params.k_d * vy
        out = np.stack([ax, ay], axis=1)
        if stochastic:
            rng = rng or np.random.default_rng()
            std = np.asarray(self.meta.get("residual_std", [0.0, 0.0]), dtype=np.float64)
            out = out + rng.normal(size=out.shape) * std
        return out.astype(np.float32)

    def save(self, path: str | Path) -> Path:
        """Write the model folder: model.json alone (five numbers and two gains, no tensors)."""
        params = {k: getattr(self.params, k) for k in POLICY_FIELDS}
        return write_model_json(path, {**header(self.kind), "params": params,
                                       "schema": self.schema.to_json(), **self.meta})

    @classmethod
    def load(cls, path: Path, meta: dict[str, Any]) -> IDMPolicy:
        """The ``idm`` kind of model folder (dlirl.models.checkpoint's registry): load_idm."""
        return load_idm(path, meta)

    def policy(self) -> IDMPolicy:
        """This model as a dlirl.models.policy.Policy: itself."""
        return self


#: Bounds of the lane-keeping gains (and of any parameter without a BOUNDS entry) at load.
MAX_GAIN = 1e3
#: Bounds at load of the IDM parameters that are not fitted (SI units).
FIXED_BOUNDS: dict[str, tuple[float, float]] = {"delta": (1.0, 10.0), "max_decel": (0.5, 20.0)}


def load_idm(path: Path, doc: dict[str, Any]) -> IDMPolicy:
    """Loader for the ``idm`` kind of model folder (registered with the checkpoint loader).

    Every parameter must be a finite number, inside BOUNDS or FIXED_BOUNDS where it has bounds
    (the lane-keeping gains in [0, MAX_GAIN]), and ``residual_std`` two finite numbers >= 0: ModelFileError
    naming the key otherwise, never a traceback at use."""
    where = f"{path / 'model.json'}"
    params = doc.get("params")
    if not isinstance(params, dict):
        raise ModelFileError(f"{where}: 'params' must be an object, got {type(params).__name__}")
    unknown = sorted(set(params) - set(POLICY_FIELDS))
    if unknown:
        raise ModelFileError(f"{where}: unknown IDM parameter {unknown[0]!r}")
    try:
        for key, value in params.items():
            lo, hi = BOUNDS.get(key) or FIXED_BOUNDS.get(key, (0.0, MAX_GAIN))
            limits.number(value, f"params.{key}", lo, hi)
        std = doc.get("residual_std", [0.0, 0.0])
        if not isinstance(std, list) or len(std) != 2:
            raise ConfigError(f"residual_std must be a list of 2 numbers, got {std!r}"[:120])
        for v in std:
            limits.number(v, "residual_std", 0.0, 1e3)
    except ConfigError as exc:
        raise ModelFileError(f"{where}: {exc}") from None
    schema = model_schema(doc, path)
    values: dict[str, Any] = {k: float(v) for k, v in params.items()}
    return IDMPolicy(IDMParams(**values), schema,
                     provenance(doc))


CALIBRATION_METHODS = ("one-step", "spacing")
MIN_EPISODE_STEPS = 10  # decision steps behind one leader for a spacing-calibration episode
LEADER_JUMP = 0.5  # m: a gap that jumps by more than its closing speed explains = a new leader


@dataclass
class Episodes:
    """Car-following episodes padded to [E, T]: the follower's logged speed ``v``, the bumper
    gap ``gap`` and the leader's speed ``v_lead`` per decision step, ``valid`` where the
    episode has the step. Rebuilt from samples alone: in the resampled log a vehicle moves
    v_{k+1}·dt per step, so the leader's position is the follower's plus the gap."""

    v: np.ndarray
    gap: np.ndarray
    v_lead: np.ndarray
    valid: np.ndarray
    dt: float

    def __len__(self) -> int:
        return int(self.v.shape[0])


def car_following_episodes(samples: Samples, *, min_steps: int = MIN_EPISODE_STEPS) -> Episodes:
    """The runs of consecutive decision steps of one vehicle behind one leader, at least
    ``min_steps`` steps long. A run ends where the vehicle's samples skip a step, the leader
    is absent, or the gap jumps by more than ``LEADER_JUMP`` beyond what the closing speed
    explains (a cut-in or the leader leaving)."""
    schema = samples.schema
    dt = schema.dt
    order = np.lexsort((samples.t, samples.track_id, samples.recording_id))
    v = samples.states[order, -1, schema.index("vx")].astype(np.float64)
    gap = samples.gaps[order, 0].astype(np.float64)
    v_lead = v - samples.closing_speeds[order, 0].astype(np.float64)
    t = samples.t[order]
    key = samples.vehicle_keys()[order]
    ok = np.isfinite(gap) & np.isfinite(v_lead)
    same = (key[1:] == key[:-1]) & (np.abs(np.diff(t) - dt) < 1e-3 * dt)
    expected = gap[:-1] + (v_lead[1:] - v[1:]) * dt
    cont = same & ok[1:] & ok[:-1] & (np.abs(gap[1:] - expected) <= LEADER_JUMP)
    start = np.flatnonzero(np.r_[True, ~cont])
    length = np.diff(np.r_[start, v.size])
    keep = ok[start] & (length >= min_steps + 1)  # min_steps steps need min_steps + 1 frames
    start, length = start[keep], length[keep]
    n_max = int(length.max()) if length.size else 0
    idx = start[:, None] + np.arange(n_max)[None, :]
    valid = np.arange(n_max)[None, :] < length[:, None]
    idx = np.where(valid, idx, 0)
    return Episodes(v=np.where(valid, v[idx], 0.0), gap=np.where(valid, gap[idx], 0.0),
                    v_lead=np.where(valid, v_lead[idx], 0.0), valid=valid, dt=dt)


def spacing_errors(ep: Episodes, p: IDMParams) -> np.ndarray:
    """Simulated minus logged gap [E, T] (m, 0 outside the episodes) of IDM ``p`` driving each
    episode's follower from its logged start behind its logged leader. The integrator is the
    simulator's: v += a·dt (not below 0), then x += v·dt; it loops over time steps only."""
    n_e, n_t = ep.v.shape
    err = np.zeros((n_e, n_t))
    v = ep.v[:, 0].copy()
    d = np.zeros(n_e)  # simulated minus logged gap = logged minus simulated position
    for k in range(n_t - 1):
        gap = ep.gap[:, k] + d
        acc = idm_acceleration(v, gap, v - ep.v_lead[:, k], p)
        v = np.maximum(v + acc * ep.dt, 0.0)
        d = np.where(ep.valid[:, k + 1], d + (ep.v[:, k + 1] - v) * ep.dt, d)
        err[:, k + 1] = d
    return np.where(ep.valid, err, 0.0)


def spacing_rmse(ep: Episodes, p: IDMParams) -> float:
    """RMSE (m) of the simulated gap over every step of the episodes after their first."""
    n = int(ep.valid[:, 1:].sum())
    return float(np.sqrt((spacing_errors(ep, p) ** 2).sum() / n)) if n else float("nan")


def calibrate_idm(train: Samples, *, lateral: bool = True, method: str = "one-step") -> IDMPolicy:
    """Fit IDM (and the lane-keeping gains) to ``train``.

    ``method="one-step"``: bounded least squares (scipy's trust-region reflective) on the
    one-step action error. ``method="spacing"``: bounded least squares on the spacing error of
    the follower simulated behind its logged leader over every car-following episode of
    ``train`` (``car_following_episodes``), started from the one-step fit and from the
    default guess, the better kept. The lane-keeping gains are fitted on the one-step lateral
    error either way. model.json records the method and both error measures.
    """
    if method not in CALIBRATION_METHODS:
        raise ConfigError(f"IDM calibration method: unknown value {method!r} "
                         f"(known: {', '.join(CALIBRATION_METHODS)})")
    if len(train) < 10:
        raise DlirlError(f"IDM calibration needs at least 10 samples, got {len(train)}")
    schema = train.schema
    last = train.states[:, -1, :].astype(np.float64)
    v = last[:, schema.index("vx")]
    gap = train.gaps[:, 0].astype(np.float64)
    closing = train.closing_speeds[:, 0].astype(np.float64)
    ax = train.actions[:, 0].astype(np.float64)
    names = list(BOUNDS)
    lo = np.array([BOUNDS[n][0] for n in names])
    hi = np.array([BOUNDS[n][1] for n in names])
    v_hi = float(np.quantile(v, 0.95))
    x0 = np.clip(np.array([max(v_hi * 1.05, 2.0), 1.5, 2.0, 1.0, 1.5]), lo, hi)

    def residual(theta: np.ndarray) -> np.ndarray:
        p = IDMParams(**dict(zip(names, theta, strict=True)))
        return idm_acceleration(v, gap, closing, p) - ax

    # Robust (soft-L1) loss: cut-ins leave gaps of a few metres that drivers accept while IDM
    # brakes hard; a plain L2 fit lets those few samples drag every parameter to a bound.
    fit = least_squares(residual, x0, bounds=(lo, hi), method="trf", x_scale="jac",
                        loss="soft_l1", f_scale=0.5, max_nfev=200)
    theta = fit.x
    episodes = car_following_episodes(train)
    if method == "spacing":
        if len(episodes) == 0:
            raise DataFormatError(f"IDM spacing calibration needs car-following episodes of at least "
                                  f"{MIN_EPISODE_STEPS} decision steps behind one leader; the "
                                  f"{len(train)} samples have none")
        theta = _fit_spacing(episodes, names, [theta, x0], lo, hi)
    fitted: dict[str, Any] = dict(zip(names, (float(t) for t in theta), strict=True))
    k_p = k_d = 0.0
    res_y = train.actions[:, 1].astype(np.float64)
    if lateral and "lane_offset" in schema.columns:
        off = last[:, schema.index("lane_offset")]
        vy = last[:, schema.index("vy")]
        # Linear least squares for ay = -k_p off - k_d vy; gains kept non-negative (stable).
        A = np.stack([-off, -vy], axis=1)
        sol, *_ = np.linalg.lstsq(A, res_y, rcond=None)
        k_p, k_d = (float(max(g, 0.0)) for g in sol)
        res_y = res_y - A @ np.array([k_p, k_d])
    params = IDMParams(**fitted, k_p=k_p, k_d=k_d)
    res_x = residual(theta)
    meta = {
        "calibration": method,
        "residual_std": [float(np.std(res_x)), float(np.std(res_y))],
        "one_step_rmse_ax": float(np.sqrt(np.mean(res_x**2))),
        "spacing_rmse_m": spacing_rmse(episodes, params) if len(episodes) else None,
        "car_following_episodes": len(episodes),
        "n_samples": len(train),
        "trainable_parameters": len(names) + (2 if lateral else 0),
    }
    return IDMPolicy(params, schema, meta)


def _fit_spacing(ep: Episodes, names: list[str], starts: list[np.ndarray], lo: np.ndarray,
                 hi: np.ndarray) -> np.ndarray:
    """The IDM parameters (in ``names`` order) of least spacing RMSE from the best of ``starts``."""
    n = max(int(ep.valid[:, 1:].sum()), 1)

    def residual(theta: np.ndarray) -> np.ndarray:
        p = IDMParams(**dict(zip(names, theta, strict=True)))
        return spacing_errors(ep, p)[:, 1:][ep.valid[:, 1:]] / np.sqrt(n)

    best: Any = None
    for x0 in starts:
        # finite-difference steps of 1e-3 relative: the clipped IDM is only piecewise smooth
        fit = least_squares(residual, np.clip(x0, lo, hi), bounds=(lo, hi), method="trf",
                            x_scale="jac", diff_step=1e-3, max_nfev=200)
        if best is None or fit.cost < best.cost:
            best = fit
    return np.asarray(best.x, dtype=np.float64)
