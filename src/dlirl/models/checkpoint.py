"""Model files: a MODEL is a folder with model.safetensors (tensors) + model.json (everything else).

No pickle anywhere: tensors go through safetensors, the rest (config, feature schema, input
statistics, provenance, training history, optimizer hyper-parameters) through JSON. Loading
dispatches on ``kind`` through POLICY_LOADERS / MODEL_LOADERS, so other kinds (e.g. "idm") can be
registered by other modules.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from dlirl import __version__
from dlirl.errors import ConfigError, ModelFileError, short_repr
from dlirl.features.schema import KNOWN_COLUMNS, FeatureSchema
from dlirl.io import atomic_dir, write_json
from dlirl.models import limits
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.models.localized import LocalizedConfig, LocalizedModel
from dlirl.models.policies import DlirlPolicy, LocalizedPolicy
from dlirl.models.policy import Policy

FORMAT = "dlirl-model"
FORMAT_VERSION = 1
WEIGHTS = "model.safetensors"
META = "model.json"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _tensors(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().contiguous().clone() for k, v in module.state_dict().items()}


def save_model(model: DlirlModel | LocalizedModel, path: str | Path) -> Path:
    """Write ``model`` to the folder ``path`` (replacing it atomically); returns the path."""
    path = Path(path)
    meta: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": model.kind,
        "package_version": __version__,
        "config": model.config.to_json(),
        "schema": model.schema.to_json(),
        "input_statistics": {
            "columns": [c for c in model.schema.columns if not c.startswith("ttc_")],
            "mean": model.transform.mean.tolist(),
            "std": model.transform.std.tolist(),
        },
        **model.meta,
    }
    with atomic_dir(path) as tmp:
        save_file(_tensors(model), str(tmp / WEIGHTS))
        meta["weights_sha256"] = _sha256(tmp / WEIGHTS)
        write_json(tmp / META, meta)
    return path


def read_model_json(path: str | Path) -> dict[str, Any]:
    """The model.json of a model folder, checked to be a dlirl model file of this format version
    with a string ``kind`` and a valid feature schema (ModelFileError)."""
    path = Path(path)
    if not path.is_dir():
        raise ModelFileError(f"{path}: not a model folder (expected {META} and {WEIGHTS} inside)")
    meta_path = path / META
    if not meta_path.is_file():
        raise ModelFileError(f"{path}: missing {META}")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{meta_path}: corrupt model metadata ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ModelFileError(f"{meta_path}: not a dlirl model file (format {meta.get('format') if isinstance(meta, dict) else None!r})")
    version = meta.get("format_version")
    if version != FORMAT_VERSION or isinstance(version, bool):
        raise ModelFileError(f"{meta_path}: unsupported model format version {version!r}")
    if not isinstance(meta.get("kind"), str):
        raise ModelFileError(f"{meta_path}: 'kind' must be a string, got {meta.get('kind')!r}")
    model_schema(meta, path)
    return meta


def model_schema(meta: dict[str, Any], path: Path) -> FeatureSchema:
    """The feature schema of a model.json, checked: one of the schemas FeatureSchema.make builds,
    a decision rate in (0, 1000] Hz and a window of 1 to 64 frames (ModelFileError)."""
    d = meta.get("schema")
    where = f"{path / META}: schema"
    if not isinstance(d, dict):
        raise ModelFileError(f"{where} must be an object, got {type(d).__name__}")
    try:
        limits.number(d.get("decision_rate_hz"), "decision_rate_hz", 1e-3, 1000.0)
        limits.integer(d.get("window"), "window", 1, 64)
        schema = FeatureSchema.from_json(d)
    except (ConfigError, KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(f"{where}: {exc}") from None
    # any state compute_state builds (the named schemas, with or without the lane state or the
    # previous action), each column once
    cols = schema.columns
    unknown = [c for c in cols if c not in KNOWN_COLUMNS]
    if not cols or unknown or len(set(cols)) != len(cols):
        what = (f"unknown column {short_repr(unknown[0], 60)}" if unknown else
                "no columns" if not cols else "a column twice")
        raise ModelFileError(f"{where}: {what} (the state columns are those of "
                             "dlirl.features.schema.KNOWN_COLUMNS), got "
                             f"{short_repr(d.get('columns'), 60)}")
    return schema


def _read_weights(path: Path, meta: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The tensors of ``path``, verified: the sha256 recorded in model.json must be there and
    match, every tensor float32 and finite, every std (input, cumulant, action) > 0 and the
    residual std >= 0 (ModelFileError)."""
    wpath = path / WEIGHTS
    if not wpath.is_file():
        raise ModelFileError(f"{path}: missing {WEIGHTS}")
    want = meta.get("weights_sha256")
    if not isinstance(want, str) or not re.fullmatch(r"[0-9a-f]{64}", want):
        raise ModelFileError(f"{path / META}: 'weights_sha256' is missing or not a sha256 hex "
                             f"digest (got {short_repr(want, 60)}): the weights cannot be verified")
    if _sha256(wpath) != want:
        raise ModelFileError(f"{wpath}: corrupt weights (sha256 does not match {META})")
    try:
        tensors = load_file(str(wpath))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise ModelFileError(f"{wpath}: corrupt weights ({exc})") from None
    for name, t in tensors.items():
        if t.dtype != torch.float32:
            raise ModelFileError(f"{wpath}: tensor {name!r} has dtype {t.dtype}, expected float32")
        if not bool(torch.isfinite(t).all()):
            raise ModelFileError(f"{wpath}: tensor {name!r} holds NaN or infinite values")
        last = name.rsplit(".", 1)[-1]
        if last == "residual_std" and bool((t < 0).any()):
            raise ModelFileError(f"{wpath}: tensor {name!r} must be >= 0")
        if last != "residual_std" and last.endswith("std") and bool((t <= 0).any()):
            raise ModelFileError(f"{wpath}: tensor {name!r} (a standard deviation it divides by) "
                                 f"must be > 0")
    return tensors


