"""The paper's localized baseline: a single-layer LSTM regressing (ax, ay) from the 4-frame state;
optionally the residual on an IDM prior (dlirl.models.idm_residual)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Self

import numpy as np
import torch
from torch import nn

from dlirl.errors import ConfigError, ModelFileError
from dlirl.features.schema import FeatureSchema
from dlirl.models import limits
from dlirl.models.format import META, TorchModelFile, model_schema
from dlirl.models.idm_residual import PRIORS, IDMPrior, check_params, check_prior_schema
from dlirl.models.policy import Observation
from dlirl.models.transform import check_states


@dataclass(frozen=True)
class LocalizedConfig:
    """``prior``: "none" (the paper's LSTM) or "idm": ax = IDM(gap, v, dv; ``idm``) + the
    LSTM's output, the IDM parameters fixed (dlirl.models.idm_residual)."""

    hidden: int = 64
    prior: str = "none"
    idm: dict[str, float] | None = None

    def __post_init__(self) -> None:
        limits.integer(self.hidden, "hidden", 1, limits.MAX_LAYER)
        limits.choice(self.prior, "prior", PRIORS)
        if self.prior == "idm":
            object.__setattr__(self, "idm", check_params(self.idm))
        elif self.idm is not None:
            raise ConfigError(f"idm must be null without the IDM prior (prior {self.prior!r})")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> LocalizedConfig:
        return cls(**d)


class LocalizedModel(TorchModelFile, nn.Module):
    """Input transform -> LSTM(hidden) -> Linear(2), predicting standardised actions, or with
    the IDM prior standardised residuals on it (``prior_action``).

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
        # no tensors: the IDM parameters live in the config (model.json)
        self.prior = IDMPrior(schema, self.config.idm) if self.config.prior == "idm" else None

    def forward_std(self, states: torch.Tensor) -> torch.Tensor:
        """Standardised action prediction [B, 2] from raw states [B, W, F]."""
        out, _ = self.lstm(self.transform(states))
        return self.head(out[:, -1])

    def prior_action(self, states: torch.Tensor) -> torch.Tensor:
        """The prior's (ax, ay) [B, 2] in m/s² (ay 0; all 0 without a prior)."""
        zero = states.new_zeros(len(states))
        ax = self.prior(states) if self.prior is not None else zero
        return torch.stack([ax, zero], dim=1)

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        """Predicted (ax, ay) [B, 2] in m/s²."""
        out = self.forward_std(states) * self.action_std + self.action_mean
        return out + self.prior_action(states) if self.prior is not None else out

    @classmethod
    def load(cls, path: Path, meta: dict[str, Any]) -> Self:
        """The localized model in the folder ``path`` (TorchModelFile.load); an IDM prior on a
        schema without the front gap is a ModelFileError naming model.json."""
        config = meta.get("config")
        if isinstance(config, dict) and config.get("prior") == "idm":
            try:
                check_prior_schema("idm", model_schema(meta, path))
            except ConfigError as exc:
                raise ModelFileError(f"{path / META}: {exc}") from None
        model: Self = super().load(path, meta)
        return model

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
