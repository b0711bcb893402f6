"""A multi-step loss through the ego dynamics, unrolled in torch (docs/models.md, "Multi-step
loss").

One-step cloning never sees the states its own errors lead to. Here the model drives: an
episode starts at a logged state window of a training vehicle, the model's expected
longitudinal action moves the ego for H decision steps with the simulator's integration and
motion limits, the neighbours replay their logs (the vehicles the log identifies in each
direction, fixed during the unroll), and the loss compares the ego's simulated position and
speed with its log. The gradient flows through the dynamics and the state, so the model learns
what its actions do to the gaps it will see.

The states of an unroll are built by ``frame_state``, the torch twin of
``dlirl.features.state.compute_state`` for the columns that depend on the ego's longitudinal
motion (vx, ax_prev, the TTCs and neighbour values of every direction); every other column
(vy, ay_prev, the lane state) is copied from the log. On the logged trajectory it reproduces
the features' states (tests/train/test_unroll.py). Neighbours, the logged values behind each
direction and the log's own states come from the features' code path (resample,
world_from_rows, neighbour_rows, gaps_and_closing, compute_state), so no gap or headway is
defined twice.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from dlirl.data.dataset import Dataset
from dlirl.errors import ConfigError
from dlirl.features import schema as fs
from dlirl.features.extract import _run_positions
from dlirl.features.resample import resample
from dlirl.features.samples import Samples
from dlirl.features.schema import FeatureSchema
from dlirl.features.state import compute_state, gaps_and_closing, neighbour_rows, world_from_rows
from dlirl.sim.engine import MotionLimits
from dlirl.train.choices import recovery_parts

#: Decision steps of one unroll: 15 steps = 3 s at 5 Hz, two time headways of car following.
#: A speed error shows in the spacing only after a few steps (1 m/s is 0.2 m a step), and
#: the gradient through a long chain of model calls grows noisy; 3 s is where the spacing
#: error of a wrong action is clear and a batch costs about H model calls.
UNROLL_HORIZON = 15
#: Weight of the unrolled loss beside the one-step loss of the trainer (its scale is O(1),
#: as the cross-entropy and the standardised MSE are).
UNROLL_WEIGHT = 1.0
#: Episodes per minibatch.
UNROLL_BATCH = 32
#: The unrolled loss joins every k-th minibatch (counted within each epoch, from its first),
#: at k times its weight, so its gradient per epoch is the same in expectation. Its cost is
#: per step, not per episode (H chained calls of small ops: 8 episodes cost 0.7x what 32 do),
#: so fewer minibatches, not fewer episodes, make it cheaper. 1: every 2nd minibatch kept the
#: I-80 speed gain at about twice perturb's training time, every 4th only just, every 8th lost
#: it (BENCHMARKS.md, "A cheaper unrolled loss").
UNROLL_EVERY = 1
#: Error scales of the loss: (position error / 4 m)² + (speed error / 1 m/s)². With the
#: neighbours' logs fixed, the position error is the spacing error to the logged leader. At
#: 10 m the position term was too weak to pull a follower back to its gap (on the pairs of
#: tests/train/test_unroll.py it closed 1 m of 4 in 25 s; at 4 m it closes 85 %); the speed
#: term still weighs more per unit, so a gap is closed without a surge.
POSITION_SCALE = 4.0
SPEED_SCALE = 1.0
#: Std of the perturbation of an episode's start: the ego's logged window shifted by a
#: position (m) and a speed (m/s) offset (its speeds and positions stay consistent), so that
#: the unroll also shows states off the log and what brings the ego back.
START_SHIFT_M = 2.0
START_SPEED_MPS = 0.5

_D = {d: k for k, d in enumerate(fs.DIRECTIONS)}
_ALONGSIDE = tuple(d for d in fs.DIRECTIONS if "alongside" in d)

ActionFn = Callable[[torch.Tensor], torch.Tensor]


def check_unroll(schema: FeatureSchema, dataset: Dataset | None) -> None:
    """ConfigError unless the unrolled loss can run on ``schema`` and ``dataset``: it needs a
    schema with the front gap (``driving``, ``car-following``) and the training culture's
    Dataset for the logged neighbours."""
    if "gap_front" not in schema.columns:
        raise ConfigError(f"recovery 'unroll' needs a schema with the front gap (driving or "
                          f"car-following), not {schema.name or list(schema.columns)!r}")
    if dataset is None:
        raise ConfigError("recovery 'unroll' needs dataset=, the training culture's Dataset")


@dataclass
class Episodes:
    """The resampled log of a dataset as torch arrays, per row (canonical order), and the
    first rows of every episode of W + H decision steps of the chosen vehicles.

    ``nb_*`` [N, 8]: the logged x, half length, vx and ax_prev of the neighbour the log
    identifies per direction (without the sensing range, which ``frame_state`` applies to the
    simulated ego), ``nb_known`` whether there is one; ``lat_gap``/``lat_closing`` the logged
    lateral gap and closing speed of the two alongside directions (they do not depend on the
    ego's longitudinal motion); ``values`` [N, F] the log's states (``compute_state``).
    """

    schema: FeatureSchema
    horizon: int
    x: torch.Tensor
    vx: torch.Tensor
    ax_prev: torch.Tensor
    half_length: torch.Tensor
    values: torch.Tensor
    nb_known: torch.Tensor
    nb_x: torch.Tensor
    nb_half_length: torch.Tensor
    nb_vx: torch.Tensor
    nb_ax: torch.Tensor
    lat_gap: torch.Tensor
    lat_closing: torch.Tensor
    starts: torch.Tensor  # int64 [E]
    keys: np.ndarray  # str [N], 'recording/track' per row

    @property
    def length(self) -> int:
        """Decision steps of an episode: the window and the horizon."""
        return self.schema.window + self.horizon

    @classmethod
    def build(cls, dataset: Dataset, keys: np.ndarray, schema: FeatureSchema, *, horizon: int,
              device: str | torch.device = "cpu") -> Episodes:
        """Episodes of the vehicles ``keys`` ('recording/track', as ``Samples.vehicle_keys``)
        of ``dataset``; ConfigError where none of them has W + H consecutive decision steps."""
        if horizon < 1:
            raise ConfigError(f"unroll horizon must be >= 1 decision step, not {horizon}")
        rs = resample(dataset, schema.decision_rate_hz)
        world = world_from_rows(rs, dataset.meta)
        values = compute_state(world, schema).values
        nb = neighbour_rows(world, sensing_range=None)
        lat_gap, lat_closing = gaps_and_closing(world, nb)
        known = nb >= 0
        j = np.where(known, nb, 0)
        pos, run_length, _ = _run_positions(rs)
        row_keys = (rs["recording_id"].astype(str) + "/" + rs["track_id"].astype(str)).to_numpy()
        n_steps = schema.window + horizon
        ok = np.isin(row_keys, np.asarray(keys, dtype=str)) & (pos + n_steps <= run_length)
        starts = np.flatnonzero(ok)
        if starts.size == 0:
            raise ConfigError(f"no training vehicle has {n_steps} consecutive decision steps "
                              f"(window {schema.window} + unroll horizon {horizon}) in the "
                              "dataset: use a shorter horizon")
        x = world.x
        half = world.length / 2.0

        def t(a: np.ndarray, dtype: torch.dtype = torch.float64) -> torch.Tensor:
            return torch.tensor(a, dtype=dtype, device=device)

        return cls(schema=schema, horizon=horizon, x=t(x), vx=t(world.vx),
                   ax_prev=t(world.ax_prev), half_length=t(half),
                   values=t(values.astype(np.float64)), nb_known=t(known, torch.bool),
                   nb_x=t(x[j]), nb_half_length=t(half[j]), nb_vx=t(world.vx[j]),
                   nb_ax=t(world.ax_prev[j]), lat_gap=t(np.nan_to_num(lat_gap)),
                   lat_closing=t(np.nan_to_num(lat_closing)), starts=t(starts, torch.int64),
                   keys=row_keys)


def _safe_div(num: torch.Tensor, den: torch.Tensor, where: torch.Tensor) -> torch.Tensor:
    """num / den where ``where`` (else 0), without NaN gradients from the other rows."""
    return torch.where(where, num / torch.where(where, den, torch.ones_like(den)),
                       torch.zeros_like(num))


def frame_state(ep: Episodes, rows: torch.Tensor, x: torch.Tensor, vx: torch.Tensor,
                ax_prev: torch.Tensor) -> torch.Tensor:
    """The state values [..., F] (float64, schema order) of the ego at log rows ``rows`` when
    it is at ``x`` with speed ``vx`` and previous action ``ax_prev`` (all [...]), with the
    conventions of ``compute_state``: neighbours as the log identifies them, sensed within
    SENSING_RANGE of the ego's centre, gaps clipped to [0, GAP_MAX], TTC, headway, valid
    flags and the fill values of an absent neighbour (dlirl.features.schema). Columns that do
    not depend on the ego's longitudinal motion are the log's. Differentiable in x, vx and
    ax_prev."""
    cols = ep.schema.columns
    ego_half = ep.half_length[rows]
    per_dir: dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}

    def direction(d: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(present, gap, closing) of direction ``d``, computed once."""
        if d not in per_dir:
            k = _D[d]
            nx = ep.nb_x[rows, k]
            present = ep.nb_known[rows, k] & ((nx - x).abs() <= fs.SENSING_RANGE)
            if d in _ALONGSIDE:  # lateral: the log's
                gap, closing = ep.lat_gap[rows, k], ep.lat_closing[rows, k]
            elif d.endswith("front"):
                gap = (nx - ep.nb_half_length[rows, k]) - (x + ego_half)
                closing = vx - ep.nb_vx[rows, k]
            else:
                gap = (x - ego_half) - (nx + ep.nb_half_length[rows, k])
                closing = ep.nb_vx[rows, k] - vx
            per_dir[d] = present, gap, closing
        return per_dir[d]

    out: list[torch.Tensor] = []
    for i, c in enumerate(cols):
        if c == "vx":
            out.append(vx)
        elif c == "ax_prev":
            out.append(ax_prev)
        elif c.startswith("ttc_"):
            present, gap, closing = direction(c[4:])
            ttc = torch.clamp(_safe_div(gap, closing, closing > 0) + fs.TTC_CAP * (closing <= 0),
                              max=fs.TTC_CAP)
            ttc = torch.where(gap <= 0, torch.zeros_like(ttc), ttc)
            out.append(torch.where(present, ttc, torch.full_like(ttc, fs.TTC_ABSENT)))
        elif (d := _neighbour_direction(c)) is not None:
            present, gap, closing = direction(d)
            k = _D[d]
            g = torch.where(present, gap.clamp(0.0, fs.GAP_MAX), torch.full_like(gap, fs.GAP_MAX))
            q = c[: -len(d) - 1] if not c.endswith("_valid") else "valid"
            if q == "gap":
                v = g
            elif q == "rel_speed":
                v = torch.where(present, closing, torch.zeros_like(closing))
            elif q == "vx":
                v = torch.where(present, ep.nb_vx[rows, k], vx)
            elif q == "ax":
                v = torch.where(present, ep.nb_ax[rows, k], torch.zeros_like(vx))
            elif q == "headway":
                short = vx * fs.HEADWAY_MAX > g
                v = _safe_div(g, vx, short) + fs.HEADWAY_MAX * (~short)
            else:
                v = present.to(vx.dtype)
            out.append(v)
        else:  # vy, ay_prev, lane state: the log's
            out.append(ep.values[rows, i])
    return torch.stack(out, dim=-1)


def _neighbour_direction(column: str) -> str | None:
    """The direction of a neighbour column (``gap_front`` -> front), else None."""
    for d in sorted(fs.DIRECTIONS, key=len, reverse=True):  # left_front before front
        if column.endswith(f"_{d}") or column == f"{d}_valid":
            return d
    return None


def _straight_through(value: torch.Tensor, limited: torch.Tensor) -> torch.Tensor:
    """``limited`` in value, with the gradient of ``value``: the motion limits hold exactly,
    and a model that asks for too much still learns from the outcome."""
    return value + (limited - value).detach()


class UnrolledLoss:
    """The multi-step loss of B seeded episodes per call (module doc).

    ``__call__(action_fn)``: ``action_fn(states [B, W, F] float32) -> ax [B]`` (m/s²,
    differentiable, e.g. ``DlirlModel.expected_ax``). Each episode starts at its
    logged window, shifted by a seeded start perturbation (``start_shift`` m, ``start_speed``
    m/s std; 0 = the log), and is driven H steps with the simulator's integration
    (v += a·dt, then x += v·dt, which reproduces the resampled log on its own actions) and
    its motion limits (MotionLimits: jerk band, ax in [-8, 5] m/s², speed >= 0), applied
    straight-through. Returns mean((Δx / POSITION_SCALE)²) + mean((Δv / SPEED_SCALE)²) over
    the B × H simulated steps, and both parts. ``start_epoch(e)`` reseeds the draws from
    (seed, e), as the trainers' epochs do, so resumed runs match uninterrupted ones.
    """

    def __init__(self, dataset: Dataset, keys: np.ndarray, schema: FeatureSchema, *,
                 horizon: int = UNROLL_HORIZON, batch: int = UNROLL_BATCH, seed: int = 0,
                 start_shift: float = START_SHIFT_M, start_speed: float = START_SPEED_MPS,
                 device: str | torch.device = "cpu") -> None:
        check_unroll(schema, dataset)
        if batch < 1:
            raise ConfigError(f"unroll batch must be >= 1 episode, not {batch}")
        if not (start_shift >= 0 and start_speed >= 0):
            raise ConfigError(f"unroll start perturbation must be >= 0, not "
                              f"({start_shift}, {start_speed})")
        self.episodes = Episodes.build(dataset, keys, schema, horizon=horizon, device=device)
        self.batch, self.seed = batch, seed
        self.start_shift, self.start_speed = start_shift, start_speed
        self.limits = MotionLimits()
        self.start_epoch(0)

    def start_epoch(self, epoch: int) -> None:
        self.rng = np.random.default_rng([self.seed, epoch, 12])

    def draw(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The first rows [B] of the next B episodes and their start offsets (m, m/s) [B]."""
        ep = self.episodes
        pick = self.rng.integers(0, ep.starts.numel(), self.batch)
        dx = self.rng.normal(0.0, 1.0, self.batch) * self.start_shift
        dv = self.rng.normal(0.0, 1.0, self.batch) * self.start_speed
        dev = ep.x.device
        return (ep.starts[torch.from_numpy(pick).to(dev)],
                torch.from_numpy(dx).to(dev), torch.from_numpy(dv).to(dev))

    def unroll(self, action_fn: ActionFn, first: torch.Tensor, dx: torch.Tensor,
               dv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Simulated x, vx and limited actions [B, H] of the episodes starting at rows
        ``first`` [B] with start offsets ``dx``, ``dv`` [B]; the rows of the H simulated
        frames are ``first + W + h``."""
        ep, w, dt = self.episodes, self.episodes.schema.window, self.episodes.schema.dt
        rows = first[:, None] + torch.arange(w, device=first.device)  # [B, W]
        v_log = ep.vx[rows]
        dv = torch.maximum(dv, -v_log.min(dim=1).values)  # a shifted window never reverses
        back = torch.arange(-(w - 1), 1, device=first.device, dtype=v_log.dtype) * dt
        x = ep.x[rows] + dx[:, None] + dv[:, None] * back  # consistent with v = Δx / dt
        v = v_log + dv[:, None]
        a_prev = ep.ax_prev[rows]
        frames = list(frame_state(ep, rows, x, v, a_prev).unbind(1))  # W x [B, F]
        xc, vc, ac = x[:, -1], v[:, -1], a_prev[:, -1]
        lim = self.limits
        lo, hi, step = lim.low[0], lim.high[0], lim.jerk_max * dt
        xs, vs, acts = [], [], []
        for h in range(ep.horizon):
            states = torch.stack(frames[-w:], dim=1).to(torch.float32)
            a = action_fn(states).to(torch.float64)
            # MotionLimits.apply: the jerk band, then the box, then no reversing
            limited = torch.maximum(torch.clamp(a, ac - step, ac + step).clamp(lo, hi), -vc / dt)
            a = _straight_through(a, limited)
            vn = vc + a * dt
            vc = _straight_through(vn, vn.clamp(min=0.0))  # v + (-v/dt)·dt may round below 0
            xc = xc + vc * dt
            ac = a
            xs.append(xc)
            vs.append(vc)
            acts.append(a)
            if h + 1 < ep.horizon:
                frames.append(frame_state(ep, first + w + h, xc, vc, ac))
        return torch.stack(xs, 1), torch.stack(vs, 1), torch.stack(acts, 1)

    def __call__(self, action_fn: ActionFn) -> tuple[torch.Tensor, dict[str, float]]:
        first, dx, dv = self.draw()
        x, v, _ = self.unroll(action_fn, first, dx, dv)
        ep = self.episodes
        rows = first[:, None] + ep.schema.window + torch.arange(ep.horizon, device=first.device)
        pos = (((x - ep.x[rows]) / POSITION_SCALE) ** 2).mean()
        spd = (((v - ep.vx[rows]) / SPEED_SCALE) ** 2).mean()
        loss = (pos + spd).to(torch.float32)
        return loss, {"unroll_position": float(pos.detach()), "unroll_speed": float(spd.detach())}


def unroll_hooks(recovery: str, dataset: Dataset | None, train: Samples, action_fn: ActionFn,
                 *, horizon: int, weight: float, seed: int, every: int = UNROLL_EVERY
                 ) -> tuple[Callable[[], tuple[torch.Tensor, dict[str, float]]] | None,
                            Callable[[int], None] | None]:
    """For a trainer: ``(extra_loss, start_epoch)`` of ``dlirl.train.loop.fit`` when
    ``recovery`` is "unroll" or "perturb+unroll" (the weighted unrolled loss over the training
    samples' vehicles of ``dataset``), ``(None, None)`` for the other methods
    (dlirl.train.recovery checks them and adds the perturbed histories).

    ``every`` = k: the loss is computed on minibatches 0, k, 2k, ... of each epoch at weight
    k·``weight`` (the others get 0 and no parts); its parts are reported times k, so that
    their epoch mean over all minibatches estimates the mean over the unrolled ones."""
    if "unroll" not in recovery_parts(recovery):
        return None, None
    if not weight >= 0:
        raise ConfigError(f"unroll weight must be >= 0, not {weight!r}")
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ConfigError(f"unroll every must be a positive integer (minibatches), not {every!r}")
    check_unroll(train.schema, dataset)
    assert dataset is not None
    unrolled = UnrolledLoss(dataset, np.unique(train.vehicle_keys()), train.schema,
                            horizon=horizon, seed=seed)
    batch = 0  # minibatches of this epoch so far

    def extra_loss() -> tuple[torch.Tensor, dict[str, float]]:
        nonlocal batch
        batch += 1
        if (batch - 1) % every:
            return torch.zeros(()), {}
        loss, parts = unrolled(action_fn)
        return every * weight * loss, {k: every * v for k, v in parts.items()}

    def start_epoch(epoch: int) -> None:
        nonlocal batch
        batch = 0
        unrolled.start_epoch(epoch)

    return extra_loss, start_epoch


def check_unroll_device(recovery: str, device: torch.device) -> None:
    """The unroll's episodes live on the CPU: ConfigError for ``recovery="unroll"`` on another
    device (one line, naming the fix)."""
    if "unroll" in recovery_parts(recovery) and device.type != "cpu":
        raise ConfigError(f"recovery {recovery!r} trains on the CPU only (its episodes are CPU "
                          f"tensors), not on {device.type}: use device cpu")
