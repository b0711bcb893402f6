"""Model files: safetensors + JSON, schema checks, corrupt and foreign files, the kind registry."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dlirl import __version__
from dlirl.errors import ModelFileError, SchemaError
from dlirl.features.schema import FeatureSchema
from dlirl.models import checkpoint
from dlirl.models.checkpoint import load_model, load_policy, save_model
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.models.localized import LocalizedModel
from dlirl.models.policy import Observation

SCHEMA = FeatureSchema.make()


def _obs(n: int = 16, schema: FeatureSchema = SCHEMA) -> Observation:
    rng = np.random.default_rng(1)
    s = rng.normal(0, 1, (n, schema.window, schema.n_features)).astype(np.float32)
    s[..., 0] += 25
    nan = np.full((n, 8), np.nan, np.float32)
    return Observation(s, nan, nan.copy())


@pytest.fixture
def saved(tmp_path: Path) -> tuple[DlirlModel, Path]:
    torch.manual_seed(3)
    m = DlirlModel(SCHEMA, DlirlConfig(cumulants="state"), input_mean=np.arange(7, dtype=np.float32),
                   input_std=np.full(7, 2.0, np.float32))
    m.meta = {"culture": "germany", "fraction": 1.0, "samples_sha256": "ab" * 32,
              "n_samples": {"train": 10, "val": 2}}
    path = tmp_path / "model"
    m.save(path)
    return m, path


def test_round_trip_gives_the_same_actions_and_metadata(saved: tuple[DlirlModel, Path]) -> None:
    m, path = saved
    assert sorted(p.name for p in path.iterdir()) == ["model.json", "model.safetensors"]
    meta = json.loads((path / "model.json").read_text())
    assert meta["kind"] == "dlirl" and meta["package_version"] == __version__
    assert meta["schema"]["columns"] == list(SCHEMA.columns)
    assert meta["input_statistics"]["mean"] == list(range(7))
    assert meta["culture"] == "germany" and meta["config"]["cumulants"] == "state"
    pol = load_policy(path, schema=SCHEMA)
    o = _obs()
    np.testing.assert_array_equal(pol.act(o), m.policy().act(o))
    again = load_model(path)
    for k, v in m.state_dict().items():
        assert torch.equal(v, again.state_dict()[k]), k
    assert again.meta["culture"] == "germany"


def test_wrong_feature_schema_is_refused(saved: tuple[DlirlModel, Path]) -> None:
    _, path = saved
    with pytest.raises(SchemaError, match="columns"):
        load_policy(path, schema=FeatureSchema.make(lane_state=False))
    with pytest.raises(SchemaError, match="decision rate"):
        load_model(path, schema=FeatureSchema.make(decision_rate_hz=10.0))


def test_corrupt_weights(saved: tuple[DlirlModel, Path]) -> None:
    _, path = saved
    w = path / "model.safetensors"
    data = bytearray(w.read_bytes())
    data[-5] ^= 0xFF  # one flipped byte inside a tensor
    w.write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match="corrupt weights"):
        load_policy(path)
    w.write_bytes(b"garbage")
    with pytest.raises(ModelFileError, match="corrupt weights"):
        load_policy(path)


def test_a_removed_hash_is_refused_not_skipped(saved: tuple[DlirlModel, Path]) -> None:
    _, path = saved
    meta = json.loads((path / "model.json").read_text())
    del meta["weights_sha256"]
    (path / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match=r"'weights_sha256' is missing.*cannot be verified"):
        load_model(path)


def test_truncated_weights_with_a_matching_hash(saved: tuple[DlirlModel, Path]) -> None:
    _, path = saved
    w = path / "model.safetensors"
    w.write_bytes(w.read_bytes()[:100])
    meta = json.loads((path / "model.json").read_text())
    meta["weights_sha256"] = hashlib.sha256(w.read_bytes()).hexdigest()
    (path / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="corrupt weights"):
        load_model(path)


def test_missing_foreign_and_garbled_files(tmp_path: Path, saved: tuple[DlirlModel, Path]) -> None:
    _, path = saved
    with pytest.raises(ModelFileError, match="not a model folder"):
        load_policy(tmp_path / "nowhere")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "model.json").write_text(json.dumps({"format": "keras", "kind": "dlirl"}))
    with pytest.raises(ModelFileError, match="not a dlirl model file"):
        load_policy(foreign)
    (foreign / "model.json").write_text("{not json")
    with pytest.raises(ModelFileError, match="corrupt model metadata"):
        load_policy(foreign)
    (path / "model.safetensors").unlink()
    with pytest.raises(ModelFileError, match=r"missing model\.safetensors"):
        load_policy(path)


def test_unknown_or_unexpected_kind(saved: tuple[DlirlModel, Path]) -> None:
    _, path = saved
    with pytest.raises(ModelFileError, match="expected a 'localized' model"):
        load_model(path, kind="localized")
    meta = json.loads((path / "model.json").read_text())
    meta["kind"] = "alien"
    (path / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="unknown model kind 'alien'"):
        load_policy(path)


def test_weights_of_another_config_are_refused(saved: tuple[DlirlModel, Path]) -> None:
    _, path = saved
    meta = json.loads((path / "model.json").read_text())
    meta["config"]["encoder"] = "paper"  # saved with the default "small"
    (path / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="do not fit"):
        load_policy(path)


class ConstModel:
    """A kind registered from outside the package: acts with ones."""

    schema = SCHEMA

    @classmethod
    def load(cls, path: Path, meta: dict[str, object]) -> ConstModel:
        return cls()

    def policy(self) -> ConstModel:
        return self

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        return np.ones((obs.states.shape[0], 2), np.float32)


def test_registry_dispatches_on_kind(saved: tuple[DlirlModel, Path],
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    _, path = saved
    meta = json.loads((path / "model.json").read_text())
    meta["kind"] = "const"
    (path / "model.json").write_text(json.dumps(meta))
    monkeypatch.setitem(checkpoint.KINDS, "const", f"{__name__}:ConstModel")
    np.testing.assert_array_equal(load_policy(path).act(_obs(3)), np.ones((3, 2)))


def test_the_loader_imports_a_model_kind_on_first_use(saved: tuple[DlirlModel, Path]) -> None:
    """KINDS holds module:Class strings: importing the loader imports no model module, loading a
    dlirl model imports dlirl.models.dlirl alone."""
    _, path = saved
    code = ("import sys\nfrom dlirl.models.checkpoint import load_model\n"
            "kinds = ('dlirl.models.dlirl', 'dlirl.models.localized', 'dlirl.models.idm')\n"
            "print([m for m in kinds if m in sys.modules])\n"
            f"load_model({str(path)!r})\n"
            "print([m for m in kinds if m in sys.modules])\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True).stdout.splitlines()
    assert out == ["[]", "['dlirl.models.dlirl']"]


def test_a_failed_save_leaves_the_old_model(saved: tuple[DlirlModel, Path]) -> None:
    m, path = saved
    before = {p.name: p.read_bytes() for p in path.iterdir()}
    m.meta = {"bad": object()}  # not JSON: the write fails after the weights are written
    with pytest.raises(TypeError):
        save_model(m, path)
    assert {p.name: p.read_bytes() for p in path.iterdir()} == before
    assert sorted(p.name for p in path.parent.iterdir()) == ["model"]


def test_localized_round_trip_and_noise(tmp_path: Path) -> None:
    torch.manual_seed(0)
    m = LocalizedModel(SCHEMA, action_mean=np.array([0.1, 0.0]), action_std=np.array([1.0, 0.2]))
    m.residual_std.copy_(torch.tensor([0.5, 0.05]))
    m.save(tmp_path / "loc")
    pol = load_policy(tmp_path / "loc", schema=SCHEMA)
    o = _obs(4000)
    det = pol.act(o)
    np.testing.assert_array_equal(det, m.policy().act(o))
    noisy = pol.act(o, stochastic=True, rng=np.random.default_rng(0))
    np.testing.assert_allclose((noisy - det).std(axis=0), [0.5, 0.05], rtol=0.06)
