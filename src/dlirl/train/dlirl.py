"""Training the DLIRL archetype on the source culture and recalibrating w on a target culture."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, Unpack

import numpy as np
import torch

from dlirl.errors import ConfigError
from dlirl.features.samples import Samples
from dlirl.features.schema import DIRECTIONS
from dlirl.models import limits
from dlirl.models.cumulants import (
    CUMULANT_NAMES,
    N_CUMULANTS,
    counterfactual_cumulants,
    cumulant_statistics,
    state_cumulants,
)
from dlirl.models.dlirl import (
    AXES,
    COMPUTED_MODES,
    DlirlConfig,
    DlirlModel,
    axes_side_by_side,
    check_computed_schema,
    run_axes,
)
from dlirl.models.idm_cumulants import IDM_TERMS
from dlirl.models.lane_hazard import (
    LC_START_AY,
    LC_START_VY,
    fit_hazard_scale,
    require_vy,
    start_mass,
)
from dlirl.models.rollout import ROLLOUT_TERMS, rollout_scale
from dlirl.torchdevice import resolve_device, single_thread
from dlirl.train.copycat import for_schema
from dlirl.train.loop import fit
from dlirl.train.prior import AUTO_AXES, CV_FOLDS, PRIOR_GRID, RECALIBRATION_PRIOR, check_prior
from dlirl.train.wiring import TrainerOptions, Wiring, len_params, samples_meta

#: The state columns the readable (state-mode) cumulants are computed from.
STATE_CUMULANT_COLUMNS = ("vx", "vy", "ax_prev", "ay_prev") + tuple(f"ttc_{d}" for d in DIRECTIONS)

EVAL_CHUNK = 4096
#: The two-sided 95 % quantile of the standard normal (the Laplace intervals of w).
Z95 = 1.959963984540054


@dataclass
class Batch:
    """Training arrays of a Samples as tensors (float32)."""

    states: torch.Tensor
    next_states: torch.Tensor
    actions: torch.Tensor
    next_actions: torch.Tensor
    has_next: torch.Tensor
    phi: torch.Tensor | None  # raw observed state cumulants [N, 12], state mode only
    current: torch.Tensor  # [N, F] last frame of the state (raw, NaN -> 0)
    nxt: torch.Tensor  # [N, F] last frame of the next state
    group: torch.Tensor | None  # [N] driver group, or None
    # per axis (lon, lat), computed once: two-hot label (lower bin, upper bin, upper weight) of
    # the recorded action, and the nearest bins of the recorded a and a' (for inverse TD)
    labels: tuple[tuple[torch.Tensor, torch.Tensor, torch.Tensor], ...]
    bins: tuple[tuple[torch.Tensor, torch.Tensor], ...]
    lat_weight: torch.Tensor | None = None  # [N] weight of each row in the lateral loss

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def to(self, device: torch.device) -> Batch:
        """The batch on ``device`` (itself on the CPU)."""
        if device.type == "cpu":
            return self
        return Batch(**{f.name: _to(getattr(self, f.name), device) for f in fields(self)})

    def take(self, idx: torch.Tensor) -> Batch:
        return Batch(self.states[idx], self.next_states[idx], self.actions[idx],
                     self.next_actions[idx], self.has_next[idx],
                     None if self.phi is None else self.phi[idx],
                     self.current[idx], self.nxt[idx],
                     None if self.group is None else self.group[idx],
                     tuple((lo[idx], hi[idx], fr[idx]) for lo, hi, fr in self.labels),
                     tuple((a[idx], n[idx]) for a, n in self.bins),
                     None if self.lat_weight is None else self.lat_weight[idx])


def _to(v: Any, device: torch.device) -> Any:
    """A tensor, a (nested) tuple of tensors or None, on ``device``."""
    if isinstance(v, tuple):
        return tuple(_to(x, device) for x in v)
    return None if v is None else v.to(device)


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


def lane_change_starts(s: Samples) -> np.ndarray:
    """[N] bool: the samples whose recorded lateral action starts a lane change (LC_START_VY,
    LC_START_AY); none where the schema has no vy."""
    if "vy" not in s.schema.columns:
        return np.zeros(len(s), dtype=bool)
    vy = np.asarray(s.states[:, -1, s.schema.columns.index("vy")], np.float64)
    return (np.abs(vy) < LC_START_VY) & (np.abs(np.asarray(s.actions[:, 1])) >= LC_START_AY)


def lane_change_scale(model: DlirlModel, s: Samples) -> float:
    """The hazard scale c (dlirl.models.lane_hazard.fit_hazard_scale) under which ``model``'s
    drawn lane-change starts over the lane-keeping samples of ``s`` (|vy| < LC_START_VY) are
    as many, in expectation, as the starts logged there (lane_change_starts). ConfigError where
    the schema has no vy or the samples hold no start."""
    require_vy(s.schema, "lane_changes='hazard'")
    keep = np.abs(s.states[:, -1, s.schema.columns.index("vy")]) < LC_START_VY
    rows = np.flatnonzero(keep)
    grid = model.lat.grid.numpy()
    q = np.empty(rows.size)
    with torch.inference_mode():
        for i in range(0, rows.size, EVAL_CHUNK):
            x = torch.from_numpy(np.ascontiguousarray(s.states[rows[i:i + EVAL_CHUNK]],
                                                      dtype=np.float32))
            q[i:i + EVAL_CHUNK] = start_mass(model.policy_probs(x)[1].numpy(), grid)
    return fit_hazard_scale(q, int(lane_change_starts(s)[rows].sum()))


#: closed-loop fit of the hazard scale: the bisection's steps in log c, and its bracket around
#: the open-loop scale (started lane changes that the ego does not complete need a lower c)
CLOSED_LOOP_SCALE_STEPS = 8
CLOSED_LOOP_SCALE_BRACKET = (1 / 64, 4.0)
#: rollouts of every training vehicle per c: with one, the fitted c of germany swung by a
#: factor of 2 with the simulator seed (0.029 / 0.059 for seeds 0 / 1 of one archetype)
CLOSED_LOOP_SCALE_ROLLOUTS = 4


def closed_loop_lane_change_scale(model: DlirlModel, dataset: Any, vehicles: Any, start: float,
                                  *, seed: int = 0) -> tuple[float, dict[str, Any]]:
    """The hazard scale c under which ``model`` driving ``vehicles`` of ``dataset`` in closed
    loop (dlirl.sim.simulate, deterministic act, CLOSED_LOOP_SCALE_ROLLOUTS rollouts, every
    other vehicle replaying its log, the same ``seed`` for every c: common random numbers)
    makes the lane changes per km of their log: a bisection in log c over CLOSED_LOOP_SCALE_BRACKET × ``start`` (lane changes fall
    with c). Returns c and the search (log and driven lane changes per km per c)."""
    from dlirl.sim import simulate
    from dlirl.sim.drives import drives_table, reference_drives
    from dlirl.sim.probes import log_statistics

    egos = sorted({str(k) for k in vehicles})
    log_drives, _ = reference_drives(dataset, egos, model.schema)
    target = log_statistics(log_drives)["lane_changes_per_km"]
    if not target:
        raise ConfigError("the vehicles to fit the lane-change hazard on make no lane change")
    original = model.config

    def rate(c: float) -> float:
        model.config = replace(original, lane_change_scale=c)
        try:
            res = simulate(model.policy(), dataset, egos=egos, agents="log", seed=seed,
                           rollouts=CLOSED_LOOP_SCALE_ROLLOUTS, progress=False)
        finally:
            model.config = original
        return float(log_statistics(drives_table(res))["lane_changes_per_km"] or 0.0)

    lo, hi = np.log(start * CLOSED_LOOP_SCALE_BRACKET[0]), np.log(start * CLOSED_LOOP_SCALE_BRACKET[1])
    tried: list[tuple[float, float]] = []
    for _ in range(CLOSED_LOOP_SCALE_STEPS):
        mid = 0.5 * (lo + hi)
        r = rate(float(np.exp(mid)))
        tried.append((float(np.exp(mid)), r))
        if r > target:
            lo = mid
        else:
            hi = mid
    c = min(tried, key=lambda t: abs(t[1] - target))[0]  # the closest of the driven ones
    return c, {"log_lane_changes_per_km": target, "egos": len(egos),
               "tried": [{"scale": a, "lane_changes_per_km": b} for a, b in tried]}


def make_batch(model: DlirlModel, s: Samples, group_ids: np.ndarray | None = None, *,
               lane_change_weight: float = 1.0) -> Batch:
    """Tensors of ``s`` for ``model``; state-mode cumulants standardised with the model's stats.
    ``lane_change_weight``: the weight of the lane-change starts in the lateral loss (the other
    rows weigh 1): they are about 0.15 % of the samples, too rare for the lateral network to
    learn when a lane change begins (docs/models.md, "Lane-change starts")."""
    model.schema.check_compatible(s.schema)
    phi = None
    if model.config.cumulants == "state":
        phi = _t(state_cumulants(s.states, s.next_states, s.schema))
    group = None if group_ids is None else torch.from_numpy(np.asarray(group_ids, dtype=np.int64))
    actions, next_actions = _t(s.actions), _t(s.next_actions)
    nets = (model.lon, model.lat)
    labels = tuple(net.two_hot_parts(actions[:, k]) for k, net in enumerate(nets))
    bins = tuple((net.bin_index(actions[:, k]), net.bin_index(next_actions[:, k]))
                 for k, net in enumerate(nets))
    return Batch(_t(s.states), _t(s.next_states), actions, next_actions,
                 torch.from_numpy(np.asarray(s.has_next, dtype=bool)), phi,
                 _t(np.nan_to_num(s.states[:, -1])), _t(np.nan_to_num(s.next_states[:, -1])),
                 group, labels, bins,
                 None if lane_change_weight == 1.0
                 else _t(np.where(lane_change_starts(s), lane_change_weight, 1.0)))


def dlirl_loss(model: DlirlModel, b: Batch, *, itd: bool = True
               ) -> tuple[torch.Tensor, dict[str, float]]:
    """Cross-entropy (two-hot label) + expected-action MSE + inverse TD, summed over both axes.

    ITD: ‖Ψ(s,a) − (Φ(s,a) + γ·stopgrad Ψ(s',a'))‖² at the recorded (binned) a and a', masked
    where there is no next step. Φ is the learned head (learned mode, gradient reaches it) or the
    observed cumulants (state mode).

    The two axes' forward passes run through dlirl.models.dlirl.run_axes (side by side inside
    ``axes_side_by_side``, as training on the CPU runs); ``dlirl_backward`` runs their
    backward passes side by side too.
    """
    x = model.transform(b.states)
    xn = model.transform(b.next_states) if itd else None
    (lon_loss, parts), (lat_loss, lat_parts) = run_axes(
        lambda col: _axis_loss(model, b, x, xn, col))
    total = lon_loss + lat_loss
    parts = {**parts, **lat_parts, "loss": float(total.detach())}
    return total, parts


def dlirl_backward(model: DlirlModel, b: Batch) -> dict[str, float]:
    """The gradients of ``dlirl_loss`` (accumulated into ``.grad``); returns its parts.

    The two axis networks share no parameter, so each axis' loss is backpropagated on its own
    inside its run_axes call: inside dlirl.models.dlirl.axes_side_by_side, forward and
    backward pass of the lateral network run in the axis thread beside the longitudinal ones.
    The numbers are those of ``dlirl_loss(model, b)[0].backward()`` on the caller's threads.
    """
    x = model.transform(b.states)
    xn = model.transform(b.next_states)

    def axis(col: int) -> tuple[torch.Tensor, dict[str, float]]:
        loss, parts = _axis_loss(model, b, x, xn, col)
        loss.backward()
        return loss.detach(), parts

    (lon_loss, parts), (lat_loss, lat_parts) = run_axes(axis)
    return {**parts, **lat_parts, "loss": float(lon_loss + lat_loss)}


def _next_psi(model: DlirlModel, b: Batch, xn: torch.Tensor, col: int) -> torch.Tensor:
    """The inverse-TD target's Ψ(s', a') [B, 12] of axis ``col`` at the recorded a' (no grad)."""
    net = model.axes()[col]
    with torch.no_grad():
        return net.psi_head(net.hidden(net.encoder(xn), b.bins[col][1]))


def _axis_loss(model: DlirlModel, b: Batch, x: torch.Tensor, xn: torch.Tensor | None, col: int
               ) -> tuple[torch.Tensor, dict[str, float]]:
    """One axis' part of dlirl_loss (``col`` 0: lon, 1: lat) from transformed states ``x`` and
    next states ``xn`` (None: no inverse-TD term)."""
    cfg = model.config
    axis, net = AXES[col], model.axes()[col]
    group: int | torch.Tensor | None = b.group if b.group is not None else 0
    rows = torch.arange(len(b))
    a = b.actions[:, col]
    hidden = net.hidden(net.encoder(x))  # [B, A, M]
    logp = torch.log_softmax(net.q_grid(hidden, group), dim=-1)
    lo, hi, frac = b.labels[col]
    # gather, not logp[rows, lo]: its backward is a scatter, not a sorting index_put
    ce_rows = -((1 - frac) * logp.gather(1, lo[:, None])[:, 0]
                + frac * logp.gather(1, hi[:, None])[:, 0])
    mse_rows = (logp.exp() @ net.grid - a) ** 2
    wt = b.lat_weight if col == 1 else None
    if wt is None:
        ce, mse = ce_rows.mean(), mse_rows.mean()
    else:  # a weighted mean: as if the weighted rows were repeated, on this axis only
        ce, mse = (wt * ce_rows).sum() / wt.sum(), (wt * mse_rows).sum() / wt.sum()
    loss = cfg.ce_weight * ce + cfg.mse_weight * mse
    parts = {f"{axis}_ce": float(ce.detach()), f"{axis}_mse": float(mse.detach())}
    if xn is not None:
        psi_next = _next_psi(model, b, xn, col)
        mask = b.has_next.to(torch.float32)
        idx = b.bins[col][0]
        h_sa = hidden[rows, idx]  # [B, M] at the recorded action
        if net.phi_head is not None:  # learned Φ: the gradient reaches the Φ head
            err = ((net.psi_head(h_sa) - (net.phi_head(h_sa) + cfg.gamma * psi_next))
                   ** 2).sum(-1)
        else:
            assert b.phi is not None
            if cfg.itd_actions == "grid":
                raw = counterfactual_cumulants(b.phi, b.current, b.nxt, b.actions, net.grid,
                                               axis, model.schema)
                phi = (raw - model.phi_mean) / model.phi_std  # [B, A, 12]
                err = ((net.psi_head(hidden) - (phi + cfg.gamma * psi_next[:, None, :])) ** 2
                       ).sum(-1).mean(-1)
            else:
                phi = (b.phi - model.phi_mean) / model.phi_std
                err = ((net.psi_head(h_sa) - (phi + cfg.gamma * psi_next)) ** 2).sum(-1)
        itd_loss = (err * mask).sum() / mask.sum().clamp(min=1.0)
        loss = loss + cfg.itd_weight * itd_loss
        parts[f"{axis}_itd"] = float(itd_loss.detach())
    return loss, parts


def evaluate(model: DlirlModel, b: Batch, *, itd: bool = True) -> float:
    """Mean loss over ``b`` in chunks (no grad); the validation criterion."""
    if len(b) == 0:
        return 0.0
    with torch.no_grad():
        tot = 0.0
        for i in range(0, len(b), EVAL_CHUNK):
            idx = torch.arange(i, min(i + EVAL_CHUNK, len(b)))
            loss, _ = dlirl_loss(model, b.take(idx), itd=itd)
            tot += float(loss) * len(idx)
    return tot / len(b)


def train_archetype(
    train: Samples,
    val: Samples,
    *,
    cumulants: str = "learned",
    epochs: int = 30,
    batch_size: int = 128,
    lr: float = 1e-3,
    seed: int = 0,
    checkpoint_dir: str | Path | None = None,
    resume: bool = False,
    n_groups: int = 1,
    group_ids: np.ndarray | None = None,
    patience: int = 5,
    config: DlirlConfig | None = None,
    culture: str | None = None,
    progress: bool = True,
    lane_change_weight: float = 1.0,
    lane_changes: str = "expected",
    **options: Unpack[TrainerOptions],
) -> DlirlModel:
    """Learn the archetype Ψ (and Φ or w) on the source culture; returns the best-validation model.

    ``lane_change_weight``: the weight of the lane-change starts in the lateral loss of the
    training batches (make_batch; validation is unweighted). ``lane_changes``: "expected" (the
    policy's ay is the expected one) or "hazard": lane-change starts are drawn decisions, the
    model's config gets the ``lane_change_scale`` fitted on the training samples
    (lane_change_scale), then, where ``dataset`` (an option) is given, refitted so that the
    training vehicles driven in it make their logged lane changes per km
    (closed_loop_lane_change_scale; both in ``meta["lane_change_scale"]``; docs/models.md,
    "Lane-change starts").

    learned mode: w fixed to ones, Ψ, Φ and the encoders learned. state mode: Φ = the 12 readable
    cumulants, Ψ and w learned. With ``n_groups`` > 1, ``group_ids`` [N] (0..K-1) picks the w of
    each training sample (one w per driver group over a shared Ψ); validation then uses GPI.

    ``options`` (dlirl.train.wiring.TrainerOptions), shared with ``train_localized``: against
    copying the previous action (dlirl.train.copycat), ``drop_prev_action`` trains on the
    samples' schema without ax_prev/ay_prev (the model's schema then lacks them);
    ``ax_prev_dropout`` blanks them in that share of the training samples, drawn anew each
    epoch (validation sees them all). ``device``: cpu, cuda or auto (dlirl.torchdevice), the
    model is returned on the CPU.
    ``validate(policy)`` (e.g. a dlirl.train.selection.ClosedLoopValidator on the source's
    validation vehicles): the epoch and early stopping are chosen by it, lower is better,
    instead of the validation loss (docs/models.md, "Model selection").
    ``recovery`` (dlirl.train.recovery, docs/models.md "Recovery training"): "perturb" or
    "dagger" add recovery samples to the minibatches (without a next step, so outside the
    inverse-TD term); "dagger" drives the training vehicles in ``dataset``, the training
    culture's Dataset; ``recovery_options`` their settings (RecoveryOptions' defaults).
    ``recovery="unroll"``: each batch adds ``unroll_weight`` times the multi-step loss of
    dlirl.train.unroll (``unroll_horizon`` decision steps through the ego dynamics, the
    neighbours of ``dataset``, the training culture's Dataset, replaying their logs).
    """
    cfg = replace(config or DlirlConfig(), cumulants=cumulants, n_groups=n_groups)
    if lane_changes not in ("expected", "hazard"):
        raise ConfigError(f"lane_changes must be 'expected' or 'hazard', not {lane_changes!r}")
    limits.number(lane_change_weight, "lane_change_weight", 1e-6, limits.MAX_LOSS_WEIGHT)

    def check(train: Samples) -> None:  # the samples the model sees, before anything is built
        if lane_changes == "hazard":
            require_vy(train.schema, "lane_changes='hazard'")
        missing = [c for c in STATE_CUMULANT_COLUMNS if c not in train.schema.columns]
        if cfg.cumulants == "state" and missing:
            raise ConfigError(f"state cumulants need the state columns {missing}, which this "
                              "schema lacks; use the learned cumulants")
        check_computed_schema(cfg.cumulants, train.schema)
        if cfg.cumulants in COMPUTED_MODES and n_groups > 1:
            raise ConfigError(f"{cfg.cumulants} cumulants take one w (n_groups = 1)")
        if n_groups > 1:
            if group_ids is None or len(group_ids) != len(train):
                raise ConfigError(f"n_groups={n_groups} needs group_ids, one per training sample")
            if np.min(group_ids) < 0 or np.max(group_ids) >= n_groups:
                raise ConfigError(f"group_ids must lie in 0..{n_groups - 1}")

    wiring = Wiring(train, val, seed=seed, check=check, **options)
    train, val, rec, dropout = wiring.train, wiring.val, wiring.recovery, wiring.dropout
    if n_groups <= 1:
        group_ids = None
    mean, std = wiring.statistics()
    pm = ps = None
    if cfg.cumulants == "state":
        pm, ps = cumulant_statistics(state_cumulants(train.states, train.next_states, train.schema))
    if cfg.cumulants in COMPUTED_MODES:
        return _train_computed(wiring, cfg, mean, std, culture=culture,
                               lane_changes=lane_changes)
    model = DlirlModel(train.schema, cfg, input_mean=mean, input_std=std, phi_mean=pm, phi_std=ps)
    tb = make_batch(model, train, group_ids, lane_change_weight=lane_change_weight)
    vb = make_batch(model, val)
    vb.group = None
    model.to(wiring.device)
    tb, vb = tb.to(wiring.device), vb.to(wiring.device)

    def rebuild(extra: Samples) -> None:
        nonlocal tb
        groups = None if group_ids is None else np.r_[group_ids, group_ids[rec.source]]
        tb = make_batch(model, Samples.concat([train, extra]), groups,
                        lane_change_weight=lane_change_weight)

    def batch(idx: torch.Tensor) -> Batch:
        b = tb.take(wiring.rows(idx))
        if dropout.p:  # the same rows blanked in s and s' (Ψ(s', a') of the ITD target)
            rows = dropout.rows(len(b))
            b = replace(b, states=dropout.apply(b.states, rows),
                        next_states=dropout.apply(b.next_states, rows))
        return b

    # learned mode: w stays all-ones on the source (the paper); state mode learns it, and so
    # does every mode with several driver groups (PsiPhi's w per demonstrator: equal w's could
    # not tell the groups apart)
    learn_w = cfg.cumulants == "state" or n_groups > 1
    params = [p for n, p in model.named_parameters() if learn_w or not n.endswith(".w")]
    for n, p in model.named_parameters():
        p.requires_grad_(learn_w or not n.endswith(".w"))
    vb_eval = vb if len(vb) else tb
    with axes_side_by_side(wiring.device.type == "cpu"):
        history = wiring.fit(model, params, lambda idx: dlirl_loss(model, batch(idx)),
                             lambda: evaluate(model, vb_eval),
                             action=model.expected_ax, rebuild=rebuild,
                             identity={"kind": "dlirl-archetype", "config": cfg.to_json()},
                             epochs=epochs, batch_size=batch_size, lr=lr,
                             patience=patience, checkpoint_dir=checkpoint_dir, resume=resume,
                             progress=progress, desc="archetype",
                             batch_grad=lambda idx: dlirl_backward(model, batch(idx)))
    for p in model.parameters():
        p.requires_grad_(True)
    model.to("cpu")
    model.meta = wiring.meta(history, params, role="archetype", culture=culture, fraction=1.0)
    if lane_changes == "hazard":
        _set_lane_change_scale(model.eval(), wiring)
    return model.eval()


def _set_lane_change_scale(model: DlirlModel, wiring: Wiring) -> None:
    """Fit the hazard decision's scale c of an archetype (in place): the scale is a decision of
    the policy, not a weight; in closed loop on the training vehicles where the trainer has
    the source's dataset."""
    train = wiring.train
    scale = lane_change_scale(model, train)
    fit: dict[str, Any] = {"open_loop": scale}
    if wiring.dataset is not None:
        scale, fit["closed_loop"] = closed_loop_lane_change_scale(
            model, wiring.dataset, train.vehicle_keys(), scale, seed=wiring.seed)
    model.config = replace(model.config, lane_change_scale=scale)
    model.meta["lane_change_scale"] = fit


def _train_computed(wiring: Wiring, cfg: DlirlConfig, mean: np.ndarray, std: np.ndarray, *,
                    culture: str | None, lane_changes: str) -> DlirlModel:
    """The archetype of a computed mode, rollout or idm (docs/models.md, "Cumulant modes"):
    Ψ is computed, so only w is fitted, per axis, by Newton's method to the optimum of the
    recalibration's loss (cross-entropy + expected-action MSE, no prior) on the source's
    training samples, from w = 0 (the uniform policy). Recovery samples, the unrolled loss and selection by driving
    do not apply (nothing is trained by epochs); the hazard lane-change scale does."""
    train = wiring.train
    model = DlirlModel(train.schema, cfg, input_mean=mean, input_std=std)
    b = make_batch(model, train)
    raw = _psi_grids(model, b.states)  # phi_std is 1 here: Ψ unscaled
    model.phi_std.copy_(torch.from_numpy(rollout_scale(*raw)))
    psi = [p / model.phi_std for p in raw]  # the model's own scaling (_computed_psi), not rerun
    history: list[dict[str, float]] = []  # per axis (0 lon, 1 lat)
    with torch.no_grad():
        for k, net in enumerate(model.axes()):
            a = b.actions[:, k].double()
            w0 = torch.zeros(N_CUMULANTS, dtype=torch.float64)
            problem = _WProblems(psi[k].double(), net.two_hot(b.actions[:, k]), a, net.grid,
                                 torch.zeros(1), w0, cfg.ce_weight, cfg.mse_weight)
            w, steps = _newton(problem, w0)
            net.w[0] = w[0].to(net.w.dtype)
            history.append({"axis": float(k), "newton_steps": float(steps),
                            "loss": float(problem.value(w)[0])})
    params = [model.lon.w, model.lat.w]
    model.meta = wiring.meta(history, params, role="archetype", culture=culture, fraction=1.0)
    model.eval()
    if lane_changes == "hazard":
        _set_lane_change_scale(model, wiring)
    return model


def single_w(model: DlirlModel, group: int | None = None) -> DlirlModel:
    """A copy of ``model`` with one culture vector per axis: group ``group``'s w, or (None) the
    mean of its groups' w (the start of recalibrate on a grouped archetype)."""
    new = DlirlModel(model.schema, replace(model.config, n_groups=1))
    sd = model.state_dict()
    for ax in ("lon", "lat"):
        w = sd[f"{ax}.w"]
        sd[f"{ax}.w"] = w.mean(dim=0, keepdim=True) if group is None else w[group:group + 1]
    new.load_state_dict(sd)
    new.meta = copy.deepcopy(model.meta)
    return new.train(model.training)


#: The final Adam fit of recalibrate(mode="w"): its learning rate and its step limit. On the
#: demo's targets the longitudinal fit nearly always ends at the limit: lr x steps is the
#: early stopping that keeps w near the archetype (the optimum drives worse, BENCHMARKS.md).
#: The paper's 0.01 x 2,000 and 0.02 x 1,000 drive alike in closed loop (no target and
#: fraction worse beyond the seed spread; 0.04 x 500 is worse on china), at half the steps.
RECALIBRATION_LR = 0.02
RECALIBRATION_STEPS = 1000


def recalibrate(
    archetype: DlirlModel,
    target_train: Samples,
    *,
    seed: int = 0,
    lr: float = RECALIBRATION_LR,
    max_steps: int = RECALIBRATION_STEPS,
    tol: float = 1e-5,
    prior: float | str = "auto",
    mode: str = "w",
    epochs: int = 10,
    finetune_lr: float = 1e-3,
    culture: str | None = None,
    fraction: float | None = None,
    progress: bool = False,
    device: str = "cpu",
) -> DlirlModel:
    """Fit the culture vector w of ``archetype`` on target samples; returns a NEW model.

    mode "w": every other parameter frozen (24 numbers for both axes); Ψ(s, a_grid) of the target
    computed once, then w fitted full-batch with Adam at ``lr`` until the relative loss change
    stays below ``tol`` for 20 steps, or for ``max_steps`` (RECALIBRATION_LR,
    RECALIBRATION_STEPS), on cross-entropy + expected-action MSE, plus a
    Gaussian prior around the archetype's w, ``prior / n_vehicles · ‖w − w_archetype‖²``. The
    prior counts the target's evidence by vehicle, not by sample (a vehicle's samples are
    strongly correlated): with a handful of vehicles, which may hold no lane change at all, it
    keeps w from fitting their quirks; with many it fades. ``prior="auto"`` picks the strength
    per axis by cross-validation over the target's vehicles (see _fit_w), a number fixes it,
    ``prior=0`` is the paper's plain fit. The archetype is not modified. The losses are
    evaluated in closed form on Ψ (_WProblems), the two axes side by side where threads allow; the
    Laplace posterior of w (sd and 95 % interval per axis and term, from the Hessian at the
    fitted w) is saved in ``meta["w_posterior"]`` (docs/models.md).

    mode "w+head": w and both Ψ output heads, "full": everything (ablations; minibatch epochs
    at ``finetune_lr`` with early stopping on a held-out tenth of the target samples).
    ``device`` (cpu, cuda, auto) runs these two on a GPU; mode "w", a 24-number problem on
    precomputed Ψ grids, stays on the CPU.
    """
    dev = resolve_device(device)
    if mode not in ("w", "w+head", "full"):
        raise ConfigError(f"mode must be 'w', 'w+head' or 'full', not {mode!r}")
    if mode != "w" and archetype.computed:
        raise ConfigError(f"mode {mode!r}: a {archetype.config.cumulants}-cumulant model has "
                          "no Ψ network to fine-tune; recalibrate its w (mode 'w')")
    prior = check_prior(prior)
    target_train = for_schema(target_train, archetype.schema)
    archetype.schema.check_compatible(target_train.schema, what="target samples")
    if len(target_train) == 0:
        raise ConfigError("no target samples to recalibrate on")
    model = copy.deepcopy(archetype)
    torch.manual_seed(seed)
    cfg = model.config
    if cfg.n_groups > 1:  # one target culture: a single w, started from the groups' mean
        model = single_w(model)
        cfg = model.config
    for p in model.parameters():
        p.requires_grad_(False)
    tb = make_batch(model, target_train)
    history: list[dict[str, Any]]
    posterior: list[dict[str, Any]] | None = None
    if mode == "w":
        params = [model.lon.w, model.lat.w]
        for p in params:
            p.requires_grad_(True)
        # a tiny problem: thread barriers cost more than they give, so each axis' fit runs
        # on one thread, the two side by side where the process has threads to spare (an
        # experiment worker, on one, fits them one after the other)
        with axes_side_by_side(), single_thread():
            history, posterior = _fit_w(model, tb, target_train.vehicle_keys(), prior,
                                        seed=seed, lr=lr, max_steps=max_steps, tol=tol)
    else:
        if mode == "w+head":
            params = [model.lon.w, model.lat.w, *model.lon.psi_head.parameters(),
                      *model.lat.psi_head.parameters()]
        else:
            params = list(model.parameters())
        for p in params:
            p.requires_grad_(True)
        rng = np.random.default_rng(seed)
        val_idx = rng.random(len(tb)) < 0.1 if len(tb) >= 20 else np.zeros(len(tb), bool)
        model.to(dev)
        tb = tb.to(dev)
        fit_b = tb.take(torch.from_numpy(np.flatnonzero(~val_idx)))
        val_b = tb.take(torch.from_numpy(np.flatnonzero(val_idx))) if val_idx.any() else fit_b
        history = fit(model, params, len(fit_b), lambda idx: dlirl_loss(model, fit_b.take(idx)),
                      lambda: evaluate(model, val_b), epochs=epochs, batch_size=128,
                      lr=finetune_lr, seed=seed, patience=3, checkpoint_dir=None,
                      resume=False, progress=progress, identity={}, desc=f"recalibrate {mode}")
        model.to("cpu")
    n_trainable = len_params(params)
    for p in model.parameters():
        p.requires_grad_(True)
    base = {k: v for k, v in archetype.meta.items() if k not in ("history",)}
    model.meta = samples_meta(target_train, None, role="recalibrated", mode=mode,
                              culture=culture, fraction=fraction, seed=seed, history=history,
                              prior=({"setting": prior, **{h["axis"]: h["prior"] for h in history}}
                                     if mode == "w" else None),
                              w_posterior=posterior, trainable_parameters=n_trainable,
                              archetype={"samples_sha256": base.get("samples_sha256"),
                                         "culture": base.get("culture"),
                                         "cumulants": cfg.cumulants})
    return model.eval()


def _psi_grids(model: DlirlModel, states: torch.Tensor) -> list[torch.Tensor]:
    """Ψ over both grids of every sample, in chunks (no grad): [[N, A_lon, 12], [N, A_lat, 12]],
    the two axes side by side where threads allow (run_axes; DlirlModel.psi_grids' numbers)
    on the states transformed once."""
    with torch.no_grad():
        if model.computed:  # computed from the raw states, chunk by chunk
            parts = [model.psi_grids(states[i:i + EVAL_CHUNK])
                     for i in range(0, len(states), EVAL_CHUNK)]
            return [torch.cat([p[col] for p in parts]) for col in range(2)]
        xs = [model.transform(states[i:i + EVAL_CHUNK]) for i in range(0, len(states), EVAL_CHUNK)]

        def axis(col: int) -> torch.Tensor:
            net = model.axes()[col]
            return torch.cat([net.psi_grid(x) for x in xs])

        return list(run_axes(axis))


#: _WProblems._softmax's parts at some w: π̃ [P, N, A], 1 / Σ π̃, log-partition, expected action.
_Softmax = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


class _WProblems:
    """P recalibration losses of one axis, each in its own w [12]: the mean over its rows of
    cross-entropy against the two-hot ``labels`` [N, A] + expected-action MSE against
    ``actions`` [N], plus ``prior[p] · ‖w[p] − w0‖²``. ``rows`` [P, N] (bool) gives each
    problem its rows (the cross-validation's folds); None: one problem on every row. Value,
    gradient and Hessian are closed-form on the precomputed Ψ [N, A, 12]: no autograd graph,
    two passes over Ψ per value and gradient."""

    def __init__(self, psi: torch.Tensor, labels: torch.Tensor, actions: torch.Tensor,
                 grid: torch.Tensor, prior: torch.Tensor, w0: torch.Tensor,
                 ce_weight: float, mse_weight: float, rows: torch.Tensor | None = None) -> None:
        n, a, k = psi.shape
        self.shape = (n, a)
        # [12, N·A]: both products with Ψ stream it along its rows (2x faster than [N·A, 12])
        self.flat_t = psi.reshape(n * a, k).t().contiguous()
        self.grid, self.y = grid.to(psi.dtype), actions.to(psi.dtype)
        self.prior, self.w0 = prior.to(psi.dtype), w0.to(psi.dtype)
        self.ce, self.mse = ce_weight, mse_weight
        # each row's share of its problem's mean [P, N] (one shared row of 1/N without rows)
        if rows is None:
            self.share = torch.full((1, n), 1.0 / max(n, 1), dtype=psi.dtype)
        else:
            m = rows.to(psi.dtype)
            self.share = m / m.sum(1, keepdim=True).clamp(min=1.0)
        # the labels sum to 1 per row: cross-entropy = logsumexp(Ψ·w) − (label·Ψ)·w, and
        # the mean of (label·Ψ)·w over a problem's rows is its label_psi_mean · w
        label_psi = torch.einsum("na,nak->nk", labels.to(psi.dtype), psi)  # [N, 12]
        self.label_psi_mean = self.share @ label_psi  # [P or 1, 12]
        # [2, A]: the gradient in the logits is π̃ (u + v·a) per row (value_grad)
        self.basis = torch.stack([torch.ones_like(self.grid), self.grid])
        self._tables: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self._weights()

    def _weights(self) -> None:
        """Each row's weights in the loss and its gradient, [P or 1, N] (from share)."""
        self.ce_share, self.mse_share = self.ce * self.share, self.mse * self.share
        self.ce_label_psi = self.ce * self.label_psi_mean  # [P or 1, 12]

    def take(self, idx: torch.Tensor) -> _WProblems:
        """The problems ``idx`` only (sharing Ψ)."""
        sub = copy.copy(self)
        sub.prior = self.prior[idx]
        if len(self.share) > 1:
            sub.share, sub.label_psi_mean = self.share[idx], self.label_psi_mean[idx]
            sub._weights()
        return sub

    def _softmax(self, w: torch.Tensor) -> _Softmax:
        """At w [P, 12]: the unnormalised π̃ = exp(z − max z) [P, N, A] (in the logits'
        buffer), 1 / Σ_a π̃ [P, N], the log-partition [P, N] and the expected action [P, N]."""
        z = torch.mm(w, self.flat_t).view(len(w), *self.shape)
        top = z.amax(-1, keepdim=True)
        pi = z.sub_(top).exp_()  # in place: one [P, N, A] buffer for logits and π̃
        total = pi.sum(-1)
        inv = total.reciprocal()
        return pi, inv, total.log_().add_(top[..., 0]), (pi @ self.grid).mul_(inv)

    def _policy(self, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """π [P, N, A], the log-partition [P, N] and the expected action [P, N] at w [P, 12]."""
        pi, inv, log_z, m = self._softmax(w)
        return pi.mul_(inv[..., None]), log_z, m

    def _value(self, w: torch.Tensor, log_z: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        d = w - self.w0
        return ((self.ce_share * log_z + self.mse_share * e * e).sum(1)
                - (w * self.ce_label_psi).sum(1) + self.prior * (d * d).sum(1))

    def value(self, w: torch.Tensor) -> torch.Tensor:
        """The P losses [P] at w [P, 12]."""
        return self.value_and_softmax(w)[0]

    def value_and_softmax(self, w: torch.Tensor) -> tuple[torch.Tensor, _Softmax]:
        """The P losses [P] at w [P, 12] and the softmax they came from (_softmax's parts)."""
        parts = self._softmax(w)
        return self._value(w, parts[2], parts[3] - self.y), parts

    def expected_action(self, w: torch.Tensor) -> torch.Tensor:
        """E_π[a] [P, N] of every row under w [P, 12]."""
        return self._softmax(w)[3]

    def value_grad(self, w: torch.Tensor, parts: _Softmax | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
        """The P losses [P] and their gradients [P, 12] at w [P, 12] (``parts``: its softmax,
        already computed at w).

        With m = E_π[a] and e = m − y per row: ∂/∂z_a of logsumexp is π_a, of m is
        π_a (a − m), so the loss's gradient in the logits is π_a (ce + 2·mse·e·(a − m)),
        times the row's share r: π̃_a (u + v·a) with the normalisation folded into the
        per-row u = (r·ce − v'·m) / Σπ̃ and v = v' / Σπ̃, v' = 2·mse·e·r."""
        return self._value_grad(w, *(self._softmax(w) if parts is None else parts))

    def _value_grad(self, w: torch.Tensor, pi: torch.Tensor, inv: torch.Tensor,
                    log_z: torch.Tensor, m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """value_grad from _softmax's parts at w (``pi`` unchanged)."""
        a = self.shape[1]
        e = m - self.y
        value = self._value(w, log_z, e)
        v = 2 * self.mse_share * e * inv
        u = self.ce_share * inv - v * m
        # [P·N, 2] @ [2, A], the coefficients stacked first (a stack along the last dim
        # costs more than the product)
        g_z = torch.mm(torch.stack([u, v]).view(2, -1).t(), self.basis).mul_(pi.view(-1, a))
        grad = (g_z.view(len(w), -1) @ self.flat_t.t() - self.ce_label_psi
                + 2 * self.prior[:, None] * (w - self.w0))
        return value, grad

    def curvature_tables(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Tables that make hessian() of many problems cheaper, from then on (make them
        before take() copies that should share them): the upper triangle's indices [2, 78],
        the upper triangles of every ΨΨᵀ as [78, N·A] (in Ψ's dtype: float32 tables made
        Newton crawl to its step limit on the paper encoder's ill-conditioned problems; this
        layout, not [N·A, 78], makes the product 2.5x faster) and [Ψ, a·Ψ] as [N, A, 24]."""
        if self._tables is None:
            k = self.flat_t.shape[0]
            upper = torch.triu_indices(k, k)
            # Ψ_i Ψ_j for j >= i, i by i (triu_indices' order), written in place
            outer = torch.empty(len(upper[0]), self.flat_t.shape[1], dtype=self.flat_t.dtype)
            start = 0
            for i in range(k):
                torch.mul(self.flat_t[i:i + 1], self.flat_t[i:], out=outer[start:start + k - i])
                start += k - i
            # [Ψ, a·Ψ] [N, A, 24]: E_π[Ψ] and E_π[aΨ] per row in one batched product
            n, a = self.shape
            rows = self.flat_t.t().view(n, a, k)
            psi_aug = torch.empty(n, a, 2 * k, dtype=self.flat_t.dtype)
            psi_aug[..., :k] = rows
            torch.mul(rows, self.grid[:, None], out=psi_aug[..., k:])
            self._tables = (upper, outer, psi_aug)
        return self._tables

    def hessian(self, w: torch.Tensor) -> torch.Tensor:
        """The Hessians [P, 12, 12] at w [P, 12].

        With ψ̄ = E_π[Ψ] and ∇m = Σ_a π (a − m) Ψ per row: the cross-entropy's Hessian is
        E_π[ΨΨᵀ] − ψ̄ψ̄ᵀ; the squared error's, 2(∇m∇mᵀ + e(Σ_a π (a − m) ΨΨᵀ − ∇mψ̄ᵀ − ψ̄∇mᵀ));
        each row weighted by its share r. The second moments Σ c ΨΨᵀ: one product per problem
        in float64, or, once curvature_tables() exist, one product [78, N·A] @ [N·A, P] of
        the upper triangles of every ΨΨᵀ with every problem's weights."""
        pi, _, m = self._policy(w)
        return self._hessian(w, pi, m)

    def value_grad_hessian(self, w: torch.Tensor, parts: _Softmax | None = None
                           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """value_grad and hessian at w [P, 12] from one softmax (the same numbers); ``parts``:
        that softmax, already computed at w (value_and_softmax; used up here)."""
        pi, inv, log_z, m = self._softmax(w) if parts is None else parts
        value, grad = self._value_grad(w, pi, inv, log_z, m)
        return value, grad, self._hessian(w, pi.mul_(inv[..., None]), m)

    def _hessian(self, w: torch.Tensor, pi: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        """hessian from π [P, N, A] and the expected action [P, N] at w."""
        a = self.shape[1]
        k, p = self.flat_t.shape[0], len(w)
        e = m - self.y
        r = self.share.expand(p, -1)
        # the second moments' weights r π (ce + 2 mse e (a − m)) [P, N·A]: per-row
        # coefficients @ [1; a], times π
        v = 2 * self.mse * r * e
        c = torch.mm(torch.stack([self.ce * r - v * m, v]).view(2, -1).t(), self.basis)
        c = c.mul_(pi.view(-1, a)).view(p, -1)
        # E_π[Ψ] and E_π[aΨ] per row, ψ̄ and φ [P, N, 12], by one batched product per row
        if self._tables is None:  # one [12, N·A] @ [N·A, 12] product per problem, float64
            second = torch.stack([(self.flat_t * cp) @ self.flat_t.t() for cp in c])
            both = torch.bmm(torch.cat([pi, pi * self.grid]).transpose(0, 1),
                             self.flat_t.t().reshape(-1, a, k))  # [N, 2P, 12]
            psi_bar, phi = both[:, :p].transpose(0, 1), both[:, p:].transpose(0, 1)
        else:  # many problems: one product with the tables
            upper_idx, outer, psi_aug = self._tables
            second = torch.zeros(p, k, k, dtype=w.dtype)
            second[:, upper_idx[0], upper_idx[1]] = (outer @ c.t()).t()
            second = second + second.transpose(1, 2) * (1 - torch.eye(k, dtype=w.dtype))
            both = torch.bmm(pi.transpose(0, 1), psi_aug)  # [N, P, 24]
            psi_bar, phi = both[..., :k].transpose(0, 1), both[..., k:].transpose(0, 1)
        dm = phi - m[..., None] * psi_bar  # ∇m = E_π[aΨ] − m E_π[Ψ]
        rb, re_dm = r[..., None] * psi_bar, (r * e)[..., None] * dm
        cross = re_dm.transpose(1, 2) @ psi_bar  # Σ r e ∇m ψ̄ᵀ
        rank = (-self.ce * rb.transpose(1, 2) @ psi_bar
                + 2 * self.mse * ((r[..., None] * dm).transpose(1, 2) @ dm
                                  - cross - cross.transpose(1, 2)))
        eye = torch.eye(k, dtype=w.dtype)
        return second + rank + 2 * self.prior[:, None, None] * eye


#: The final fit's softmax takes 2^(z·log2 e − b) (torch's exp2 kernel is about twice as fast as
#: exp on this CPU) with a shift b per row held fixed over many steps (no max pass per step): b
#: is renewed, and the step redone, where a row's total Σ_a 2^(…) leaves [2^-SAFE_LOG2_TOTAL,
#: 2^SAFE_LOG2_TOTAL] (there every π that counts is a normal float and nothing overflows).
SAFE_LOG2_TOTAL = 60
_SAFE_LOW, _SAFE_HIGH = 2.0 ** -SAFE_LOG2_TOTAL, 2.0 ** SAFE_LOG2_TOTAL


class _OneProblem:
    """The loss and gradient of one _WProblems problem on every row (share 1/N), the final
    Adam fit's: value_grad's numbers (to rounding) in preallocated buffers, without a max pass
    over the logits and with a third of its small operations (each costs a few µs, as much as
    a pass over a [2,000] vector)."""

    def __init__(self, problem: _WProblems) -> None:
        if len(problem.share) != 1 or len(problem.prior) != 1:
            raise ValueError("one problem on every row")
        n, a = problem.shape
        dtype = problem.flat_t.dtype
        self.n, self.a = n, a
        self.flat2 = problem.flat_t * (1.0 / math.log(2.0))  # [12, N·A]: base-2 logits
        self.flat2_t = self.flat2.t()
        self.shift: torch.Tensor | None = None  # −b per row as [N·A], None: b = 0
        self.shift_value = 0.0  # the loss's share of b: ce / N · ln 2 · Σ b
        self.y, self.w0 = problem.y, problem.w0
        self.ce, self.mse = problem.ce / n, problem.mse / n
        self.prior = float(problem.prior[0])
        self.label = problem.ce_label_psi[0]  # [12]
        # the logits' gradient is ln 2 · π̃ (α + β e (a − m)) / Σ π̃ per row (π̃ = 2^(z' − b)):
        # [u, v] @ [α 1; β a] with v = e / Σ π̃, u = (1 − (β / α) e m) / Σ π̃, or without
        # cross-entropy (α = 0) [u, v] @ [−β 1; β a] with u = v m
        alpha, beta = math.log(2.0) * self.ce, math.log(2.0) * 2 * self.mse
        self.ratio = beta / alpha if alpha else None
        self.basis = torch.stack([torch.full_like(problem.grid, alpha if alpha else -beta),
                                  beta * problem.grid])
        self.sum_basis = torch.stack([torch.ones_like(problem.grid), problem.grid])
        # the buffers, and the views of them each step uses
        self.z = torch.empty(n * a, dtype=dtype)
        self.pi = self.z.view(n, a)
        self.pi_t = self.pi.t()
        self.sums = torch.empty(2, n, dtype=dtype)  # Σ π̃ and Σ π̃ a per row
        self.total, self.first = self.sums[0], self.sums[1]
        self.m, self.e = torch.empty(n, dtype=dtype), torch.empty(n, dtype=dtype)
        self.uv = torch.empty(2, n, dtype=dtype)
        self.u, self.v, self.uv_t = self.uv[0], self.uv[1], self.uv.t()
        self.g_z = torch.empty(n, a, dtype=dtype)
        self.g_flat = self.g_z.view(-1)
        self.grad = torch.empty(12, dtype=dtype)

    def _exp(self, w: torch.Tensor) -> bool:
        """π̃ at w [12] under the current shift into ``pi``, Σ π̃ and Σ π̃ a into ``sums``; False
        where a row's total is out of range (or not finite)."""
        if self.shift is None:
            torch.mv(self.flat2_t, w, out=self.z)
        else:
            torch.addmv(self.shift, self.flat2_t, w, out=self.z)
        self.z.exp2_()
        torch.mm(self.sum_basis, self.pi_t, out=self.sums)
        low, high = torch.aminmax(self.total)
        return _SAFE_LOW <= float(low) and float(high) <= _SAFE_HIGH

    def _renew_shift(self, w: torch.Tensor) -> None:
        """b = each row's base-2 log-partition at w [12] (computed with its max)."""
        z = torch.mv(self.flat2_t, w).view(self.n, self.a)
        top = z.amax(-1, keepdim=True)
        b = (z - top).exp2_().sum(-1, keepdim=True).log2_().add_(top)  # [N, 1]
        self.shift = (-b).expand(self.n, self.a).reshape(-1)
        self.shift_value = self.ce * math.log(2.0) * float(b.sum())

    def value_grad(self, w: torch.Tensor) -> tuple[float, torch.Tensor]:
        """The loss and its gradient [12] (a buffer, overwritten by the next call) at w [12]."""
        if not self._exp(w):
            self._renew_shift(w)
            self._exp(w)  # still out of range: logits that are not finite, NaN in, NaN out
        inv = self.total.reciprocal_()
        m = torch.mul(self.first, inv, out=self.m)
        e = torch.sub(m, self.y, out=self.e)
        torch.mul(e, inv, out=self.v)
        if self.ratio is None:
            torch.mul(self.v, m, out=self.u)
        else:
            torch.addcmul(inv, self.v, m, value=-self.ratio, out=self.u)
        torch.mm(self.uv_t, self.basis, out=self.g_z).mul_(self.pi)
        grad = torch.mv(self.flat2, self.g_flat, out=self.grad)
        d = w - self.w0
        grad.add_(d, alpha=2 * self.prior).sub_(self.label)
        # ce · mean log Z + mse · mean e² − w · (ce · label Ψ mean) + prior · ‖w − w0‖²
        value = (-self.ce * float(inv.log_().sum()) + self.shift_value
                 + self.mse * float(torch.dot(e, e)) - float(torch.dot(w, self.label))
                 + self.prior * float(torch.dot(d, d)))
        return value, grad


def _fit_w_adam(problem: _WProblems, *, lr: float, max_steps: int, tol: float
                ) -> tuple[torch.Tensor, int]:
    """Full-batch Adam (torch.optim.Adam(fused=True)'s update at its defaults, on closed-form
    gradients) on one w [12] from the archetype's, until the relative loss change stays below
    ``tol`` for 20 steps, or ``max_steps``; returns w and the steps taken."""
    objective = _OneProblem(problem)
    w = problem.w0.clone()
    m, v = torch.zeros_like(w), torch.zeros_like(w)
    step = torch.zeros((), dtype=torch.float32)  # Adam's step count, as the fused kernel reads it
    prev, calm, steps = float("inf"), 0, 0
    while steps < max_steps and calm < 20:
        steps += 1
        cur, grad = objective.value_grad(w)
        step.fill_(steps)
        # one kernel for the whole update (written out in torch ops it is 7, 3x the time)
        torch._fused_adam_([w], [grad], [m], [v], [], [step], lr=lr, beta1=0.9, beta2=0.999,
                           weight_decay=0.0, eps=1e-8, amsgrad=False, maximize=False)
        calm = calm + 1 if abs(prev - cur) <= tol * max(abs(cur), 1e-12) else 0
        prev = cur
    return w, steps


#: Newton's method of the cross-validation: a problem stops when the decrease its Newton step
#: predicts is below NEWTON_TOL times its loss (float64), or after NEWTON_STEPS steps.
NEWTON_TOL = 1e-10
NEWTON_STEPS = 50
#: Where every problem still running last predicted a decrease below NEWTON_REUSE times its
#: loss (near its optimum, where the Hessian hardly changes), their last factors are used again
#: instead of a new Hessian: on the bench's problems that is the last step, which only
#: confirms convergence (w bit for bit as with a new Hessian, one Hessian less per half).
NEWTON_REUSE = 1e-6


def _newton(problems: _WProblems, w0: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Every problem's w [P, 12] to its optimum from ``w0`` [12] by damped Newton steps with a
    backtracking (Armijo) line search, all P at once (a converged problem drops out).
    Returns w and the steps taken by the slowest problem."""
    w = w0.to(problems.w0.dtype).expand(len(problems.prior), -1).clone()
    k = w.shape[1]
    eye = torch.eye(k, dtype=w.dtype)
    active = torch.ones(len(w), dtype=torch.bool)
    factors = torch.zeros(len(w), k, k, dtype=w.dtype)  # each problem's last Cholesky factor
    near = torch.zeros(len(w), dtype=torch.bool)
    # the line search's softmax at the new w where every problem still running took its full
    # step at the first try (the next step's softmax, not computed twice): (problems, parts)
    ahead: tuple[torch.Tensor, _Softmax] | None = None
    steps = 0
    while active.any() and steps < NEWTON_STEPS:
        steps += 1
        idx = torch.nonzero(active)[:, 0]
        sub = problems.take(idx)
        parts: _Softmax | None = None
        if ahead is not None:
            keep = active[ahead[0]]
            pi, inv, log_z, m = ahead[1] if bool(keep.all()) else (x[keep] for x in ahead[1])
            parts = (pi, inv, log_z, m)
            ahead = None
        if bool(near[idx].all()):
            value, grad = sub.value_grad(w[idx], parts)
            chol = factors[idx]
        else:
            value, grad, hess = sub.value_grad_hessian(w[idx], parts)
            # Levenberg damping where the Hessian is not positive definite (the MSE term is
            # not convex everywhere): a descent direction either way
            scale = hess.diagonal(dim1=1, dim2=2).abs().mean(1).clamp(min=1e-12)
            damping = torch.zeros(len(idx), dtype=w.dtype)
            while True:
                chol, info = torch.linalg.cholesky_ex(
                    hess + (damping * scale)[:, None, None] * eye)
                bad = info > 0
                if not bad.any():
                    break
                damping = torch.where(bad, torch.where(damping > 0, damping * 10, 1e-6), damping)
            factors[idx] = chol
        d = -torch.cholesky_solve(grad[..., None], chol)[..., 0]
        decrease = -(grad * d).sum(1)  # twice the decrease the quadratic model predicts
        near[idx] = decrease <= 2 * NEWTON_REUSE * value.abs()
        done = decrease <= 2 * NEWTON_TOL * value.abs().clamp(min=1e-12)
        t = torch.ones(len(idx), dtype=w.dtype)
        pending = ~done
        for tries in range(40):
            if not pending.any():
                break
            trial = w[idx] + t[:, None] * d
            trial_value, trial_parts = sub.value_and_softmax(trial)
            ok = trial_value <= value - 1e-4 * t * decrease
            accept = pending & ok
            w[idx[accept]] = trial[accept]
            if tries == 0 and bool(ok[pending].all()):  # the rest stop here
                ahead = (idx, trial_parts)
            pending &= ~ok
            t = torch.where(pending, t / 2, t)
        done |= pending  # no step lowers the loss any more: at the optimum in float64
        active[idx[done]] = False
    return w, steps


def _fit_w(model: DlirlModel, b: Batch, vehicle_keys: np.ndarray, prior: float | str, *,
           seed: int, lr: float, max_steps: int, tol: float
           ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Fit both axes' w (in place) on Ψ computed once with Adam; returns the history, one entry
    per axis with the prior it used, and the Laplace posterior of w (_laplace), one row per
    axis and term. ``prior="auto"``: on the axes of AUTO_AXES the entry of PRIOR_GRID
    chosen by cross-validation over the vehicles (CV_FOLDS folds; every fold and prior fitted
    at once, in float64 by Newton's method to the optimum), on the others
    RECALIBRATION_PRIOR."""
    psi = _psi_grids(model, b.states)
    keys, vehicle = np.unique(vehicle_keys, return_inverse=True)
    n_veh = len(keys)
    auto = prior == "auto"
    fixed = RECALIBRATION_PRIOR if auto else float(prior)
    priors = PRIOR_GRID
    folds = min(CV_FOLDS, n_veh) if auto and n_veh >= 2 else 0
    fold_of = np.random.default_rng(seed).permutation(n_veh)[vehicle] % max(folds, 1)
    cv_rows = torch.from_numpy(np.stack([fold_of != k for k in range(folds) for _ in priors])
                               if folds else np.zeros((0, len(b)), bool))
    cv_weights = torch.tensor([g / len(np.unique(vehicle[fold_of != k]))
                               for k in range(folds) for g in priors], dtype=torch.float64)
    cfg = model.config
    terms = {"state": CUMULANT_NAMES, "rollout": ROLLOUT_TERMS, "idm": IDM_TERMS}.get(
        cfg.cumulants, tuple(f"learned_{i}" for i in range(N_CUMULANTS)))

    def axis_data(k: int) -> tuple[Any, torch.Tensor, torch.Tensor, torch.Tensor]:
        net = (model.lon, model.lat)[k]
        a = b.actions[:, k]
        return net, a, net.w.detach()[0].clone(), net.two_hot(a)

    def cross_validate(k: int) -> tuple[float, list[float], int]:
        """The prior of axis ``k`` picked by cross-validation, the held-out errors per prior
        and Newton's steps. The 12 problems (folds x priors) are independent: Newton's method
        runs on two halves, side by side where threads allow (the same halves on one thread,
        so the numbers do not depend on the thread count)."""
        net, a, w0, labels = axis_data(k)
        psi64 = psi[k].double()
        problems = _WProblems(psi64, labels, a, net.grid, cv_weights, w0, cfg.ce_weight,
                              cfg.mse_weight, cv_rows)
        problems.curvature_tables()  # made once, shared by the halves
        halves = (torch.arange(0, len(cv_rows), 2), torch.arange(1, len(cv_rows), 2))
        parts = run_axes(lambda h: _newton(problems.take(halves[h]), w0))
        w_cv = torch.empty(len(cv_rows), w0.shape[0], dtype=torch.float64)
        for half, (w_half, _) in zip(halves, parts, strict=True):
            w_cv[half] = w_half
        # held-out squared error of the expected action [folds, priors]
        err = problems.expected_action(w_cv) - a.double()
        held = ((err * err) * (~cv_rows).double()).sum(1).view(folds, len(priors))
        per_fold = (held / (~cv_rows).sum(1).view(folds, len(priors))).numpy()
        cv = (held.sum(0) / len(a)).tolist()
        # the one-standard-error rule, paired over folds (the folds' vehicles differ far
        # more than the priors do): the strongest prior whose excess error over the best
        # is within one standard error of its fold-to-fold spread
        lowest = int(np.argmin(cv))
        excess = per_fold - per_fold[:, lowest:lowest + 1]  # [folds, priors]
        se = excess.std(axis=0, ddof=1) / np.sqrt(folds)
        best = max(g for g, m, e in zip(priors, excess.mean(axis=0), se, strict=True)
                   if m <= e)
        return best, cv, max(steps for _, steps in parts)

    chosen = {k: cross_validate(k) for k in range(2)
              if folds and AXES[k] in AUTO_AXES}  # folds >= 2 here

    def fit_axis(k: int) -> tuple[torch.Tensor, dict[str, Any], list[dict[str, Any]]]:
        net, a, w0, labels = axis_data(k)
        best, cv, cv_steps = chosen.get(k, (fixed, [], 0))

        def problem(grids: torch.Tensor) -> _WProblems:
            return _WProblems(grids, labels, a, net.grid, torch.tensor([best / n_veh]), w0,
                              cfg.ce_weight, cfg.mse_weight)

        # the final fit is the early-stopped Adam on closed-form gradients (it drives better
        # than the optimum, BENCHMARKS.md; with rollout cumulants too), the curvature in float64
        w, steps = _fit_w_adam(problem(psi[k]), lr=lr, max_steps=max_steps, tol=tol)
        posterior = _laplace(problem(psi[k].double()), w, AXES[k], terms)
        return w, {"axis": AXES[k], "steps": steps, "cv_steps": cv_steps, "prior": best,
                   "cv_mse": dict(zip([f"{g:g}" for g in priors], cv, strict=True))
                   if cv else None}, posterior

    fits = run_axes(fit_axis)  # the axes' fits share nothing
    with torch.no_grad():
        for net, (w, _, _) in zip((model.lon, model.lat), fits, strict=True):
            net.w[0] = w
    return [h for _, h, _ in fits], [row for _, _, rows in fits for row in rows]


def _laplace(problem: _WProblems, w: torch.Tensor, axis: str, terms: tuple[str, ...]
             ) -> list[dict[str, Any]]:
    """The Laplace posterior of one axis' w around the fitted ``w`` [12], one row per term:
    archetype w, fitted w, standard deviation and 95 % interval. N times the fitted
    objective (N the samples) is the negative log posterior: the cross-entropy is −log π of
    the recorded action's bins, the MSE a unit-variance Gaussian likelihood of the expected
    action, and the prior N · prior / n_vehicles · ‖w − w0‖². Its Hessian at ``w`` (the
    curvature where the early-stopped fit ended, not at the optimum) is the precision. sd
    and the interval are None where that Hessian is not positive definite."""
    n = problem.shape[0]
    hess = problem.hessian(w.to(problem.w0.dtype)[None])[0] * n
    chol, info = torch.linalg.cholesky_ex(hess)
    sd = (torch.cholesky_inverse(chol).diagonal().sqrt().tolist() if int(info) == 0
          else [None] * len(terms))
    return [{"axis": axis, "term": t, "archetype": float(a), "w": float(x), "sd": s,
             "low": None if s is None else float(x) - Z95 * s,
             "high": None if s is None else float(x) + Z95 * s}
            for t, a, x, s in zip(terms, problem.w0.tolist(), w.tolist(), sd, strict=True)]


def one_step_error(model: Any, s: Samples) -> dict[str, float]:
    """RMSE (m/s²) of the deterministic action of ``model`` (anything with .policy()) on ``s``."""
    from dlirl.models.policy import one_step_errors

    return one_step_errors(model.policy(), for_schema(s, model.schema))
