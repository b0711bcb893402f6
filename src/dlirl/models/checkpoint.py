"""Loading any model folder, and training checkpoints (resume).

The model-file format (header, model.json, weights) is dlirl.models.format, which every model
kind writes and reads through. Loading dispatches on ``kind`` through KINDS, a registry of lazy
``module:Class`` entries: the class is imported on first use, so that no model module imports
this one (no cycle), and other kinds are registered by adding an entry. A registered class
reads its folder with ``Class.load(path, meta)`` and acts through ``.policy()``.
"""

from __future__ import annotations

import hashlib
import json
from importlib import import_module
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from dlirl.errors import ModelFileError
from dlirl.features.schema import FeatureSchema
from dlirl.io import atomic_dir, write_json
from dlirl.models.format import (  # re-exported: the public names of the model-file format
    FORMAT,
    FORMAT_VERSION,
    META,
    WEIGHTS,
    model_schema,
    read_model_json,
    save_model,
)
from dlirl.models.policy import Policy

__all__ = ["FORMAT", "FORMAT_VERSION", "KINDS", "META", "WEIGHTS", "load_model", "load_policy",
           "load_training_state", "model_class", "model_schema", "optimizer_tensors",
           "read_model_json", "restore_optimizer", "samples_sha256", "save_model",
           "save_training_state"]

#: kind -> "module:Class" of the class that reads that kind of model folder.
KINDS: dict[str, str] = {
    "dlirl": "dlirl.models.dlirl:DlirlModel",
    "localized": "dlirl.models.localized:LocalizedModel",
    "idm": "dlirl.models.idm:IDMPolicy",
    "ensemble": "dlirl.models.ensemble:EnsembleModel",
}


def model_class(kind: str, path: Path) -> Any:
    """The class registered for ``kind`` in KINDS (ModelFileError naming ``path`` if none)."""
    if kind not in KINDS:
        raise ModelFileError(f"{path}: unknown model kind {kind!r} (known: {sorted(KINDS)})")
    module, _, name = KINDS[kind].partition(":")
    return getattr(import_module(module), name)


def _check_schema(meta: dict[str, Any], path: Path, schema: FeatureSchema | None) -> None:
    if schema is not None:
        model_schema(meta, path).check_compatible(schema, what=f"data (model {path})")


def load_model(path: str | Path, *, schema: FeatureSchema | None = None,
               kind: str | None = None) -> Any:
    """The trained model object in ``path`` (DlirlModel, LocalizedModel, IDMPolicy,
    EnsembleModel, ...).

    Raises ModelFileError for missing/corrupt/foreign files or a kind other than ``kind``, and
    SchemaError where ``schema`` is given and differs from the model's.
    """
    path = Path(path)
    meta = read_model_json(path)
    k = meta["kind"]
    if kind is not None and k != kind:
        raise ModelFileError(f"{path}: a {k!r} model, expected a {kind!r} model")
    cls = model_class(k, path)
    _check_schema(meta, path, schema)
    return cls.load(path, meta)


def load_policy(path: str | Path, *, schema: FeatureSchema | None = None) -> Policy:
    """A Policy from the model folder ``path``, dispatching on its kind through KINDS."""
    policy: Policy = load_model(path, schema=schema).policy()
    return policy


# --- training checkpoints (resume) -------------------------------------------------------------

def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Flatten an optimizer's state into tensors (for safetensors) and JSON (hyper-parameters)."""
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for idx, st in sd["state"].items():
        for key, val in st.items():
            if isinstance(val, torch.Tensor):
                tensors[f"optim.{idx}.{key}"] = val.detach().contiguous().clone()
            else:
                scalars.setdefault(str(idx), {})[key] = val
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def restore_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor],
                      info: dict[str, Any]) -> None:
    """Inverse of optimizer_tensors."""
    state: dict[int, dict[str, Any]] = {}
    try:
        for name, val in tensors.items():
            if not name.startswith("optim."):
                continue
            _, idx, key = name.split(".", 2)
            state.setdefault(int(idx), {})[key] = val
        for idx, st in info.get("scalars", {}).items():
            state.setdefault(int(idx), {}).update(st)
        opt.load_state_dict({"state": state, "param_groups": info["param_groups"]})
    except (AttributeError, KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ModelFileError(f"cannot resume: the checkpoint's optimizer state does not fit "
                             f"({type(exc).__name__}: {str(exc)[:120]})") from None


def save_training_state(folder: str | Path, tensors: dict[str, torch.Tensor],
                        info: dict[str, Any]) -> None:
    """Write a training checkpoint folder (state.safetensors + state.json) atomically."""
    torch_rng = torch.get_rng_state()
    with atomic_dir(folder) as tmp:
        save_file({**tensors, "rng.torch": torch_rng}, str(tmp / "state.safetensors"))
        write_json(tmp / "state.json", {"format": "dlirl-checkpoint", **info})


def load_training_state(folder: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read a checkpoint written by save_training_state and restore torch's RNG state."""
    folder = Path(folder)
    try:
        info = json.loads((folder / "state.json").read_text())
        tensors = load_file(str(folder / "state.safetensors"))
    except (OSError, ValueError, SafetensorError) as exc:
        raise ModelFileError(f"{folder}: cannot resume, corrupt or missing checkpoint ({exc})") from None
    if not isinstance(info, dict) or info.get("format") != "dlirl-checkpoint":
        raise ModelFileError(f"{folder}: not a dlirl training checkpoint")
    rng = tensors.pop("rng.torch", None)
    for name, t in tensors.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise ModelFileError(f"{folder}: checkpoint tensor {name!r} holds NaN or infinite "
                                 f"values")
    if rng is not None:
        try:
            torch.set_rng_state(rng)
        except (RuntimeError, TypeError) as exc:
            raise ModelFileError(f"{folder}: corrupt random-number state in the checkpoint "
                                 f"({str(exc)[:80]})") from None
    return tensors, info


def samples_sha256(*arrays: np.ndarray) -> str:
    """sha256 of the training arrays (states, actions, ...): identifies the data a model saw."""
    h = hashlib.sha256()
    for a in arrays:
        arr = np.ascontiguousarray(a)
        h.update(str(arr.dtype).encode() + str(arr.shape).encode())
        h.update(arr.data if arr.size else b"")  # the buffer itself: no copy of a large array
    return h.hexdigest()
