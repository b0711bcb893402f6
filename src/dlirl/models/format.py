"""The model-file format, shared by every model kind: a MODEL is a folder with model.json (a
header, the config, the feature schema, provenance) and, for torch models, model.safetensors.

A leaf module: it imports no model class, so each model module writes and reads its own files
through it, and dlirl.models.checkpoint loads any kind through its registry without a cycle
(docs/models.md, "Model files"). No pickle anywhere.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Any, ClassVar, Self

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from dlirl import __version__
from dlirl.errors import ConfigError, DataFormatError, ModelFileError, short_repr
from dlirl.features.schema import KNOWN_COLUMNS, FeatureSchema
from dlirl.io import atomic_dir, read_json, write_json
from dlirl.models import limits
from dlirl.models.transform import InputTransform

FORMAT = "dlirl-model"
FORMAT_VERSION = 1
WEIGHTS = "model.safetensors"
META = "model.json"
#: The keys of model.json that the format owns; every other key is the model's provenance.
FORMAT_KEYS = ("format", "format_version", "kind", "package_version", "config", "params",
               "schema", "input_statistics", "weights_sha256")


def header(kind: str) -> dict[str, Any]:
    """The first keys of every model.json: the format, its version, the kind, the package."""
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": kind,
            "package_version": __version__}


def provenance(meta: dict[str, Any]) -> dict[str, Any]:
    """The keys of a model.json that are not the format's (training history, data hashes...)."""
    return {k: v for k, v in meta.items() if k not in FORMAT_KEYS}


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_model_json(path: str | Path, meta: dict[str, Any]) -> Path:
    """Write a model folder holding model.json alone (a model without tensors), atomically."""
    path = Path(path)
    with atomic_dir(path) as tmp:
        write_json(tmp / META, meta)
    return path


def save_model(model: Any, path: str | Path) -> Path:
    """Write the torch model ``model`` (with .kind, .config, .schema, .transform, .meta) to the
    folder ``path``, replacing it atomically; returns the path."""
    path = Path(path)
    meta: dict[str, Any] = {
        **header(model.kind),
        "config": model.config.to_json(),
        "schema": model.schema.to_json(),
        "input_statistics": {
            "columns": [c for c in model.schema.columns if not c.startswith("ttc_")],
            "mean": model.transform.mean.tolist(),
            "std": model.transform.std.tolist(),
        },
        **model.meta,
    }
    tensors = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    with atomic_dir(path) as tmp:
        save_file(tensors, str(tmp / WEIGHTS))
        meta["weights_sha256"] = sha256(tmp / WEIGHTS)
        write_json(tmp / META, meta)
    return path


class TorchModelFile(nn.Module):
    """The base of a torch model kind: what every kind holds (schema, config, the input
    transform, provenance ``meta``) and its ``save`` and ``load`` through this format. The kind
    sets ``kind`` and ``config_class`` (a config with ``from_json`` / ``to_json``)."""

    kind: ClassVar[str]
    config_class: ClassVar[Any]

    def __init__(self, schema: FeatureSchema, config: Any = None, *,
                 input_mean: np.ndarray | None = None, input_std: np.ndarray | None = None) -> None:
        super().__init__()
        self.schema = schema
        self.config = config or self.config_class()
        self.transform = InputTransform(schema, input_mean, input_std)
        self.meta: dict[str, Any] = {}

    def register_statistics(self, prefix: str, mean: np.ndarray | None, std: np.ndarray | None,
                            n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Buffers ``<prefix>_mean`` and ``<prefix>_std`` [n], float32 (0 and 1 where None),
        saved with the weights as the input statistics are; returned, for the kind to name them
        (``self.phi_mean, self.phi_std = ...``)."""
        out = []
        for part, value, default in (("mean", mean, 0.0), ("std", std, 1.0)):
            a = np.full(n, default, np.float32) if value is None else np.asarray(value, np.float32)
            out.append(torch.from_numpy(a.copy()))
            self.register_buffer(f"{prefix}_{part}", out[-1])
        return out[0], out[1]

    def save(self, path: str | Path) -> None:
        """Write the model folder (model.safetensors + model.json) atomically."""
        save_model(self, path)

    @classmethod
    def load(cls, path: Path, meta: dict[str, Any]) -> Self:
        """The model of this kind in the folder ``path`` (dlirl.models.checkpoint's registry)."""
        model: Self = load_torch(path, meta, cls.config_class, cls)
        return model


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
        meta = read_json(meta_path, what=META)
    except DataFormatError as exc:
        why = str(exc).removeprefix(f"{meta_path}: ")
        raise ModelFileError(f"{meta_path}: corrupt model metadata ({why})") from None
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


def read_weights(path: Path, meta: dict[str, Any]) -> dict[str, torch.Tensor]:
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
    if sha256(wpath) != want:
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


def load_torch(path: Path, meta: dict[str, Any], config_cls: Any, model_cls: Any) -> Any:
    """A torch model of ``model_cls`` built from the folder's config and filled with its
    weights. Everything is checked before the model is built (so a bad config allocates
    nothing): the config against dlirl.models.limits, the schema, the weights (read_weights);
    then that the weights fit the config. ModelFileError otherwise."""
    try:
        if not isinstance(meta.get("config"), dict):
            raise TypeError(f"must be an object, got {short_repr(meta.get('config'), 60)}")
        config = config_cls.from_json(meta["config"])
    except (ConfigError, KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(f"{path / META}: bad config ({exc})") from None
    schema = model_schema(meta, path)
    tensors = read_weights(path, meta)
    model = model_cls(schema, config)
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0] if str(exc) else "mismatch"
        raise ModelFileError(f"{path}: weights do not fit the model's config ({first})") from None
    model.meta = provenance(meta)
    return model.eval()