def _fill(model: torch.nn.Module, tensors: dict[str, torch.Tensor], where: Path) -> None:
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0] if str(exc) else "mismatch"
        raise ModelFileError(f"{where}: weights do not fit the model's config ({first})") from None


def _provenance(meta: dict[str, Any]) -> dict[str, Any]:
    skip = {"format", "format_version", "kind", "package_version", "config", "schema",
            "input_statistics", "weights_sha256"}
    return {k: v for k, v in meta.items() if k not in skip}


def _load_torch(path: Path, meta: dict[str, Any], config_cls: Any, model_cls: Any) -> Any:
    """A torch model of ``model_cls`` built from the folder's config and filled with its
    weights. Everything is checked before the model is built (so a bad config allocates
    nothing): the config against dlirl.models.limits, the schema, the weights (_read_weights);
    then that the weights fit the config. ModelFileError otherwise."""
    try:
        if not isinstance(meta.get("config"), dict):
            raise TypeError(f"must be an object, got {short_repr(meta.get('config'), 60)}")
        config = config_cls.from_json(meta["config"])
    except (ConfigError, KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(f"{path / META}: bad config ({exc})") from None
    schema = model_schema(meta, path)
    tensors = _read_weights(path, meta)
    model = model_cls(schema, config)
    _fill(model, tensors, path)
    model.meta = _provenance(meta)
    return model.eval()


def _load_dlirl(path: Path, meta: dict[str, Any]) -> DlirlModel:
    model: DlirlModel = _load_torch(path, meta, DlirlConfig, DlirlModel)
    return model


def _load_localized(path: Path, meta: dict[str, Any]) -> LocalizedModel:
    model: LocalizedModel = _load_torch(path, meta, LocalizedConfig, LocalizedModel)
    return model


#: kind -> loader of the trained model object (with .save, .policy()).
MODEL_LOADERS: dict[str, Callable[[Path, dict[str, Any]], Any]] = {
    "dlirl": _load_dlirl,
    "localized": _load_localized,
}

#: kind -> loader of a Policy; register further kinds (e.g. "idm") here.
POLICY_LOADERS: dict[str, Callable[[Path, dict[str, Any]], Policy]] = {
    "dlirl": lambda p, m: DlirlPolicy(_load_dlirl(p, m)),
    "localized": lambda p, m: LocalizedPolicy(_load_localized(p, m)),
    "idm": lambda p, m: _load_idm(p, m),
}


def _load_idm(path: Path, meta: dict[str, Any]) -> Policy:
    from dlirl.models.idm import load_idm  # lazy: idm saves with this module's constants

    return load_idm(path, meta)


def _check_schema(meta: dict[str, Any], path: Path, schema: FeatureSchema | None) -> None:
    if schema is not None:
        model_schema(meta, path).check_compatible(schema, what=f"data (model {path})")


def load_model(path: str | Path, *, schema: FeatureSchema | None = None,
               kind: str | None = None) -> Any:
    """The trained model object in ``path`` (DlirlModel, LocalizedModel, ...).

    Raises ModelFileError for missing/corrupt/foreign files or a kind other than ``kind``, and
    SchemaError where ``schema`` is given and differs from the model's.
    """
    path = Path(path)
    meta = read_model_json(path)
    k = meta.get("kind")
    if kind is not None and k != kind:
        raise ModelFileError(f"{path}: a {k!r} model, expected a {kind!r} model")
    if k not in MODEL_LOADERS:
        raise ModelFileError(f"{path}: unknown model kind {k!r} (known: {sorted(MODEL_LOADERS)})")
    _check_schema(meta, path, schema)
    return MODEL_LOADERS[k](path, meta)


def load_policy(path: str | Path, *, schema: FeatureSchema | None = None) -> Policy:
    """A Policy from the model folder ``path``, dispatching on its kind through POLICY_LOADERS."""
    path = Path(path)
    meta = read_model_json(path)
    k = meta.get("kind")
    if k not in POLICY_LOADERS:
        raise ModelFileError(f"{path}: unknown model kind {k!r} (known: {sorted(POLICY_LOADERS)})")
    _check_schema(meta, path, schema)
    return POLICY_LOADERS[k](path, meta)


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
        h.update(arr.tobytes())
    return h.hexdigest()
