"""Training the paper's localized baseline: an LSTM regressing (ax, ay) on the target's own data,
or the residual on an IDM prior (dlirl.models.idm_residual)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any, Unpack

import numpy as np
import torch

from dlirl.errors import DataFormatError
from dlirl.features.samples import Samples
from dlirl.models.idm import (
    IDMParams,
    calibrate_idm,
    car_following_episodes,
    spacing_rmse,
)
from dlirl.models.idm_residual import IDMPrior, check_prior_schema, prior_params
from dlirl.models.localized import LocalizedConfig, LocalizedModel
from dlirl.train.dlirl import EVAL_CHUNK
from dlirl.train.wiring import TrainerOptions, Wiring


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


def _predict(model: LocalizedModel, states: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat([model(states[i:i + EVAL_CHUNK]) for i in range(0, len(states), EVAL_CHUNK)]) \
            if len(states) else torch.zeros(0, 2)


def prior_idm(train: Samples, spacing: IDMParams | None = None) -> tuple[IDMParams, dict[str, Any]]:
    """The IDM of the prior: of the one-step and the spacing fit on ``train``
    (dlirl.models.idm.calibrate_idm), the one of lower spacing RMSE on ``train``'s
    car-following episodes (the one-step fit where there is none); ``spacing``: that fit where
    it is known already (the recovery labeller's). Returns it and what model.json records."""
    one = calibrate_idm(train, lateral=False).params
    episodes = car_following_episodes(train)
    if len(episodes) == 0:
        return one, {"calibration": "one-step", "spacing_rmse_m": None}
    if spacing is None:
        try:
            spacing = calibrate_idm(train, lateral=False, method="spacing").params
        except DataFormatError:  # no episode long enough to fit on
            return one, {"calibration": "one-step", "spacing_rmse_m": None}
    fits = {"one-step": one, "spacing": spacing}
    rmse = {name: spacing_rmse(episodes, p) for name, p in fits.items()}
    best = min(rmse, key=lambda n: rmse[n])
    return fits[best], {"calibration": best, "spacing_rmse_m": rmse}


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
    prior: str = "none",
    idm: IDMParams | None = None,
    **options: Unpack[TrainerOptions],
) -> LocalizedModel:
    """Train the LSTM baseline by MSE on standardised (ax, ay); returns the best-validation model.

    ``prior="idm"``: the LSTM learns the residual a - IDM(state) on the IDM ``idm``, by default
    ``prior_idm`` of the training samples (which needs the front gap in the state: ConfigError
    otherwise); the recovery samples' targets likewise. Its ``residual_std`` (m/s², per axis)
    is the std of the training residuals. ``options`` (dlirl.train.wiring.TrainerOptions:
    past-motion dropout, device, closed-loop selection, recovery training) as in
    ``train_archetype``; the model is returned on the CPU.
    """
    check_prior_schema(prior, train.schema)
    wiring = Wiring(train, val, seed=seed, **options)
    train, val, dev, dropout = wiring.train, wiring.val, wiring.device, wiring.dropout
    mean, std = wiring.statistics()
    a = np.array(wiring.recovery.actions_for_statistics(), np.float64)  # a copy: changed below
    prior_meta: dict[str, Any] = {}
    if prior == "idm":
        if idm is None:
            rec = wiring.recovery
            idm, prior_meta = prior_idm(train, rec.idm if rec.idm_source == "spacing" else None)
        else:
            prior_meta = {"calibration": "given"}
        config = replace(config or LocalizedConfig(), prior="idm", idm=prior_params(idm))
        # the targets' statistics are the residuals' (the last frame is all the IDM reads)
        last = torch.from_numpy(np.ascontiguousarray(
            wiring.recovery.states_for_statistics()[:, -1:], np.float32))
        a[:, 0] -= IDMPrior(train.schema, config.idm)(last).double().numpy()
    a_mean = a.mean(axis=0) if len(a) else np.zeros(2)
    a_std = np.maximum(a.std(axis=0), 1e-3) if len(a) else np.ones(2)
    model = LocalizedModel(train.schema, config, input_mean=mean, input_std=std,
                           action_mean=a_mean, action_std=a_std)
    model.to(dev)

    def target(states: torch.Tensor, actions: np.ndarray) -> torch.Tensor:
        """What the network regresses: the standardised action, less the prior's."""
        return (_t(actions).to(dev) - model.prior_action(states) - model.action_mean) \
            / model.action_std

    xs = _t(train.states).to(dev)
    ys = target(xs, train.actions)
    vs = val if len(val) else train
    xv = _t(vs.states).to(dev)
    yv = target(xv, vs.actions)
    n_train = len(train)

    def rebuild(extra: Samples) -> None:
        nonlocal xs, ys
        xe = _t(extra.states).to(dev)
        xs = torch.cat([xs[:n_train], xe])
        ys = torch.cat([ys[:n_train], target(xe, extra.actions)])

    def batch_loss(idx: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        idx = wiring.rows(idx)
        x = dropout.apply(xs[idx], dropout.rows(len(idx))) if dropout.p else xs[idx]
        loss = ((model.forward_std(x) - ys[idx]) ** 2).mean()
        return loss, {"loss": float(loss.detach())}

    def val_loss() -> float:
        pred = (_predict(model, xv) - model.prior_action(xv) - model.action_mean) / model.action_std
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
    if prior == "idm":
        model.meta["prior"] = {"kind": "idm", **prior_meta}
    return model.eval()
