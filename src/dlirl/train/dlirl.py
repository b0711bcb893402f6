"""Training the DLIRL archetype on the source culture and recalibrating w on a target culture."""

from __future__ import annotations

import copy
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from dlirl.errors import ConfigError
from dlirl.features.samples import Samples
from dlirl.models.checkpoint import samples_sha256
from dlirl.models.cumulants import (
    counterfactual_cumulants,
    cumulant_statistics,
    state_cumulants,
)
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.models.transform import input_statistics
from dlirl.train.loop import fit

EVAL_CHUNK = 4096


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

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def take(self, idx: torch.Tensor) -> Batch:
        return Batch(self.states[idx], self.next_states[idx], self.actions[idx],
                     self.next_actions[idx], self.has_next[idx],
                     None if self.phi is None else self.phi[idx],
                     self.current[idx], self.nxt[idx],
                     None if self.group is None else self.group[idx],
                     tuple((lo[idx], hi[idx], fr[idx]) for lo, hi, fr in self.labels),
                     tuple((a[idx], n[idx]) for a, n in self.bins))


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


def make_batch(model: DlirlModel, s: Samples, group_ids: np.ndarray | None = None) -> Batch:
    """Tensors of ``s`` for ``model``; state-mode cumulants standardised with the model's stats."""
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
                 group, labels, bins)


def dlirl_loss(model: DlirlModel, b: Batch, *, itd: bool = True
               ) -> tuple[torch.Tensor, dict[str, float]]:
    """Cross-entropy (two-hot label) + expected-action MSE + inverse TD, summed over both axes.

    ITD: ‖Ψ(s,a) − (Φ(s,a) + γ·stopgrad Ψ(s',a'))‖² at the recorded (binned) a and a', masked
    where there is no next step. Φ is the learned head (learned mode, gradient reaches it) or the
    observed cumulants (state mode).
    """
    cfg = model.config
    x = model.transform(b.states)
    xn = model.transform(b.next_states) if itd else None
    group: int | torch.Tensor | None = b.group if b.group is not None else 0
    total = torch.zeros(())
    parts: dict[str, float] = {}
    rows = torch.arange(len(b))
    mask = b.has_next.to(torch.float32)
    for axis, net, col in (("lon", model.lon, 0), ("lat", model.lat, 1)):
        a = b.actions[:, col]
        hidden = net.hidden(net.encoder(x))  # [B, A, M]
        logp = torch.log_softmax(net.q_grid(hidden, group), dim=-1)
        lo, hi, frac = b.labels[col]
        ce = -((1 - frac) * logp[rows, lo] + frac * logp[rows, hi]).mean()
        mse = ((logp.exp() @ net.grid - a) ** 2).mean()
        loss = cfg.ce_weight * ce + cfg.mse_weight * mse
        parts[f"{axis}_ce"], parts[f"{axis}_mse"] = float(ce.detach()), float(mse.detach())
        if itd and xn is not None:
            idx, idx_next = b.bins[col]
            with torch.no_grad():
                psi_next = net.psi_head(net.hidden(net.encoder(xn), idx_next))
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
                    err = ((net.psi_head(hidden) - (phi + cfg.gamma * psi_next[:, None, :])) ** 2).sum(-1).mean(-1)
                else:
                    phi = (b.phi - model.phi_mean) / model.phi_std
                    err = ((net.psi_head(h_sa) - (phi + cfg.gamma * psi_next)) ** 2).sum(-1)
            itd_loss = (err * mask).sum() / mask.sum().clamp(min=1.0)
            loss = loss + cfg.itd_weight * itd_loss
            parts[f"{axis}_itd"] = float(itd_loss.detach())
        total = total + loss
    parts["loss"] = float(total.detach())
    return total, parts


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


