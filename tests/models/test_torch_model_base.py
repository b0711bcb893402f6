"""What every torch model kind gets from its base (dlirl.models.format.TorchModelFile): the
schema, the config or its default, the input transform, empty provenance, and its own
statistics as saved buffers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dlirl.features.schema import FeatureSchema
from dlirl.models.checkpoint import load_model
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.models.localized import LocalizedConfig, LocalizedModel

SCHEMA = FeatureSchema.make()  # 15 columns, 8 of them TTC: 7 standardised


@pytest.mark.parametrize(("cls", "config", "networks", "stats"), [
    (DlirlModel, DlirlConfig(), ("lon.", "lat."), ["phi_mean", "phi_std"]),
    (LocalizedModel, LocalizedConfig(), ("lstm.", "head."),
     ["action_mean", "action_std", "residual_std"]),
])
def test_each_kind_holds_the_shared_parts_and_saves_its_statistics(
        cls: type, config: object, networks: tuple[str, ...], stats: list[str]) -> None:
    m = cls(SCHEMA)
    assert m.schema == SCHEMA and m.config == config and m.meta == {}
    np.testing.assert_array_equal(m.transform.mean.numpy(), np.zeros(7, np.float32))
    np.testing.assert_array_equal(m.transform.std.numpy(), np.ones(7, np.float32))
    # the tensors of the model file besides the networks' weights, by name
    assert [k for k in m.state_dict() if not k.startswith(networks)] == [
        *stats, "transform.mean", "transform.std"]
    assert cls(SCHEMA, config).config is config


def test_statistics_default_to_zero_mean_and_unit_std() -> None:
    d, loc = DlirlModel(SCHEMA), LocalizedModel(SCHEMA)
    for t, want in ((d.phi_mean, np.zeros(12)), (d.phi_std, np.ones(12)),
                    (loc.action_mean, np.zeros(2)), (loc.action_std, np.ones(2))):
        assert t.dtype == torch.float32
        np.testing.assert_array_equal(t.numpy(), want)


def test_given_statistics_are_float32_copies(tmp_path: Path) -> None:
    mean, std = np.array([0.25, -1.5]), np.array([2.0, 0.5])  # float64
    m = LocalizedModel(SCHEMA, action_mean=mean, action_std=std)
    mean[0] = 99.0  # the caller's array is not the model's
    assert m.action_mean.dtype == torch.float32
    assert m.action_mean.tolist() == [0.25, -1.5] and m.action_std.tolist() == [2.0, 0.5]
    phi = np.arange(12.0)
    d = DlirlModel(SCHEMA, DlirlConfig(cumulants="state"), phi_mean=phi, phi_std=phi + 1)
    d.save(tmp_path / "d")
    back = load_model(tmp_path / "d")
    assert back.phi_mean.tolist() == list(range(12)) and back.phi_std.tolist() == list(range(1, 13))


def test_the_named_statistics_are_the_buffers_the_model_moves() -> None:
    # .to() replaces the buffers: the attribute must follow them, not keep the old tensor
    m = LocalizedModel(SCHEMA, action_std=np.array([1.0, 0.2])).to(torch.float64)
    assert m.action_std.dtype == torch.float64
    assert m.action_std is dict(m.named_buffers())["action_std"]
    d = DlirlModel(SCHEMA).to(torch.float64)
    assert d.phi_mean.dtype == d.phi_std.dtype == torch.float64
