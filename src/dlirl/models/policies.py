"""Policies (dlirl.models.policy.Policy) wrapping the trained models for the simulator."""

from __future__ import annotations

import numpy as np
import torch

from dlirl.errors import SchemaError
from dlirl.features.schema import FeatureSchema
from dlirl.models.dlirl import DlirlModel
from dlirl.models.localized import LocalizedModel
from dlirl.models.policy import Observation


def check_states(states: np.ndarray, schema: FeatureSchema) -> torch.Tensor:
    """States [B, W, F] as a float32 tensor, or SchemaError if W/F do not match ``schema``."""
    arr = np.asarray(states)
    want = (schema.window, schema.n_features)
    if arr.ndim != 3 or tuple(arr.shape[1:]) != want:
        raise SchemaError(f"policy expects states of shape [B, {want[0]}, {want[1]}] "
                          f"(columns {list(schema.columns)}), got {list(arr.shape)}")
    return torch.from_numpy(np.ascontiguousarray(arr, dtype=np.float32))


def sample_bins(probs: np.ndarray, values: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One grid value per row drawn from probs [B, A] (inverse CDF, vectorised)."""
    cdf = np.cumsum(probs, axis=1)
    u = rng.random((probs.shape[0], 1)) * cdf[:, -1:]
    idx = np.minimum((cdf < u).sum(axis=1), probs.shape[1] - 1)
    return values[idx]


class DlirlPolicy:
    """Acts with a DlirlModel: the expected action under π, or a sample from π (per axis)."""

    def __init__(self, model: DlirlModel, group: int | None = None) -> None:
        self.model = model.eval()
        self.schema = model.schema
        self.group = group
        self._lon = model.lon.grid.numpy().copy()
        self._lat = model.lat.grid.numpy().copy()

    def probs(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """π per axis ([B, A_lon], [B, A_lat]) as numpy."""
        x = check_states(obs.states, self.schema)
        with torch.inference_mode():
            p_lon, p_lat = self.model.policy_probs(x, self.group)
        return p_lon.numpy(), p_lat.numpy()

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        if not stochastic:
            x = check_states(obs.states, self.schema)
            with torch.inference_mode():
                return self.model.expected_action(x, self.group).numpy().astype(np.float32)
        rng = rng or np.random.default_rng()
        p_lon, p_lat = self.probs(obs)
        return np.stack([sample_bins(p_lon, self._lon, rng), sample_bins(p_lat, self._lat, rng)],
                        axis=1).astype(np.float32)


class LocalizedPolicy:
    """Acts with the localized LSTM; stochastic adds Gaussian noise of the training residual std."""

    def __init__(self, model: LocalizedModel) -> None:
        self.model = model.eval()
        self.schema = model.schema

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        x = check_states(obs.states, self.schema)
        with torch.inference_mode():
            a = self.model(x).numpy().astype(np.float32)
        if stochastic:
            rng = rng or np.random.default_rng()
            a = a + rng.standard_normal(a.shape).astype(np.float32) * self.model.residual_std.numpy()
        return a
