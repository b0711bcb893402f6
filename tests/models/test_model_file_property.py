"""Property: model files with wrong types, non-finite and huge values in model.json or in the
tensors raise only DlirlError subclasses when loaded and used, and loading writes nothing."""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from safetensors.torch import load_file, save_file

from dlirl.errors import DlirlError
from dlirl.features.schema import FeatureSchema
from dlirl.models.checkpoint import load_model, load_policy
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.models.idm import IDMParams, IDMPolicy
from dlirl.models.localized import LocalizedModel
from dlirl.models.policy import Observation

SCHEMA = FeatureSchema.make()
KINDS = ("dlirl", "localized", "idm")


@pytest.fixture(scope="module")
def bases() -> Iterator[dict[str, Path]]:
    with tempfile.TemporaryDirectory() as tmp:
        torch.manual_seed(0)
        small = DlirlConfig(cumulants="state", fusion=8, action_embed=4,
                            lon_grid=DlirlConfig().lon_grid, lat_grid=DlirlConfig().lat_grid)
        DlirlModel(SCHEMA, small).save(Path(tmp) / "dlirl")
        LocalizedModel(SCHEMA).save(Path(tmp) / "localized")
        IDMPolicy(IDMParams(), SCHEMA, {"residual_std": [0.3, 0.1]}).save(Path(tmp) / "idm")
        yield {k: Path(tmp) / k for k in KINDS}


ODD = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([2e8, 200_000_000, 4097, -41, 0, 1, 1e308, -1e300, "abc", "", "0.9"]),
    st.integers(min_value=-(10**30), max_value=10**30), st.booleans(), st.none(),
    st.text(max_size=4), st.lists(st.integers(-3, 3), max_size=3),
    st.dictionaries(st.sampled_from(["low", "high", "n", "x"]), st.integers(-50, 50), max_size=3),
)
JSON_KEYS = {
    "dlirl": ["config.fusion", "config.action_embed", "config.gamma", "config.n_groups",
              "config.encoder", "config.cumulants", "config.lon_grid", "config.lat_grid.n",
              "config.lat_grid.low", "config.ce_weight", "config.itd_actions",
              "schema.window", "schema.decision_rate_hz", "schema.columns", "schema",
              "weights_sha256", "kind", "format_version", "config"],
    "localized": ["config.hidden", "config", "schema.window", "weights_sha256",
                  "format_version", "kind"],
    "idm": ["params.v0", "params.T", "params.s0", "params.a_max", "params.b", "params.k_p",
            "params.k_d", "params", "residual_std", "schema.columns", "schema.window", "kind"],
}
TENSOR_EDITS = ["nan", "inf", "huge", "zero", "negative", "int32", "float64", "shape", "drop",
                "extra", "scalar"]


def _set(doc: dict[str, Any], dotted: str, value: Any) -> None:
    *path, last = dotted.split(".")
    for k in path:
        if not isinstance(doc.get(k), dict):
            return
        doc = doc[k]
    doc[last] = value


def _edit_tensors(folder: Path, edit: str, pick: int, rehash: bool) -> None:
    w = folder / "model.safetensors"
    tensors = load_file(str(w))
    name = sorted(tensors)[pick % len(tensors)]
    t = tensors[name]
    if edit in ("nan", "inf", "huge", "zero", "negative"):
        t = t.clone()
        t.view(-1)[0] = {"nan": float("nan"), "inf": float("inf"), "huge": 3e38, "zero": 0.0,
                         "negative": -1.0}[edit]
    elif edit in ("int32", "float64"):
        t = t.to(getattr(torch, edit))
    elif edit == "shape":
        t = torch.zeros(t.numel() + 1)
    elif edit == "scalar":
        t = torch.tensor(1.0)
    if edit == "drop":
        del tensors[name]
    elif edit == "extra":
        tensors["alien"] = torch.zeros(2)
    else:
        tensors[name] = t.contiguous()
    save_file(tensors, str(w))
    if rehash:
        meta = json.loads((folder / "model.json").read_text())
        meta["weights_sha256"] = hashlib.sha256(w.read_bytes()).hexdigest()
        (folder / "model.json").write_text(json.dumps(meta))


def _use(folder: Path) -> None:
    """Load as a policy and as a model, and act once: only DlirlErrors may come out."""
    rng = np.random.default_rng(0)
    states = rng.normal(0, 1, (4, SCHEMA.window, SCHEMA.n_features)).astype(np.float32)
    states[..., 0] += 25.0
    gaps = np.full((4, 8), np.nan, np.float32)
    gaps[:, 0] = 20.0
    before = sorted((p.name, p.read_bytes()) for p in folder.iterdir())
    try:
        policy = load_policy(folder, schema=SCHEMA)
        if folder.name != "idm":
            load_model(folder)
        a = policy.act(Observation(states, gaps, np.zeros((4, 8), np.float32)), stochastic=True,
                       rng=np.random.default_rng(0))
        assert a.shape == (4, 2)
        event("loaded and acted")
    except DlirlError as exc:
        event(f"refused: {type(exc).__name__}")
    assert sorted((p.name, p.read_bytes()) for p in folder.iterdir()) == before
    assert [p.name for p in folder.parent.iterdir()] == [folder.name]


@settings(max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(KINDS), data=st.data())
def test_odd_model_json_raises_only_dlirl_errors(bases: dict[str, Path], kind: str,
                                                 data: st.DataObject) -> None:
    edits = data.draw(st.lists(st.tuples(st.sampled_from(JSON_KEYS[kind]), ODD), min_size=1,
                               max_size=3))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / kind
        shutil.copytree(bases[kind], folder)
        meta = json.loads((folder / "model.json").read_text())
        for key, value in edits:
            _set(meta, key, value)
        (folder / "model.json").write_text(json.dumps(meta))
        _use(folder)


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(KINDS[:2]), edit=st.sampled_from(TENSOR_EDITS),
       pick=st.integers(0, 50), rehash=st.booleans())
def test_odd_tensors_raise_only_dlirl_errors(bases: dict[str, Path], kind: str, edit: str,
                                             pick: int, rehash: bool) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / kind
        shutil.copytree(bases[kind], folder)
        _edit_tensors(folder, edit, pick, rehash)
        _use(folder)
