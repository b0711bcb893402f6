"""Verifying a model file at load: config bounds, the required sha256, the tensors, IDM
parameters and the schema are checked before anything is built (ModelFileError in-process,
one line and exit 2 through the CLI)."""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import torch
from safetensors.torch import load_file, save_file

from dlirl.cli import main
from dlirl.data.dataset import Dataset, DatasetMeta, RecordingMeta
from dlirl.errors import ConfigError, ModelFileError
from dlirl.features.schema import FeatureSchema
from dlirl.models.checkpoint import (
    load_model,
    load_policy,
    load_training_state,
    restore_optimizer,
    save_training_state,
)
from dlirl.models.dlirl import AxisGrid, DlirlConfig, DlirlModel
from dlirl.models.idm import IDMParams, IDMPolicy
from dlirl.models.localized import LocalizedModel

SCHEMA = FeatureSchema.make()


@pytest.fixture
def dlirl_dir(tmp_path: Path) -> Path:
    torch.manual_seed(0)
    DlirlModel(SCHEMA, DlirlConfig(cumulants="state")).save(tmp_path / "m")
    return tmp_path / "m"


@pytest.fixture
def localized_dir(tmp_path: Path) -> Path:
    torch.manual_seed(0)
    LocalizedModel(SCHEMA).save(tmp_path / "loc")
    return tmp_path / "loc"


@pytest.fixture
def idm_dir(tmp_path: Path) -> Path:
    IDMPolicy(IDMParams(k_p=0.2, k_d=0.5), SCHEMA, {"residual_std": [0.3, 0.1]}).save(
        tmp_path / "idm")
    return tmp_path / "idm"


def edit_json(path: Path, fn: Callable[[dict[str, Any]], None]) -> None:
    meta = json.loads((path / "model.json").read_text())
    fn(meta)
    (path / "model.json").write_text(json.dumps(meta))


def edit_tensors(path: Path, fn: Callable[[dict[str, torch.Tensor]], None]) -> None:
    """Change the weights and record their new sha256, as a careless editor would."""
    w = path / "model.safetensors"
    tensors = load_file(str(w))
    fn(tensors)
    save_file(tensors, str(w))
    edit_json(path, lambda m: m.update(weights_sha256=hashlib.sha256(w.read_bytes()).hexdigest()))


def _config(key: str, value: Any) -> Callable[[dict[str, Any]], None]:
    return lambda m: m["config"].__setitem__(key, value)


@pytest.mark.parametrize(("edit", "match"), [
    (_config("gamma", "abc"), r"bad config \(gamma must be a finite number in \[0, 1\), got 'abc'"),
    (_config("gamma", 1.0), r"gamma must be a finite number in \[0, 1\), got 1\.0"),
    (_config("action_embed", 16.5), r"action_embed must be an integer in \[1, 4096\], got 16\.5"),
    (_config("n_groups", 0), r"n_groups must be an integer in \[1, 1024\]"),
    (_config("ce_weight", float("nan")), r"ce_weight must be a finite number"),
    (_config("encoder", 3), r"encoder must be one of \['paper', 'small'\], not 3"),
    (_config("lon_grid", {"low": -5.0, "high": 3.0, "n": -41}),
     r"lon_grid: grid n must be an integer in \[2, 401\], got -41"),
    (_config("lat_grid", {"low": 1.5, "high": -1.5, "n": 31}),
     r"lat_grid: grid low must be below grid high"),
    (_config("lat_grid", [1, 2, 3]), r"bad config"),
    (_config("colour", "red"), r"bad config .*colour"),
    (lambda m: m.update(config="small"), r"bad config \(must be an object"),
])
def test_bad_configs_are_refused_naming_the_key(dlirl_dir: Path, edit: Any, match: str) -> None:
    edit_json(dlirl_dir, edit)
    with pytest.raises(ModelFileError, match=match) as exc:
        load_model(dlirl_dir)
    assert str(dlirl_dir / "model.json") in str(exc.value)


