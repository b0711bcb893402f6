"""The paper's localized baseline: a single-layer LSTM regressing (ax, ay) from the 4-frame state."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from dlirl.features.schema import FeatureSchema
from dlirl.models import limits
from dlirl.models.format import TorchModelFile
from dlirl.models.policy import Observation
from dlirl.models.transform import check_states


@dataclass(frozen=True)
class LocalizedConfig:
    hidden: int = 64

    def __post_init__(self) -> None:
        limits.integer(self.hidden, "hidden", 1, limits.MAX_LAYER)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> LocalizedConfig:
        return cls(**d)


class LocalizedModel(TorchModelFile, nn.Module):
    """Input transform -> LSTM(hidden) -> Linear(2), predicting standardised actions.

    ``residual_std`` [2] (m/s²) is the training residual std per axis: the stochastic policy adds
    Gaussian noise of that size.
    """

    kind = "localized"
    config_class = LocalizedConfig
    config: LocalizedConfig
    residual_std: torch.Tensor

    def __init__(self, schema: FeatureSchema, config: LocalizedConfig | None = None, *,
                 input_mean: np.ndarray | None = None, input_std: np.ndarray | None = None,
                 action_mean: np.ndarray | None = None, action_std: np.ndarray | None = None) -> None:
        super().__init__(schema, config, input_mean=input_mean, input_std=input_std)
        self.lstm = nn.LSTM(self.transform.out_features, self.config.hidden, batch_first=True)
        self.head = nn.Linear(self.config.hidden, 2)
        self.action_mean, self.action_std = self.register_statistics("action", action_mean,
                                                                     action_std, 2)
        self.register_buffer("residual_std", torch.zeros(2))

    def forward_std(self, states: torch.Tensor) -> torch.Tensor:
        """Standardised action prediction [B, 2] from raw states [B, W, F]."""
        out, _ = self.lstm(self.transform(states))
        return self.head(out[:, -1])

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        """Predicted (ax, ay) [B, 2] in m/s²."""
        return self.forward_std(states) * self.action_std + self.action_mean

    def trainable_parameters(self) -> int:
        return int(sum(p.numel() for p in self.parameters() if p.requires_grad))

    def policy(self) -> LocalizedPolicy:
        """This model as a dlirl.models.policy.Policy."""
        return LocalizedPolicy(self)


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
            a = a + rng.standard_normal(a.shape).astype(np.float32) * self.model.residual_std.cpu().numpy()
        return a
