"""The policies of the trained models, each beside its model (dlirl.models.dlirl,
dlirl.models.localized, dlirl.models.idm); kept here as one import for users."""

from dlirl.models.dlirl import DlirlPolicy, sample_bins
from dlirl.models.idm import IDMPolicy
from dlirl.models.localized import LocalizedPolicy
from dlirl.models.transform import check_states

<<<<<<< HEAD
__all__ = ["DlirlPolicy", "IDMPolicy", "LocalizedPolicy", "check_states", "sample_bins"]
=======
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from dlirl.errors import SchemaError
from dlirl.features.schema import FeatureSchema
from dlirl.models.dlirl import AxisNetwork, DlirlModel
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


_AXIS_POOL: ThreadPoolExecutor | None = None


def _axis_pool() -> ThreadPoolExecutor:
    """One helper thread per process: the lateral network runs beside the longitudinal one
    (torch ops release the GIL, so the two axes use both cores: ~1.5x more decisions/s)."""
    global _AXIS_POOL
    if _AXIS_POOL is None:
        _AXIS_POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dlirl-axis")
    return _AXIS_POOL


def _axis_probs(net: AxisNetwork, x: torch.Tensor, group: int | None) -> torch.Tensor:
    """π(a|s) [B, A] of one axis network from transformed inputs."""
    with torch.inference_mode():  # thread-local: set in the thread that runs the ops
        return torch.softmax(net.q_grid(net.hidden(net.encoder(x)), group), dim=-1)


class DlirlPolicy:
    """Acts with a DlirlModel: the expected action under π, or a sample from π (per axis)."""

    def __init__(self, model: DlirlModel, group: int | None = None) -> None:
        self.model = model.eval()
        self.schema = model.schema
        self.group = group
        self.device = torch.device("cpu")  # dlirl.torchdevice.policy_to moves it
        self._lon = model.lon.grid.numpy().copy()
        self._lat = model.lat.grid.numpy().copy()

    def _probs(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        x = check_states(obs.states, self.schema).to(self.device)
        with torch.inference_mode():
            x = self.model.transform(x)
        g = 0 if self.model.config.n_groups == 1 and self.group is None else self.group
        lat = _axis_pool().submit(_axis_probs, self.model.lat, x, g)
        lon = _axis_probs(self.model.lon, x, g)
        return lon.cpu(), lat.result().cpu()

    def probs(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """π per axis ([B, A_lon], [B, A_lat]) as numpy."""
        p_lon, p_lat = self._probs(obs)
        return p_lon.numpy(), p_lat.numpy()

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        p_lon, p_lat = self._probs(obs)
        if not stochastic:  # the expected action under π, per axis
            with torch.inference_mode():
                a = torch.stack([p_lon @ self.model.lon.grid.cpu(),
                                 p_lat @ self.model.lat.grid.cpu()], dim=-1)
            return a.numpy().astype(np.float32)
        rng = rng or np.random.default_rng()
        return np.stack([sample_bins(p_lon.numpy(), self._lon, rng),
                         sample_bins(p_lat.numpy(), self._lat, rng)], axis=1).astype(np.float32)


class LocalizedPolicy:
    """Acts with the localized LSTM; stochastic adds Gaussian noise of the training residual std."""

    def __init__(self, model: LocalizedModel) -> None:
        self.model = model.eval()
        self.schema = model.schema
        self.device = torch.device("cpu")  # dlirl.torchdevice.policy_to moves it

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        x = check_states(obs.states, self.schema).to(self.device)
        with torch.inference_mode():
            a = self.model(x).cpu().numpy().astype(np.float32)
        if stochastic:
            rng = rng or np.random.default_rng()
            a = a + (rng.standard_normal(a.shape).astype(np.float32)
                     * self.model.residual_std.cpu().numpy())
        return a
>>>>>>> h12