def test_a_huge_layer_is_refused_before_anything_is_built(dlirl_dir: Path) -> None:
    edit_json(dlirl_dir, _config("fusion", 200_000_000))  # 51 GB of weights if it were built
    start = time.perf_counter()
    with pytest.raises(ModelFileError, match=r"fusion must be an integer in \[1, 4096\], got "
                                             r"200000000"):
        load_policy(dlirl_dir)
    assert time.perf_counter() - start < 1.0


def test_localized_hidden_size_is_bounded(localized_dir: Path) -> None:
    edit_json(localized_dir, _config("hidden", 10**9))
    with pytest.raises(ModelFileError, match=r"hidden must be an integer in \[1, 4096\]"):
        load_policy(localized_dir)


def test_building_a_config_checks_the_same_bounds() -> None:
    with pytest.raises(ConfigError, match="fusion"):
        DlirlConfig(fusion=5000)
    with pytest.raises(ConfigError, match="grid n"):
        AxisGrid(-1.0, 1.0, 1)
    assert DlirlConfig(fusion=4096).fusion == 4096


@pytest.mark.parametrize(("edit", "match"), [
    (lambda t: t["lon.fuse_state.weight"].__setitem__((0, 0), float("nan")),
     r"tensor 'lon\.fuse_state\.weight' holds NaN or infinite values"),
    (lambda t: t.update({"lat.w": t["lat.w"].to(torch.int32)}),
     r"tensor 'lat\.w' has dtype torch\.int32, expected float32"),
    (lambda t: t["transform.std"].__setitem__(2, 0.0),
     r"tensor 'transform\.std' \(a standard deviation it divides by\) must be > 0"),
    (lambda t: t["phi_std"].__setitem__(0, -1.0), r"tensor 'phi_std'.*must be > 0"),
    (lambda t: t.update({"lon.w": torch.ones(3, 12)}), r"weights do not fit the model's config"),
])
def test_bad_tensors_are_refused(dlirl_dir: Path, edit: Any, match: str) -> None:
    edit_tensors(dlirl_dir, edit)
    with pytest.raises(ModelFileError, match=match):
        load_policy(dlirl_dir)


def test_localized_residual_std_may_be_zero_not_negative(localized_dir: Path) -> None:
    assert load_model(localized_dir).residual_std.tolist() == [0.0, 0.0]
    edit_tensors(localized_dir, lambda t: t["residual_std"].__setitem__(1, -0.5))
    with pytest.raises(ModelFileError, match=r"'residual_std' must be >= 0"):
        load_model(localized_dir)


@pytest.mark.parametrize("value", [None, "", "ab" * 31, "AB" * 32, 12])
def test_the_weights_hash_must_be_present(dlirl_dir: Path, value: Any) -> None:
    edit_json(dlirl_dir, lambda m: m.pop("weights_sha256") if value is None
              else m.update(weights_sha256=value))
    with pytest.raises(ModelFileError, match="'weights_sha256' is missing or not a sha256"):
        load_model(dlirl_dir)


@pytest.mark.parametrize(("edit", "match"), [
    (lambda m: m["params"].update(v0="30"), r"params\.v0 must be a finite number in \[1, 60\], "
                                            r"got '30'"),
    (lambda m: m["params"].update(T=-1.0), r"params\.T must be a finite number in \[0\.3, 4\]"),
    (lambda m: m["params"].update(k_p=float("inf")), r"params\.k_p must be a finite number"),
    (lambda m: m["params"].update(wheels=4), r"unknown IDM parameter 'wheels'"),
    (lambda m: m.update(params=[1, 2]), r"'params' must be an object"),
    (lambda m: m.update(residual_std=[0.3]), r"residual_std must be a list of 2 numbers"),
    (lambda m: m.update(residual_std=[0.3, -1]), r"residual_std must be a finite number"),
])
def test_bad_idm_parameters_are_refused(idm_dir: Path, edit: Any, match: str) -> None:
    assert load_policy(idm_dir).params == IDMParams(k_p=0.2, k_d=0.5)  # type: ignore[attr-defined]
    edit_json(idm_dir, edit)
    with pytest.raises(ModelFileError, match=match):
        load_policy(idm_dir)


def test_known_columns_that_the_weights_do_not_fit_are_refused(dlirl_dir: Path) -> None:
    edit_json(dlirl_dir, lambda m: m["schema"].update(columns=["vx", "vy"]))
    with pytest.raises(ModelFileError, match=r"weights do not fit the model's config"):
        load_policy(dlirl_dir)


