"""What the trainers of networks from scratch (``train_archetype``, ``train_localized``) wire
alike around their own loss: the device, the past-motion options (dlirl.train.copycat),
recovery training (dlirl.train.recovery, dlirl.train.unroll), closed-loop selection
(dlirl.train.selection), the checkpoint identity, the epoch loop (dlirl.train.loop) and the
model's meta (docs/models.md, "Recovery training" and "Model selection")."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, TypedDict

import numpy as np
import torch
from torch import nn

from dlirl.data.dataset import Dataset
from dlirl.features.samples import Samples
from dlirl.models.checkpoint import samples_sha256
from dlirl.models.policy import Policy
from dlirl.models.transform import input_statistics
from dlirl.torchdevice import resolve_device, single_thread
from dlirl.train.copycat import PrevActionDropout, without_prev_action
from dlirl.train.loop import fit
from dlirl.train.recovery import Recovery, RecoveryOptions
from dlirl.train.selection import epoch_selection
from dlirl.train.unroll import (
    UNROLL_EVERY,
    UNROLL_HORIZON,
    UNROLL_WEIGHT,
    check_unroll_device,
    unroll_hooks,
)

Loss = tuple[torch.Tensor, dict[str, float]]


class TrainerOptions(TypedDict, total=False):
    """The keywords ``train_archetype`` and ``train_localized`` share, each optional (the
    defaults are those of ``Wiring``): past-motion dropout or its removal
    (dlirl.train.copycat), the torch device (cpu, cuda, auto), ``validate(policy)`` (e.g. a
    dlirl.train.selection.ClosedLoopValidator: the epoch and early stopping are chosen by it,
    lower is better, instead of the validation loss), and recovery training: the method of
    dlirl.train.recovery.RECOVERY_METHODS, the training culture's Dataset it drives in, its
    settings, and the horizon, weight and minibatch interval (every k-th) of the unrolled loss
    (dlirl.train.unroll)."""

    ax_prev_dropout: float
    drop_prev_action: bool
    device: str
    validate: Callable[[Policy], float] | None
    recovery: str
    dataset: Dataset | None
    recovery_options: RecoveryOptions | None
    unroll_horizon: int
    unroll_weight: float
    unroll_every: int


def data_sha256(train: Samples) -> str:
    """The hash of the training arrays that identifies the data a model saw."""
    return samples_sha256(train.states, train.actions, train.next_states, train.next_actions,
                          train.has_next)


def samples_meta(train: Samples, val: Samples | None, **extra: Any) -> dict[str, Any]:
    """The model meta of every trainer: the training samples' hash, the sample and vehicle
    counts, then ``extra``."""
    return {
        "samples_sha256": data_sha256(train),
        "n_samples": {"train": len(train), "val": 0 if val is None else len(val)},
        "n_vehicles": {"train": len(np.unique(train.vehicle_keys())) if len(train) else 0},
        **extra,
    }


def len_params(params: list[nn.Parameter]) -> int:
    return int(sum(p.numel() for p in params))


class Wiring:
    """The shared part of one training run. Made before the model (``statistics()`` gives its
    input standardisation); the trainer builds its model and its tensors, adds the recovery
    rows to each minibatch index (``rows``), blanks past motion with ``dropout``, and calls
    ``fit``, then ``meta``.

    ``train`` and ``val`` are the samples the model sees (without ax_prev/ay_prev where
    ``drop_prev_action``); ``recovery`` holds the recovery samples, which follow the training
    rows in the trainer's tensors.
    """

    def __init__(self, train: Samples, val: Samples, *, seed: int,
                 check: Callable[[Samples], None] | None = None, ax_prev_dropout: float = 0.0,
                 drop_prev_action: bool = False, device: str = "cpu",
                 validate: Callable[[Policy], float] | None = None, recovery: str = "none",
                 dataset: Dataset | None = None, recovery_options: RecoveryOptions | None = None,
                 unroll_horizon: int = UNROLL_HORIZON, unroll_weight: float = UNROLL_WEIGHT,
                 unroll_every: int = UNROLL_EVERY) -> None:
        """``check(train)``: the trainer's own checks of the samples its model will see; the
        other keywords: ``TrainerOptions``."""
        self.device = resolve_device(device)  # cpu, cuda or auto (dlirl.torchdevice)
        check_unroll_device(recovery, self.device)
        if drop_prev_action:
            train, val = without_prev_action(train), without_prev_action(val)
        if check is not None:  # the trainer's own checks of what its model will see
            check(train)
        train.schema.check_compatible(val.schema, what="validation samples")
        self.train, self.val, self.seed, self.validate = train, val, seed, validate
        self.method, self.dataset = recovery, dataset
        self.recovery = Recovery(recovery, train, dataset=dataset, seed=seed,
                                 options=recovery_options)
        self.dropout = PrevActionDropout(ax_prev_dropout, train.schema, train.states, seed)
        self.prev_action = {"dropout": self.dropout.p, "dropped": drop_prev_action}
        self.horizon, self.weight, self.every = unroll_horizon, unroll_weight, unroll_every
        self.unroll: dict[str, Any] | None = None
        torch.manual_seed(seed)  # the model's initialisation, which follows

    @property
    def n_train(self) -> int:
        return len(self.train)

    def statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """The input mean and std of the model: over the training and recovery states."""
        return input_statistics(self.recovery.states_for_statistics(), self.train.schema)

    def rows(self, idx: torch.Tensor) -> torch.Tensor:
        """The minibatch index ``idx`` with the recovery rows of this minibatch appended (they
        follow the ``n_train`` training rows)."""
        extra = self.recovery.rows(len(idx))
        if extra is not None and extra.size:
            idx = torch.cat([idx, torch.from_numpy(extra + self.n_train)])
        return idx

    def fit(self, model: Any, params: list[nn.Parameter],
            batch_loss: Callable[[torch.Tensor], Loss], val_loss: Callable[[], float], *,
            action: Callable[[torch.Tensor], torch.Tensor],
            rebuild: Callable[[Samples], None], identity: dict[str, Any], epochs: int,
            batch_size: int, lr: float, patience: int, checkpoint_dir: str | Path | None,
            resume: bool, progress: bool, desc: str,
            batch_grad: Callable[[torch.Tensor], dict[str, float]] | None = None
            ) -> list[dict[str, float]]:
        """``dlirl.train.loop.fit`` with recovery, the unrolled loss and closed-loop selection.

        ``action(states)``: the model's ax for a batch of states (the unrolled loss of
        dlirl.train.unroll drives with it); ``rebuild(samples)``: the trainer's
        training tensors made anew from the training samples followed by ``samples`` (the
        recovery samples of the epoch); ``identity``: the trainer's part of the checkpoint
        identity (its kind and config); ``batch_grad``: as in dlirl.train.loop.fit.
        Returns the history."""
        rec, dropout = self.recovery, self.dropout
        extra_loss, unroll_epoch = unroll_hooks(
            self.method, self.dataset, self.train, action, horizon=self.horizon,
            weight=self.weight, seed=self.seed, every=self.every)
        self.unroll = ({"horizon": self.horizon, "weight": self.weight, "every": self.every}
                       if extra_loss else None)

        def on_epoch(epoch: int) -> None:
            dropout.start_epoch(epoch)
            if rec.start_epoch(epoch, model.policy) and rec.samples is not None:
                model.train()  # the rollouts put it in eval mode
                rebuild(rec.samples)
            if unroll_epoch is not None:
                unroll_epoch(epoch)

        identity = {**identity, "seed": self.seed, "lr": lr, "batch_size": batch_size,
                    "patience": patience,
                    # the hash alone: samples_meta would also key every sample's vehicle
                    "data": data_sha256(self.train),
                    "prev_action": self.prev_action, **rec.identity(), **self._unroll()}
        by_driving, fixed = epoch_selection(self.validate, model)
        if self.validate is not None:
            identity["selection"] = "fixed-epochs" if fixed else "closed-loop"
        with single_thread(extra_loss is not None):
            return fit(model, params, self.n_train, batch_loss, val_loss, epochs=epochs,
                       batch_size=batch_size, lr=lr, seed=self.seed, patience=patience,
                       checkpoint_dir=checkpoint_dir, resume=resume, progress=progress,
                       identity=identity, desc=desc, on_epoch=on_epoch, validate=by_driving,
                       fixed_epochs=fixed, extra_loss=extra_loss, batch_grad=batch_grad)

    def _unroll(self) -> dict[str, Any]:
        return {"unroll": self.unroll} if self.unroll else {}

    def meta(self, history: list[dict[str, float]], params: list[nn.Parameter], *, role: str,
             culture: str | None, fraction: float | None) -> dict[str, Any]:
        """The trained model's meta."""
        return samples_meta(self.train, self.val, role=role, culture=culture, fraction=fraction,
                            seed=self.seed, history=history,
                            trainable_parameters=len_params(params),
                            prev_action=self.prev_action, recovery=self.recovery.meta(),
                            **self._unroll())
