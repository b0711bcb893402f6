"""Training the paper's localized baseline: an LSTM regressing (ax, ay) on the target's own data."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from dlirl.data.dataset import Dataset
from dlirl.features.samples import Samples
from dlirl.models.localized import LocalizedConfig, LocalizedModel
from dlirl.models.policy import Policy
from dlirl.models.transform import input_statistics
from dlirl.torchdevice import resolve_device
from dlirl.train.copycat import PrevActionDropout, without_prev_action
from dlirl.train.dlirl import EVAL_CHUNK, _meta, len_params
from dlirl.train.loop import fit
from dlirl.train.recovery import Recovery, RecoveryOptions
from dlirl.train.selection import epoch_selection

if TYPE_CHECKING:
    from dlirl.data.dataset import Dataset
from dlirl.train.unroll import (
    UNROLL_HORIZON,
    UNROLL_WEIGHT,
    check_unroll_device,
    single_thread,
    unroll_hooks,
)


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


def _predict(model: LocalizedModel, states: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat([model(states[i:i + EVAL_CHUNK]) for i in range(0, len(states), EVAL_CHUNK)]) \
            if len(states) else torch.zeros(0, 2)


def train_localized(
    train: Samples,
    val: Samples,
    *,
    epochs: int = 30,
    batch_size: int = 128,
    lr: float = 1e-3,
    seed: int = 0,
    patience: int = 5,
    checkpoint_dir: str | Path | None = None,
    resume: bool = False,
    config: LocalizedConfig | None = None,
    culture: str | None = None,
    fraction: float | None = None,
    progress: bool = True,
    ax_prev_dropout: float = 0.0,
    drop_prev_action: bool = False,
    device: str = "cpu",
    validate: Callable[[Policy], float] | None = None,
    recovery: str = "none",
    dataset: Dataset | None = None,
    recovery_options: RecoveryOptions | None = None,
    unroll_horizon: int = UNROLL_HORIZON,
    unroll_weight: float = UNROLL_WEIGHT,
) -> LocalizedModel:
    """Train the LSTM baseline by MSE on standardised (ax, ay); returns the best-validation model.

    Its ``residual_std`` (m/s², per axis) is the std of the training residuals.
    ``drop_prev_action``, ``ax_prev_dropout``, ``validate`` (closed-loop selection),
    ``recovery`` (with ``dataset``, ``recovery_options``, ``unroll_horizon``, ``unroll_weight``)
    as in ``train_archetype``; ``device``: cpu, cuda or auto (dlirl.torchdevice), the model is
    returned on the CPU.
    """
    dev = resolve_device(device)
    check_unroll_device(recovery, dev)
    if drop_prev_action:
        train, val = without_prev_action(train), without_prev_action(val)
    train.schema.check_compatible(val.schema, what="validation samples")
    rec = Recovery(recovery, train, dataset=dataset, seed=seed, options=recovery_options)
    torch.manual_seed(seed)
    mean, std = input_statistics(rec.states_for_statistics(), train.schema)
    a = np.asarray(rec.actions_for_statistics(), np.float64)
    a_mean = a.mean(axis=0) if len(a) else np.zeros(2)
    a_std = np.maximum(a.std(axis=0), 1e-3) if len(a) else np.ones(2)
    model = LocalizedModel(train.schema, config, input_mean=mean, input_std=std,
                           action_mean=a_mean, action_std=a_std)
    model.to(dev)
    xs = _t(train.states).to(dev)
    ys = (_t(train.actions).to(dev) - model.action_mean) / model.action_std
    vs = val if len(val) else train
    xv = _t(vs.states).to(dev)
    yv = (_t(vs.actions).to(dev) - model.action_mean) / model.action_std

    dropout = PrevActionDropout(ax_prev_dropout, train.schema, train.states, seed)
    n_train = len(train)

    def on_epoch(epoch: int) -> None:
        nonlocal xs, ys
        dropout.start_epoch(epoch)
        if rec.start_epoch(epoch, model.policy) and rec.samples is not None:
            model.train()  # the rollouts put it in eval mode
            xs = torch.cat([xs[:n_train], _t(rec.samples.states).to(dev)])
            ys = torch.cat([ys[:n_train], (_t(rec.samples.actions).to(dev) - model.action_mean)
                            / model.action_std])
        if unroll_epoch is not None:
            unroll_epoch(epoch)

    extra_loss, unroll_epoch = unroll_hooks(recovery, dataset, train, lambda s: model(s)[:, 0],
                                            horizon=unroll_horizon, weight=unroll_weight,
                                            seed=seed)
    unroll = {"horizon": unroll_horizon, "weight": unroll_weight} if extra_loss else None

    def batch_loss(idx: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        extra = rec.rows(len(idx))  # recovery rows follow the training rows in xs, ys
        if extra is not None and extra.size:
            idx = torch.cat([idx, torch.from_numpy(extra + n_train)])
        x = dropout.apply(xs[idx], dropout.rows(len(idx))) if dropout.p else xs[idx]
        loss = ((model.forward_std(x) - ys[idx]) ** 2).mean()
        return loss, {"loss": float(loss.detach())}

    def val_loss() -> float:
        pred = (_predict(model, xv) - model.action_mean) / model.action_std
        return float(((pred - yv) ** 2).mean())

    params = list(model.parameters())
    prev_action = {"dropout": dropout.p, "dropped": drop_prev_action}
    identity = {"kind": "localized", "config": model.config.to_json(), "seed": seed, "lr": lr,
                "batch_size": batch_size, "patience": patience,
                "data": _meta(train, val)["samples_sha256"], "prev_action": prev_action,
                **rec.identity(), **({"unroll": unroll} if unroll else {})}
    by_driving, fixed = epoch_selection(validate, model)
    if validate is not None:
        identity["selection"] = "fixed-epochs" if fixed else "closed-loop"
    with single_thread(extra_loss is not None):
        history = fit(model, params, n_train, batch_loss, val_loss, epochs=epochs,
                      batch_size=batch_size, lr=lr, seed=seed, patience=patience,
                      checkpoint_dir=checkpoint_dir, resume=resume, progress=progress,
                      identity=identity, desc="localized", on_epoch=on_epoch,
                      validate=by_driving, fixed_epochs=fixed, extra_loss=extra_loss)
    resid = _predict(model, xs[:n_train]).cpu() - _t(train.actions)
    model.to("cpu")
    model.residual_std.copy_(resid.std(dim=0) if len(resid) > 1 else torch.zeros(2))
    model.meta = _meta(train, val, role="localized", culture=culture, fraction=fraction, seed=seed,
                       history=history, trainable_parameters=len_params(params),
                       prev_action=prev_action, recovery=rec.meta(),
                       **({"unroll": unroll} if unroll else {}))
    return model.eval()
