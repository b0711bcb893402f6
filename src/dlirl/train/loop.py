"""The epoch loop shared by every trainer: Adam, seeded data order, early stopping, checkpoints.

The order of the data in epoch e is ``default_rng([seed, e]).permutation(n)``: a function of
(seed, epoch) only, so a run resumed from the checkpoint of epoch e ends exactly where an
uninterrupted run with the same seed does (bit-identical parameters).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from dlirl.errors import ConfigError
from dlirl.models.checkpoint import (
    load_training_state,
    optimizer_tensors,
    restore_optimizer,
    save_training_state,
)
from dlirl.train.selection import CRITERION

LAST = "last"


def _state(model: nn.Module, prefix: str) -> dict[str, torch.Tensor]:
    return {f"{prefix}.{k}": v.detach().contiguous().clone() for k, v in model.state_dict().items()}


def _unprefix(tensors: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    p = prefix + "."
    return {k[len(p):]: v for k, v in tensors.items() if k.startswith(p)}


def fit(
    model: nn.Module,
    params: list[nn.Parameter],
    n_train: int,
    batch_loss: Callable[[torch.Tensor], tuple[torch.Tensor, dict[str, float]]],
    val_loss: Callable[[], float],
    *,
    epochs: int,
    batch_size: int,
    lr: float,
    seed: int,
    patience: int,
    checkpoint_dir: str | Path | None,
    resume: bool,
    progress: bool,
    identity: dict[str, Any],
    desc: str = "train",
    on_epoch: Callable[[int], None] | None = None,
    validate: Callable[[], dict[str, float]] | None = None,
    fixed_epochs: bool = False,
    extra_loss: Callable[[], tuple[torch.Tensor, dict[str, float]]] | None = None,
    batch_grad: Callable[[torch.Tensor], dict[str, float]] | None = None,
) -> list[dict[str, float]]:
    """Train ``params`` of ``model`` with Adam; leave the best-validation parameters in ``model``.

    ``batch_loss(index)`` returns the loss of the training rows ``index`` and its parts;
    ``val_loss()`` the validation loss. ``identity`` (config, data hash, seed) is stored in the
    checkpoint and must match on resume. ``on_epoch(e)`` is called before epoch e (0-based)
    starts, also after a resume (e.g. to reseed a data augmentation). ``validate()`` (closed-loop
    selection, dlirl.train.selection) returns the epoch's figures for its history row; their
    ``val_closed_loop`` replaces the validation loss as the criterion of the best epoch and of
    early stopping. ``fixed_epochs``: no early stopping, the last epoch is kept (the rule for
    amounts without validation vehicles, docs/models.md). ``extra_loss()``, where given, is
    called once per batch and added to that batch's loss (e.g. the unrolled loss of
    dlirl.train.unroll); its parts join the history. ``batch_grad(index)``, where given,
    trains instead of ``batch_loss`` where there is no ``extra_loss``: it accumulates the
    rows' gradients into ``.grad`` itself (dlirl.train.dlirl.dlirl_backward: the two axis
    networks side by side) and returns the parts. Returns the per-epoch history.
    """
    if epochs < 1:
        raise ConfigError(f"epochs must be >= 1, not {epochs}")
    if n_train < 1:
        raise ConfigError("no training samples")
    opt = torch.optim.Adam(params, lr=lr, fused=True)
    history: list[dict[str, float]] = []
    best_val = float("inf")
    best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    bad_epochs = 0
    start = 0
    ckpt = Path(checkpoint_dir) / LAST if checkpoint_dir is not None else None
    if resume and ckpt is not None and (ckpt / "state.json").is_file():
        tensors, info = load_training_state(ckpt)
        if info.get("identity") != identity:
            raise ConfigError(f"{ckpt}: checkpoint is of another run (config, data or seed differ); "
                              "remove it or train without --resume")
        model.load_state_dict(_unprefix(tensors, "model"))
        best_state = _unprefix(tensors, "best")
        restore_optimizer(opt, tensors, info["optimizer"])
        history, best_val, bad_epochs = info["history"], float(info["best_val"]), int(info["bad_epochs"])
        start = int(info["epoch"])
    stopped = bad_epochs >= patience
    bar = tqdm(range(start, epochs), desc=desc, unit="epoch", file=sys.stderr, disable=not progress,
               initial=start, total=epochs)
    for epoch in bar:
        if stopped:
            break
        model.train()
        if on_epoch is not None:
            on_epoch(epoch)
        order = torch.from_numpy(np.random.default_rng([seed, epoch]).permutation(n_train))
        sums: dict[str, float] = {}
        for b in range(0, n_train, batch_size):
            opt.zero_grad(set_to_none=True)
            if batch_grad is not None and extra_loss is None:
                parts = batch_grad(order[b:b + batch_size])
            else:
                loss, parts = batch_loss(order[b:b + batch_size])
                if extra_loss is not None:
                    extra, extra_parts = extra_loss()
                    loss, parts = loss + extra, {**parts, **extra_parts}
                loss.backward()
            opt.step()
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v
        n_batches = (n_train + batch_size - 1) // batch_size
        model.eval()
        with torch.no_grad():
            val = float(val_loss())
            figures = validate() if validate is not None else {}
        crit = figures.get(CRITERION, val)
        if not (np.isfinite(val) and np.isfinite(crit)):
            raise ConfigError(f"training diverged at epoch {epoch + 1} (validation loss {val}"
                              f"{f', closed-loop score {crit}' if figures else ''}); "
                              "try a lower learning rate")
        row = {"epoch": epoch + 1, **{k: v / n_batches for k, v in sums.items()}, "val_loss": val,
               **figures}
        history.append(row)
        if fixed_epochs or crit < best_val:
            best_val, bad_epochs = crit, 0
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        else:
            bad_epochs += 1
        stopped = bad_epochs >= patience
        bar.set_postfix(val=f"{crit:.4f}", best=f"{best_val:.4f}")
        if ckpt is not None:
            tensors = {**_state(model, "model"),
                       **{f"best.{k}": v.contiguous() for k, v in best_state.items()}}
            otensors, oinfo = optimizer_tensors(opt)
            save_training_state(ckpt, {**tensors, **otensors}, {
                "identity": identity, "epoch": epoch + 1, "history": history,
                "best_val": best_val, "bad_epochs": bad_epochs, "optimizer": oinfo,
            })
    bar.close()
    model.load_state_dict(best_state)
    return history
