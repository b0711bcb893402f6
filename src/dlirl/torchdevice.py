"""Where torch computes: ``--device cpu|cuda|auto`` of training, recalibration and simulation
inference (and ``[train] device`` of an experiment; docs/experiments.md, "Devices").

Models are stored and loaded on the CPU; a trainer moves its model and batches to the device
and hands the model back on the CPU, a policy moves its states there and its actions back.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch

from dlirl.errors import ConfigError

DEVICES = ("cpu", "cuda", "auto")


def resolve_device(name: str, *, what: str = "--device") -> torch.device:
    """The torch device of ``name``: cpu, cuda (ConfigError where torch sees no GPU) or auto
    (cuda where there is one, else cpu)."""
    if name not in DEVICES:
        raise ConfigError(f"{what}: unknown device {name!r} (known: {', '.join(DEVICES)})")
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        build = "a CPU build" if torch.version.cuda is None else f"CUDA {torch.version.cuda}"
        raise ConfigError(f"{what} cuda: torch {torch.__version__} ({build}) sees no CUDA GPU; "
                          "use --device cpu or auto, or install a CUDA build of torch "
                          "(docs/experiments.md, \"Devices\")")
    return torch.device("cuda")


def policy_to(policy: Any, device: torch.device) -> Any:
    """``policy`` computing on ``device`` (its model moved there); a policy without a torch
    model (IDM, the references) as it is; an ensemble's members and a wrapper's inner policy
    (``members``, ``inner``) moved alike."""
    for inner in (*getattr(policy, "members", ()), getattr(policy, "inner", None)):
        if inner is not None:
            policy_to(inner, device)
    model = getattr(policy, "model", None)
    if isinstance(model, torch.nn.Module) and device.type != "cpu":
        model.to(device)
        policy.device = device
    return policy


@contextmanager
def single_thread(on: bool = True) -> Iterator[None]:
    """torch on one thread inside (where ``on``), the thread count restored after: a chain of
    small operations (an unroll, the recalibration of w) pays more for thread barriers than
    it gains, and an experiment run keeps one thread per worker. On the 2-core development
    machine under load, one unrolled batch of the localized LSTM took 1.7 s of CPU with 2
    threads and 0.05 s with 1."""
    if not on:
        yield
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