@pytest.mark.parametrize(("edit", "match"), [
    (lambda m: m["schema"].update(window=-4), r"schema: window must be an integer in \[1, 64\]"),
    (lambda m: m["schema"].update(decision_rate_hz="5"), r"schema: decision_rate_hz must be"),
    (lambda m: m["schema"].update(columns=["vx", "warp"]), r"schema: unknown column 'warp'"),
    (lambda m: m["schema"].update(columns=["vx", "vx"]), r"schema: a column twice"),
    (lambda m: m["schema"].update(columns=[]), r"schema: no columns"),
    (lambda m: m.update(schema=None), r"schema must be an object"),
    (lambda m: m.update(kind=["dlirl"]), r"'kind' must be a string"),
    (lambda m: m.update(format_version=2), r"unsupported model format version 2"),
])
def test_bad_schema_kind_or_version(dlirl_dir: Path, idm_dir: Path, edit: Any,
                                    match: str) -> None:
    for path in (dlirl_dir, idm_dir):
        edit_json(path, edit)
        with pytest.raises(ModelFileError, match=match):
            load_policy(path)


def _dataset(path: Path) -> Path:
    f = np.arange(60)
    tracks = pd.DataFrame({
        "recording_id": "r", "track_id": 1, "frame": f, "t": f / 10.0, "x": 2.0 * f,
        "y": -1.75, "vx": 20.0, "vy": 0.0, "ax": 0.0, "ay": 0.0, "length": 4.5, "width": 1.8,
        "lane_id": 1, "vehicle_class": "car"})
    meta = DatasetMeta("test", "usa", {"r": RecordingMeta(10.0, (0.0, -3.5), 200.0)})
    return Dataset(tracks, meta).write(path)


@pytest.mark.parametrize(("edit", "words"), [
    (lambda p: edit_json(p, _config("fusion", 200_000_000)), ["model.json", "fusion"]),
    (lambda p: edit_json(p, lambda m: m.pop("weights_sha256")), ["weights_sha256"]),
    (lambda p: edit_tensors(p, lambda t: t["transform.std"].zero_()), ["'transform.std'"]),
])
def test_the_cli_refuses_in_one_line(tmp_path: Path, dlirl_dir: Path,
                                     capsys: pytest.CaptureFixture[str], edit: Any,
                                     words: list[str]) -> None:
    data = _dataset(tmp_path / "data")
    edit(dlirl_dir)
    out = tmp_path / "roll"
    code = main(["simulate", str(dlirl_dir), str(data), "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith("dlirl: error: "), err
    assert all(w in err for w in words), err
    assert not out.exists()


def test_training_checkpoints_are_checked_at_resume(tmp_path: Path) -> None:
    rng_before = torch.get_rng_state()
    save_training_state(tmp_path / "ckpt", {"model.w": torch.ones(3)}, {"epoch": 2})
    tensors, info = load_training_state(tmp_path / "ckpt")
    assert info["epoch"] == 2 and tensors["model.w"].tolist() == [1.0, 1.0, 1.0]
    assert torch.equal(torch.get_rng_state(), rng_before)
    state = tmp_path / "ckpt" / "state.safetensors"
    save_file({"model.w": torch.tensor([1.0, float("nan")]), "rng.torch": rng_before}, str(state))
    with pytest.raises(ModelFileError, match=r"tensor 'model\.w' holds NaN"):
        load_training_state(tmp_path / "ckpt")
    save_file({"rng.torch": torch.zeros(3)}, str(state))
    with pytest.raises(ModelFileError, match="corrupt random-number state"):
        load_training_state(tmp_path / "ckpt")
    (tmp_path / "ckpt" / "state.json").write_text("[1, 2]")
    with pytest.raises(ModelFileError, match="not a dlirl training checkpoint"):
        load_training_state(tmp_path / "ckpt")
    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(2))])
    with pytest.raises(ModelFileError, match="optimizer state does not fit"):
        restore_optimizer(opt, {"optim.x.step": torch.ones(1)}, {"param_groups": []})