def _meta(train: Samples, val: Samples | None, **extra: Any) -> dict[str, Any]:
    return {
        "samples_sha256": samples_sha256(train.states, train.actions, train.next_states,
                                         train.next_actions, train.has_next),
        "n_samples": {"train": len(train), "val": 0 if val is None else len(val)},
        "n_vehicles": {"train": len(np.unique(train.vehicle_keys())) if len(train) else 0},
        **extra,
    }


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
) -> DlirlModel:
    """Learn the archetype Ψ (and Φ or w) on the source culture; returns the best-validation model.

    learned mode: w fixed to ones, Ψ, Φ and the encoders learned. state mode: Φ = the 12 readable
    cumulants, Ψ and w learned. With ``n_groups`` > 1, ``group_ids`` [N] (0..K-1) picks the w of
    each training sample (one w per driver group over a shared Ψ); validation then uses GPI.
    """
    cfg = replace(config or DlirlConfig(), cumulants=cumulants, n_groups=n_groups)
    if n_groups > 1:
        if group_ids is None or len(group_ids) != len(train):
            raise ConfigError(f"n_groups={n_groups} needs group_ids, one per training sample")
        if np.min(group_ids) < 0 or np.max(group_ids) >= n_groups:
            raise ConfigError(f"group_ids must lie in 0..{n_groups - 1}")
    elif group_ids is not None:
        group_ids = None
    train.schema.check_compatible(val.schema, what="validation samples")
    torch.manual_seed(seed)
    mean, std = input_statistics(train.states, train.schema)
    pm = ps = None
    if cfg.cumulants == "state":
        pm, ps = cumulant_statistics(state_cumulants(train.states, train.next_states, train.schema))
    model = DlirlModel(train.schema, cfg, input_mean=mean, input_std=std, phi_mean=pm, phi_std=ps)
    tb = make_batch(model, train, group_ids)
    vb = make_batch(model, val)
    vb.group = None
    # learned mode: w stays all-ones on the source (the paper); state mode learns it.
    params = [p for n, p in model.named_parameters() if cfg.cumulants == "state" or not n.endswith(".w")]
    for n, p in model.named_parameters():
        p.requires_grad_(cfg.cumulants == "state" or not n.endswith(".w"))
    identity = {"kind": "dlirl-archetype", "config": cfg.to_json(), "seed": seed, "lr": lr,
                "batch_size": batch_size, "patience": patience,
                "data": _meta(train, val)["samples_sha256"]}
    vb_eval = vb if len(vb) else tb
    history = fit(model, params, len(tb), lambda idx: dlirl_loss(model, tb.take(idx)),
                  lambda: evaluate(model, vb_eval), epochs=epochs, batch_size=batch_size, lr=lr,
                  seed=seed, patience=patience, checkpoint_dir=checkpoint_dir, resume=resume,
                  progress=progress, identity=identity, desc="archetype")
    for p in model.parameters():
        p.requires_grad_(True)
    model.meta = _meta(train, val, role="archetype", culture=culture, fraction=1.0, seed=seed,
                       history=history, trainable_parameters=len_params(params))
    return model.eval()


def len_params(params: list[torch.nn.Parameter]) -> int:
    return int(sum(p.numel() for p in params))


