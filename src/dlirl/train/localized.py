"""Training the paper's localized baseline: an LSTM regressing (ax, ay) on the target's own data."""

from __future__ import annotations

from pathlib import Path
from typing import Unpack

import numpy as np
import torch

from dlirl.features.samples import Samples
from dlirl.models.localized import LocalizedConfig, LocalizedModel
from dlirl.train.dlirl import EVAL_CHUNK
from dlirl.train.wiring import TrainerOptions, Wiring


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
    **options: Unpack[TrainerOptions],
) -> LocalizedModel:
    """Train the LSTM baseline by MSE on standardised (ax, ay); returns the best-validation model.

    Its ``residual_std`` (m/s², per axis) is the std of the training residuals. ``options``
    (dlirl.train.wiring.TrainerOptions: past-motion dropout, device, closed-loop selection,
    recovery training) as in ``train_archetype``; the model is returned on the CPU.
    """
    wiring = Wiring(train, val, seed=seed, **options)
    train, val, dev, dropout = wiring.train, wiring.val, wiring.device, wiring.dropout
    mean, std = wiring.statistics()
    a = np.asarray(wiring.recovery.actions_for_statistics(), np.float64)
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
    n_train = len(train)

    def rebuild(extra: Samples) -> None:
        nonlocal xs, ys
        xs = torch.cat([xs[:n_train], _t(extra.states).to(dev)])
        ys = torch.cat([ys[:n_train], (_t(extra.actions).to(dev) - model.action_mean)
                        / model.action_std])

    def batch_loss(idx: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        idx = wiring.rows(idx)
        x = dropout.apply(xs[idx], dropout.rows(len(idx))) if dropout.p else xs[idx]
        loss = ((model.forward_std(x) - ys[idx]) ** 2).mean()
        return loss, {"loss": float(loss.detach())}

    def val_loss() -> float:
        pred = (_predict(model, xv) - model.action_mean) / model.action_std
        return float(((pred - yv) ** 2).mean())

    params = list(model.parameters())
    history = wiring.fit(model, params, batch_loss, val_loss, action=lambda s: model(s)[:, 0],
                         rebuild=rebuild,
                         identity={"kind": "localized", "config": model.config.to_json()},
                         epochs=epochs, batch_size=batch_size, lr=lr,
                         patience=patience, checkpoint_dir=checkpoint_dir, resume=resume,
                         progress=progress, desc="localized")
    resid = _predict(model, xs[:n_train]).cpu() - _t(train.actions)
    model.to("cpu")
    model.residual_std.copy_(resid.std(dim=0) if len(resid) > 1 else torch.zeros(2))
    model.meta = wiring.meta(history, params, role="localized", culture=culture,
                             fraction=fraction)
    return model.eval()
