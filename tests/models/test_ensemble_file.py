"""The ensemble model kind (dlirl.models.ensemble): saved and loaded it acts bit for bit as
EnsemblePolicy of its members; missing, corrupt or mismatched members are refused at load;
members with the lane-change hazard share one hazard decision."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from dlirl.cli import main
from dlirl.errors import ConfigError, ModelFileError, SchemaError
from dlirl.features.schema import FeatureSchema
from dlirl.models.checkpoint import load_model, load_policy
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.models.ensemble import EnsembleModel, geometric_mean
from dlirl.models.lane_hazard import HazardLaneChanges
from dlirl.models.localized import LocalizedModel
from dlirl.models.policy import EnsemblePolicy, Observation

DRIVING = FeatureSchema.named("driving")


def _model(seed: int, schema: FeatureSchema = DRIVING, scale: float | None = None) -> DlirlModel:
    torch.manual_seed(seed)
    m = DlirlModel(schema, DlirlConfig(encoder="small", lane_change_scale=scale)).eval()
    m.meta = {"role": "archetype", "culture": "toy", "seed": seed}
    return m


def _obs(schema: FeatureSchema = DRIVING) -> Observation:
    """Three egos at 10, 20, 30 m/s, a leader 25 m ahead closing at 1 m/s."""
    states = np.zeros((3, schema.window, schema.n_features), np.float32)
    states[..., schema.index("vx")] = np.array([10.0, 20.0, 30.0], np.float32)[:, None]
    gaps = np.full((3, 8), np.nan, np.float32)
    closing = np.full((3, 8), np.nan, np.float32)
    gaps[:, 0], closing[:, 0] = 25.0, 1.0
    return Observation(states=states, gaps=gaps, closing_speeds=closing)


def test_a_saved_ensemble_acts_bit_for_bit_as_the_ensemble_of_its_members(tmp_path: Path) -> None:
    members = [_model(0), _model(1)]
    EnsembleModel(members, [0, 1]).save(tmp_path / "ens")
    loaded = load_model(tmp_path / "ens")
    assert loaded.kind == "ensemble" and loaded.seeds == (0, 1) and loaded.schema == DRIVING
    assert [m.kind for m in loaded.members] == ["dlirl", "dlirl"]
    obs = _obs()
    got = load_policy(tmp_path / "ens").act(obs)
    want = EnsemblePolicy([m.policy() for m in members]).act(obs)
    assert got.dtype == np.float32 and np.array_equal(got, want)
    a0, a1 = (m.policy().act(obs).astype(np.float64) for m in members)
    assert np.array_equal(got, ((a0 + a1) / 2).astype(np.float32))  # the mean, by hand
    assert not np.array_equal(a0, a1)  # two different members
    meta = json.loads((tmp_path / "ens" / "model.json").read_text())
    assert meta["kind"] == "ensemble" and meta["members"] == ["members/0", "members/1"]
    assert meta["seeds"] == [0, 1] and meta["member_kind"] == "dlirl"
    assert meta["culture"] == "toy" and "seed" not in meta  # what the members share only


def test_a_missing_or_corrupt_member_is_a_model_file_error_naming_it(tmp_path: Path) -> None:
    EnsembleModel([_model(0), _model(1)]).save(tmp_path / "ens")
    (tmp_path / "ens" / "members" / "1" / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(ModelFileError, match=r"members/1/model.safetensors: corrupt weights"):
        load_model(tmp_path / "ens")
    shutil.rmtree(tmp_path / "ens" / "members" / "1")
    with pytest.raises(ModelFileError, match=r"members/1: not a model folder"):
        load_model(tmp_path / "ens")


def test_a_missing_member_is_one_line_and_exit_code_2_from_the_cli(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    EnsembleModel([_model(0), _model(1)]).save(tmp_path / "ens")
    shutil.rmtree(tmp_path / "ens" / "members" / "0")
    assert main(["probe", str(tmp_path / "ens")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "members/0" in err and "not a model folder" in err


@pytest.mark.parametrize(("key", "value", "message"), [
    ("members", ["members/0", "../elsewhere"], r"members\[1\] must be 'members/1'"),
    ("members", [], "members must be a list of 1 to"),
    ("seeds", [0], "seeds must be a list of 2 seeds"),
    ("seeds", [0, -1], r"seeds\[1\] must be an integer"),
    ("member_kind", "idm", "member_kind must be one of"),
])
def test_a_bad_ensemble_model_json_names_the_key(tmp_path: Path, key: str, value: object,
                                                 message: str) -> None:
    EnsembleModel([_model(0), _model(1)]).save(tmp_path / "ens")
    path = tmp_path / "ens" / "model.json"
    meta = json.loads(path.read_text())
    meta[key] = value
    path.write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match=f"model.json: {message}"):
        load_model(tmp_path / "ens")


def test_members_of_another_schema_or_kind_are_refused(tmp_path: Path) -> None:
    other = FeatureSchema.named("car-following")
    with pytest.raises(SchemaError, match="member 1"):
        EnsembleModel([_model(0), _model(1, other)])
    with pytest.raises(ConfigError, match="of one kind"):
        EnsembleModel([_model(0), LocalizedModel(DRIVING)])
    EnsembleModel([_model(0), _model(1)]).save(tmp_path / "ens")
    _model(1, other).save(tmp_path / "ens" / "members" / "1")  # swapped in behind its back
    with pytest.raises(SchemaError, match="feature schema of the model does not match"):
        load_model(tmp_path / "ens")


def test_hazard_members_share_one_hazard_decision(tmp_path: Path) -> None:
    assert geometric_mean([0.5, 2.0]) == pytest.approx(1.0, rel=1e-15)
    members = [_model(0, scale=0.5), _model(1, scale=2.0)]
    EnsembleModel(members).save(tmp_path / "ens")
    pol = load_policy(tmp_path / "ens")
    assert isinstance(pol, HazardLaneChanges) and pol.scale == pytest.approx(1.0, rel=1e-15)
    assert isinstance(pol.inner, EnsemblePolicy)
    obs = _obs()
    # the same members without the hazard (the scale holds no tensor): the ensemble's π under
    # the one hazard decision of the geometric mean scale, the same draws
    plain = EnsemblePolicy([_model(0).policy(), _model(1).policy()])
    want = HazardLaneChanges(plain, scale=1.0).act(obs, rng=np.random.default_rng(5))
    assert np.array_equal(pol.act(obs, rng=np.random.default_rng(5)), want)
    # ax: the expected ax under the mean π, the mean of the members' expected ax (rounding)
    assert np.allclose(want[:, 0], plain.act(obs)[:, 0], rtol=0, atol=1e-6)
    with pytest.raises(ConfigError, match=r"members \[0\] draw their lane changes"):
        EnsembleModel([_model(0, scale=0.5), _model(1)])


def test_policy_to_moves_every_member_also_under_the_hazard(tmp_path: Path) -> None:
    from dlirl.torchdevice import policy_to

    meta = torch.device("meta")  # a device without a GPU: modules move there, nothing computes
    for scale in (None, 0.5):
        EnsembleModel([_model(0, scale=scale), _model(1, scale=scale)]).save(tmp_path / "ens")
        pol = policy_to(load_policy(tmp_path / "ens"), meta)
        members = (pol.inner if isinstance(pol, HazardLaneChanges) else pol).members
        assert len(members) == 2
        for p in members:
            assert p.device == meta and next(p.model.parameters()).device == meta