def recalibrate(
    archetype: DlirlModel,
    target_train: Samples,
    *,
    seed: int = 0,
    lr: float = 0.01,
    max_steps: int = 2000,
    tol: float = 1e-5,
    mode: str = "w",
    epochs: int = 10,
    finetune_lr: float = 1e-3,
    culture: str | None = None,
    fraction: float | None = None,
    progress: bool = False,
) -> DlirlModel:
    """Fit the culture vector w of ``archetype`` on target samples; returns a NEW model.

    mode "w": every other parameter frozen (24 numbers for both axes); Ψ(s, a_grid) of the target
    computed once, then w fitted full-batch with Adam to convergence (relative loss change below
    ``tol`` for 20 steps, or ``max_steps``) on cross-entropy + expected-action MSE. The archetype
    is not modified. mode "w+head": w and both Ψ output heads, "full": everything (ablations;
    minibatch epochs at ``finetune_lr`` with early stopping on a held-out tenth of the target
    samples).
    """
    if mode not in ("w", "w+head", "full"):
        raise ConfigError(f"mode must be 'w', 'w+head' or 'full', not {mode!r}")
    archetype.schema.check_compatible(target_train.schema, what="target samples")
    if len(target_train) == 0:
        raise ConfigError("no target samples to recalibrate on")
    model = copy.deepcopy(archetype)
    torch.manual_seed(seed)
    cfg = model.config
    if cfg.n_groups > 1:  # one target culture: a single w, started from the groups' mean
        new = DlirlModel(model.schema, replace(cfg, n_groups=1))
        sd = model.state_dict()
        for ax in ("lon", "lat"):
            sd[f"{ax}.w"] = sd[f"{ax}.w"].mean(dim=0, keepdim=True)
        new.load_state_dict(sd)
        model, cfg = new, new.config
    for p in model.parameters():
        p.requires_grad_(False)
    tb = make_batch(model, target_train)
    history: list[dict[str, float]]
    if mode == "w":
        params = [model.lon.w, model.lat.w]
        for p in params:
            p.requires_grad_(True)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # a tiny problem: thread barriers cost more than they give
        try:
            history = _fit_w(model, tb, lr=lr, max_steps=max_steps, tol=tol, progress=progress)
        finally:
            torch.set_num_threads(threads)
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
        fit_b = tb.take(torch.from_numpy(np.flatnonzero(~val_idx)))
        val_b = tb.take(torch.from_numpy(np.flatnonzero(val_idx))) if val_idx.any() else fit_b
        history = fit(model, params, len(fit_b), lambda idx: dlirl_loss(model, fit_b.take(idx)),
                      lambda: evaluate(model, val_b), epochs=epochs, batch_size=128,
                      lr=finetune_lr, seed=seed, patience=3, checkpoint_dir=None,
                      resume=False, progress=progress, identity={}, desc=f"recalibrate {mode}")
    n_trainable = len_params(params)
    for p in model.parameters():
        p.requires_grad_(True)
    base = {k: v for k, v in archetype.meta.items() if k not in ("history",)}
    model.meta = _meta(target_train, None, role="recalibrated", mode=mode, culture=culture,
                       fraction=fraction, seed=seed, history=history,
                       trainable_parameters=n_trainable,
                       archetype={"samples_sha256": base.get("samples_sha256"),
                                  "culture": base.get("culture"),
                                  "cumulants": cfg.cumulants})
    return model.eval()


def _fit_w(model: DlirlModel, b: Batch, *, lr: float, max_steps: int, tol: float,
           progress: bool) -> list[dict[str, float]]:
    """Full-batch Adam on w only, over Ψ computed once (no grad)."""
    cfg = model.config
    with torch.no_grad():
        psis: list[list[torch.Tensor]] = [[], []]
        for i in range(0, len(b), EVAL_CHUNK):
            pl, pa = model.psi_grids(b.states[i:i + EVAL_CHUNK])
            psis[0].append(pl)
            psis[1].append(pa)
        psi = [torch.cat(p) for p in psis]
        labels = [model.lon.two_hot(b.actions[:, 0]), model.lat.two_hot(b.actions[:, 1])]
    nets = (model.lon, model.lat)
    opt = torch.optim.Adam([model.lon.w, model.lat.w], lr=lr)
    history: list[dict[str, float]] = []
    prev, calm = float("inf"), 0
    bar = tqdm(range(max_steps), desc="recalibrate w", file=sys.stderr, disable=not progress)
    for step in bar:
        loss = torch.zeros(())
        for k, net in enumerate(nets):
            logp = torch.log_softmax(net.q_values(psi[k], 0), dim=-1)
            ce = -(labels[k] * logp).sum(-1).mean()
            mse = ((logp.exp() @ net.grid - b.actions[:, k]) ** 2).mean()
            loss = loss + cfg.ce_weight * ce + cfg.mse_weight * mse
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        cur = float(loss.detach())
        if step % 50 == 0:
            history.append({"step": step, "loss": cur})
        calm = calm + 1 if abs(prev - cur) <= tol * max(abs(cur), 1e-12) else 0
        prev = cur
        if calm >= 20:
            break
    history.append({"step": step, "loss": prev})
    bar.close()
    return history


def one_step_error(model: Any, s: Samples) -> dict[str, float]:
    """RMSE (m/s²) of the deterministic action of ``model`` (anything with .policy()) on ``s``."""
    from dlirl.models.policy import one_step_errors

    return one_step_errors(model.policy(), s)
