"""The DLIRL successor-feature model (after PsiPhi-learning): one network per action axis.

Per axis: input transform -> recurrent encoder over the 4 frames (the paper's RNN(32) ->
LSTM(64) -> LSTM(64) -> GRU(64) as the authors, or one GRU(64), the faster default) -> fusion of the state code with an embedding of
every action of the axis grid (batched: [B, A, M], no loop over actions) -> Ψ(s, a) ∈ R^12 and,
in the ``learned`` cumulant mode, Φ(s, a) ∈ R^12. Q = Ψ·w with w ∈ R^12 (one per driver group),
π(a|s) = softmax_a Q. In the ``rollout`` and ``idm`` modes Ψ is not learned but computed from
the raw state, by a short rollout of the ego dynamics (dlirl.models.rollout) or as the action
times the IDM's terms (dlirl.models.idm_cumulants): the encoders are not used.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import Any, TypeVar

import numpy as np
import torch
from torch import nn

from dlirl.errors import ConfigError
from dlirl.features.schema import FeatureSchema
from dlirl.models import limits
from dlirl.models.cumulants import N_CUMULANTS
from dlirl.models.format import TorchModelFile
from dlirl.models.idm_cumulants import check_idm_schema, idm_grids
from dlirl.models.idm_cumulants import derived_quantities as idm_derived
from dlirl.models.lane_hazard import check_scale, hazard_lateral, lane_state, require_vy
from dlirl.models.policy import Observation
from dlirl.models.rollout import check_rollout_schema, rollout_grids, rollout_steps
from dlirl.models.rollout import derived_quantities as rollout_derived
from dlirl.models.transform import check_states

#: The authors' encoder ("paper") and the faster default ("small"), both measured in BENCHMARKS.md.
ENCODERS: dict[str, tuple[tuple[str, int], ...]] = {
    "paper": (("rnn", 32), ("lstm", 64), ("lstm", 64), ("gru", 64)),
    "small": (("gru", 64),),
}
AXES = ("lon", "lat")
#: The cumulant modes (DlirlConfig.cumulants), and those whose Ψ is computed, not learned.
CUMULANT_MODES = ("learned", "state", "rollout", "idm")
COMPUTED_MODES = ("rollout", "idm")


@dataclass(frozen=True)
class AxisGrid:
    """A discretised action axis: ``n`` values evenly spaced in [low, high] (m/s²)."""

    low: float
    high: float
    n: int

    def __post_init__(self) -> None:
        a = limits.MAX_ACCELERATION
        limits.number(self.low, "grid low", -a, a)
        limits.number(self.high, "grid high", -a, a)
        limits.integer(self.n, "grid n", 2, limits.MAX_GRID)
        if not self.low < self.high:
            raise ConfigError(f"grid low must be below grid high, got [{self.low}, {self.high}]")

    def values(self) -> np.ndarray:
        return np.linspace(self.low, self.high, self.n, dtype=np.float32)


def check_computed_schema(cumulants: str, schema: FeatureSchema) -> None:
    """ConfigError naming the state columns a computed cumulant mode needs that ``schema``
    lacks (nothing for the learned and state modes)."""
    if cumulants == "rollout":
        check_rollout_schema(schema)
    if cumulants == "idm":
        check_idm_schema(schema)


@dataclass(frozen=True)
class DlirlConfig:
    """Everything that defines the networks and the losses; saved in model.json."""

    # "learned" (Φ head, w = 1 on the source) | "state" | "rollout" (Ψ computed by a rollout
    # of the ego dynamics, dlirl.models.rollout) | "idm" (Ψ = the action times the IDM's
    # terms, dlirl.models.idm_cumulants); in the last two only w is fitted
    cumulants: str = "learned"
    # a key of ENCODERS; "small" by default: the paper's stack misses the speed targets on 2 cores
    # (7,300 vs 14,300 training samples/s, BENCHMARKS.md)
    encoder: str = "small"
    action_embed: int = 16
    fusion: int = 64
    lon_grid: AxisGrid = field(default_factory=lambda: AxisGrid(-5.0, 3.0, 41))
    lat_grid: AxisGrid = field(default_factory=lambda: AxisGrid(-1.5, 1.5, 31))
    gamma: float = 0.9
    n_groups: int = 1
    ce_weight: float = 1.0
    mse_weight: float = 1.0
    itd_weight: float = 1.0
    # state mode: inverse TD only at the recorded action ("recorded", PsiPhi), or at every action
    # of the grid with counterfactual cumulants ("grid", experimental: fits the source worse)
    itd_actions: str = "recorded"
    # the lateral decision of DlirlPolicy's deterministic act: None = the expected ay, a number
    # c = lane-change starts drawn with the hazard q / (q + c·(1 - q)) (dlirl.models.lane_hazard;
    # train_archetype(lane_changes="hazard") fits c to the source's logged starts)
    lane_change_scale: float | None = None
    # rollout mode: the lookahead (s) over which the action is held (dlirl.models.rollout)
    rollout_horizon: float = 3.0

    def __post_init__(self) -> None:
        """Every field against dlirl.models.limits (ConfigError naming the key)."""
        limits.choice(self.cumulants, "cumulants", CUMULANT_MODES)
        limits.number(self.rollout_horizon, "rollout_horizon", 1e-3, 60.0)
        limits.choice(self.encoder, "encoder", tuple(ENCODERS))
        limits.choice(self.itd_actions, "itd_actions", ("grid", "recorded"))
        limits.integer(self.action_embed, "action_embed", 1, limits.MAX_LAYER)
        limits.integer(self.fusion, "fusion", 1, limits.MAX_LAYER)
        limits.integer(self.n_groups, "n_groups", 1, limits.MAX_GROUPS)
        limits.number(self.gamma, "gamma", 0.0, 1.0, below_high=True)
        for key in ("ce_weight", "mse_weight", "itd_weight"):
            limits.number(getattr(self, key), key, 0.0, limits.MAX_LOSS_WEIGHT)
        if self.lane_change_scale is not None:
            check_scale(self.lane_change_scale, "lane_change_scale")
        for key in ("lon_grid", "lat_grid"):
            if not isinstance(getattr(self, key), AxisGrid):
                raise ConfigError(f"{key} must be an AxisGrid, got {type(getattr(self, key))}")

    def grid(self, axis: str) -> AxisGrid:
        return self.lon_grid if axis == "lon" else self.lat_grid

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> DlirlConfig:
        """The config of a model.json; ConfigError naming the key (TypeError/KeyError where keys
        are unknown or a grid is not an object)."""
        d = dict(d)
        for key in ("lon_grid", "lat_grid"):
            try:
                d[key] = AxisGrid(**d[key])
            except ConfigError as exc:
                raise ConfigError(f"{key}: {exc}") from None
        return cls(**d)


class Encoder(nn.Module):
    """A stack of single-layer recurrent modules; returns the last step's hidden state."""

    def __init__(self, in_features: int, spec: tuple[tuple[str, int], ...]) -> None:
        super().__init__()
        kinds = {"rnn": nn.RNN, "lstm": nn.LSTM, "gru": nn.GRU}
        layers = []
        size = in_features
        for kind, hidden in spec:
            layers.append(kinds[kind](size, hidden))
            size = hidden
        self.layers = nn.ModuleList(layers)
        self.out_features = size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Last hidden state [B, H] of batch-first inputs [B, W, D]."""
        # time-first between the layers: one transpose, not two per layer (batch_first)
        x = x.transpose(0, 1)
        for layer in self.layers:
            x, _ = layer(x)
        return x[-1]


class AxisNetwork(nn.Module):
    """Ψ (and Φ) over one action axis; w [n_groups, 12]."""

    grid: torch.Tensor
    grid_norm: torch.Tensor

    def __init__(self, in_features: int, config: DlirlConfig, grid: AxisGrid) -> None:
        super().__init__()
        values = torch.from_numpy(grid.values())
        centre, half = (grid.high + grid.low) / 2, max((grid.high - grid.low) / 2, 1e-6)
        self.register_buffer("grid", values)
        self.register_buffer("grid_norm", ((values - centre) / half)[:, None])
        self.encoder = Encoder(in_features, ENCODERS[config.encoder])
        self.action_embed = nn.Sequential(nn.Linear(1, config.action_embed), nn.Tanh())
        # fusion layer 1 split into a state part and an action part, so that [B, A, M] is one
        # broadcast add instead of concatenating the state code A times.
        self.fuse_state = nn.Linear(self.encoder.out_features, config.fusion)
        self.fuse_action = nn.Linear(config.action_embed, config.fusion, bias=False)
        self.psi_head = nn.Linear(config.fusion, N_CUMULANTS)
        self.phi_head = nn.Linear(config.fusion, N_CUMULANTS) if config.cumulants == "learned" else None
        self.w = nn.Parameter(torch.ones(config.n_groups, N_CUMULANTS))

    def hidden(self, code: torch.Tensor, action_idx: torch.Tensor | None = None) -> torch.Tensor:
        """Fusion hidden [B, A, M] over the whole grid, or [B, M] at ``action_idx`` [B]."""
        emb = self.action_embed(self.grid_norm)  # [A, E]
        s = self.fuse_state(code)
        if action_idx is None:
            # in-place relu: the [B, A, M] tensor is the largest one; one allocation, not two
            return (s[:, None, :] + self.fuse_action(emb)[None, :, :]).relu_()
        return (s + self.fuse_action(emb)[action_idx]).relu_()

    def psi_grid(self, x: torch.Tensor) -> torch.Tensor:
        """Ψ(s, a) [B, A, 12] for every action of the grid, from transformed inputs [B, W, D]."""
        return self.psi_head(self.hidden(self.encoder(x)))

    def q_grid(self, hidden: torch.Tensor, group: int | torch.Tensor | None) -> torch.Tensor:
        """Q [B, A] = Ψ·w straight from the fusion hidden [B, A, M]: w is folded into the Ψ head
        (Q = h·(Wᵀw) + b·w), which skips the [B, A, 12] tensor (12x less work in that layer)."""
        weight, bias = self.psi_head.weight, self.psi_head.bias  # [12, M], [12]
        flat = hidden.reshape(-1, hidden.shape[-1])  # 2-D matmuls: the batched 3-D ones are slower
        if isinstance(group, int):
            w = self.w[group]
            return (flat @ (weight.t() @ w[:, None])).view(hidden.shape[:-1]) + bias @ w
        if group is None:  # GPI over every group
            q = (flat @ (weight.t() @ self.w.t())).view(*hidden.shape[:-1], -1) + self.w @ bias
            return q.amax(dim=-1)
        wk = self.w[group]  # [B, 12]: one w per sample
        return torch.einsum("bam,bm->ba", hidden, wk @ weight) + (wk @ bias)[:, None]

    def q_values(self, psi: torch.Tensor, group: int | torch.Tensor | None) -> torch.Tensor:
        """Q [B, A] = Ψ·w: for one group, per-sample groups [B], or GPI (max over groups) if None."""
        if group is None:
            return torch.einsum("bak,gk->bag", psi, self.w).amax(dim=-1)
        if isinstance(group, int):  # a 2-D matmul: [B, A, 12] @ [12] backpropagates ~10x slower
            return (psi.reshape(-1, psi.shape[-1]) @ self.w[group]).view(psi.shape[:-1])
        return torch.einsum("bak,bk->ba", psi, self.w[group])

    def bin_index(self, actions: torch.Tensor) -> torch.Tensor:
        """Nearest grid bin [B] of continuous actions [B]."""
        g = self.grid
        step = (g[-1] - g[0]) / max(len(g) - 1, 1)
        return torch.round((actions - g[0]) / step).clamp(0, len(g) - 1).long()

    def two_hot_parts(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Two-hot label of continuous actions [B] as (lower bin, upper bin, weight of upper)."""
        g = self.grid
        n = len(g)
        step = (g[-1] - g[0]) / max(n - 1, 1)
        pos = ((actions - g[0]) / step).clamp(0, n - 1)
        lo = pos.floor().long().clamp(max=n - 1)
        hi = (lo + 1).clamp(max=n - 1)
        return lo, hi, pos - lo.to(pos.dtype)

    def two_hot(self, actions: torch.Tensor) -> torch.Tensor:
        """Label distribution [B, A]: the weight split between the two bins around each action."""
        lo, hi, frac = self.two_hot_parts(actions)
        out = torch.zeros(actions.shape[0], len(self.grid), dtype=actions.dtype, device=actions.device)
        out.scatter_add_(1, lo[:, None], (1 - frac)[:, None])
        out.scatter_add_(1, hi[:, None], frac[:, None])
        return out


class DlirlModel(TorchModelFile, nn.Module):
    """Both axis networks, the input transform, and (state mode) the cumulant statistics.

    ``meta`` holds the provenance written to model.json (culture, fraction, sample counts, hash of
    the training samples, training history, trainable parameters).
    """

    kind = "dlirl"
    config_class = DlirlConfig
    config: DlirlConfig

    def __init__(self, schema: FeatureSchema, config: DlirlConfig | None = None, *,
                 input_mean: np.ndarray | None = None, input_std: np.ndarray | None = None,
                 phi_mean: np.ndarray | None = None, phi_std: np.ndarray | None = None) -> None:
        super().__init__(schema, config, input_mean=input_mean, input_std=input_std)
        self.lon = AxisNetwork(self.transform.out_features, self.config, self.config.lon_grid)
        self.lat = AxisNetwork(self.transform.out_features, self.config, self.config.lat_grid)
        self.phi_mean, self.phi_std = self.register_statistics("phi", phi_mean, phi_std,
                                                               N_CUMULANTS)
        check_computed_schema(self.config.cumulants, schema)

    @property
    def computed(self) -> bool:
        """Ψ computed from the raw state (the ``rollout`` and ``idm`` modes), not learned."""
        return self.config.cumulants in COMPUTED_MODES

    def raw_psi_grids(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A computed mode's unscaled Ψ over both grids from raw states [B, W, F]."""
        if self.config.cumulants == "idm":
            return idm_grids(states, self.lon.grid, self.lat.grid, self.schema)
        return rollout_grids(states, self.lon.grid, self.lat.grid, self.schema,
                             gamma=self.config.gamma,
                             steps=rollout_steps(self.config.rollout_horizon, self.schema))

    def derived_quantities(self, group: int = 0) -> dict[str, Any] | None:
        """What a computed mode's w of ``group`` says in SI units (the rollout mode's preferred
        speed and headway, the idm mode's IDM parameters: each module's
        ``derived_quantities``); None for the learned and state modes."""
        if not self.computed:
            return None
        w_lon, w_lat = (net.w.detach()[group].double().numpy() for net in self.axes())
        scale = self.phi_std.detach().double().numpy()
        if self.config.cumulants == "idm":
            return idm_derived(w_lon, w_lat, scale)
        return rollout_derived(w_lon, w_lat, scale)

    def _computed_psi(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lon, lat = self.raw_psi_grids(states)
        return lon / self.phi_std, lat / self.phi_std

    def axes(self) -> tuple[AxisNetwork, AxisNetwork]:
        return self.lon, self.lat

    def psi_grids(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Ψ over both grids ([B, A_lon, 12], [B, A_lat, 12]) from raw states [B, W, F]."""
        if self.computed:
            return self._computed_psi(states)
        x = self.transform(states)
        return self.lon.psi_grid(x), self.lat.psi_grid(x)

    def policy_probs(self, states: torch.Tensor, group: int | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """π(a|s) per axis ([B, A_lon], [B, A_lat]); ``group`` None with several w = GPI."""
        if self.computed:
            g = self.group_index(group)
            lon, lat = self._computed_psi(states)
            return (torch.softmax(self.lon.q_values(lon, g), dim=-1),
                    torch.softmax(self.lat.q_values(lat, g), dim=-1))
        x = self.transform(states)
        return self._probs(self.lon, x, group), self._probs(self.lat, x, group)

    def group_index(self, group: int | None) -> int | None:
        """The w that acts for ``group``: the only one with one group, else ``group`` (None:
        GPI over the groups)."""
        return 0 if self.config.n_groups == 1 and group is None else group

    def _probs(self, net: AxisNetwork, x: torch.Tensor, group: int | None) -> torch.Tensor:
        return torch.softmax(net.q_grid(net.hidden(net.encoder(x)), self.group_index(group)),
                             dim=-1)

    def expected_action(self, states: torch.Tensor, group: int | None = None) -> torch.Tensor:
        """E_π[a] [B, 2] = Σ_a π(a|s) a per axis."""
        p_lon, p_lat = self.policy_probs(states, group)
        return torch.stack([p_lon @ self.lon.grid, p_lat @ self.lat.grid], dim=-1)

    def expected_ax(self, states: torch.Tensor, group: int | None = None) -> torch.Tensor:
        """E_π[ax] [B] of the longitudinal axis alone (the unrolled loss drives with it: the
        lateral network's forward pass, and the zero gradient autograd sends back through it,
        would double that loss's cost)."""
        if self.computed:
            return self.policy_probs(states, group)[0] @ self.lon.grid
        return self._probs(self.lon, self.transform(states), group) @ self.lon.grid

    def trainable_parameters(self) -> int:
        return int(sum(p.numel() for p in self.parameters() if p.requires_grad))

    def policy(self, group: int | None = None) -> DlirlPolicy:
        """This model as a dlirl.models.policy.Policy."""
        return DlirlPolicy(self, group=group)


# ----------------------------------------------------------------------------- policy
def sample_bins(probs: np.ndarray, values: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One grid value per row drawn from probs [B, A] (inverse CDF, vectorised)."""
    cdf = np.cumsum(probs, axis=1)
    u = rng.random((probs.shape[0], 1)) * cdf[:, -1:]
    idx = np.minimum((cdf < u).sum(axis=1), probs.shape[1] - 1)
    return values[idx]


_AXIS_POOL: ThreadPoolExecutor | None = None
_SPLIT = threading.local()  # .on: inside axes_side_by_side on this thread
T = TypeVar("T")


def axis_pool() -> ThreadPoolExecutor:
    """The axis thread of run_axes, one per process."""
    global _AXIS_POOL
    if _AXIS_POOL is None:
        _AXIS_POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dlirl-axis")
    return _AXIS_POOL


@contextmanager
def axes_side_by_side(on: bool = True) -> Iterator[None]:
    """Inside (where ``on``: CPU tensors), run_axes runs the two axis networks side by side,
    each on half of torch's n threads, where n >= 2 (with one thread, an experiment worker's,
    nothing changes).

    The calling thread keeps n // 2 threads for the whole block, not only during run_axes:
    between the calls (the input transform, the optimizer step) a pool of n threads would be
    woken and left spinning, which cost twice the CPU per training sample under load. Beside
    torch's own n threads, an axis thread oversubscribes the cores: training on 2 cores ran
    at 2,297 samples/s with it, 5,592 with the axes one after the other (BENCHMARKS.md,
    "Training throughput").
    """
    n = torch.get_num_threads()
    if not on or n < 2 or getattr(_SPLIT, "on", False):
        yield
        return
    torch.set_num_threads(n // 2)
    _SPLIT.on = True
    try:
        yield
    finally:
        _SPLIT.on = False
        torch.set_num_threads(n)


def run_axes(fn: Callable[[int], T]) -> tuple[T, T]:
    """``(fn(0), fn(1))``, the longitudinal and the lateral network's work (CPU tensors):
    inside axes_side_by_side fn(1) runs in the axis thread beside fn(0), on as many intra-op
    threads as the caller, under the caller's grad mode; elsewhere one after the other. The
    numbers are the same either way."""
    if not getattr(_SPLIT, "on", False):
        return fn(0), fn(1)
    threads, grad = torch.get_num_threads(), torch.is_grad_enabled()

    def lateral() -> T:
        if torch.get_num_threads() != threads:  # the count is per thread (OpenMP)
            torch.set_num_threads(threads)
        with torch.set_grad_enabled(grad):
            return fn(1)

    lat = axis_pool().submit(lateral)
    try:
        lon = fn(0)
    finally:
        wait([lat])  # never leave the axis thread running past the caller's block
    return lon, lat.result()


def _axis_probs(net: AxisNetwork, x: torch.Tensor, group: int | None) -> torch.Tensor:
    """π(a|s) [B, A] of one axis network from transformed inputs."""
    with torch.inference_mode():  # thread-local: set in the thread that runs the ops
        return torch.softmax(net.q_grid(net.hidden(net.encoder(x)), group), dim=-1)


class DlirlPolicy:
    """Acts with a DlirlModel: the expected action under π, or a sample from π (per axis).

    With the model's ``lane_change_scale`` c, the deterministic act's ay is the hazard decision
    (dlirl.models.lane_hazard.hazard_lateral): starts drawn from ``act``'s rng (the simulator's,
    seeded), else from the policy's own, seeded with ``seed``."""

    def __init__(self, model: DlirlModel, group: int | None = None, *, seed: int = 0) -> None:
        self.model = model.eval()
        self.schema = model.schema
        self.group = group
        self.device = torch.device("cpu")  # dlirl.torchdevice.policy_to moves it
        self._lon = model.lon.grid.numpy().copy()
        self._lat = model.lat.grid.numpy().copy()
        self.lane_change_scale = model.config.lane_change_scale
        if self.lane_change_scale is not None:
            require_vy(self.schema, "lane_change_scale")
        self._rng = np.random.default_rng(seed)

    def _probs(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        x = check_states(obs.states, self.schema).to(self.device)
        if self.model.computed:  # Ψ from the raw states: no networks to run side by side
            with torch.inference_mode():
                lon, lat = self.model.policy_probs(x, self.group)
            return lon.cpu(), lat.cpu()
        with torch.inference_mode():
            x = self.model.transform(x)
        g = self.model.group_index(self.group)
        nets = self.model.axes()
        with axes_side_by_side(x.device.type == "cpu"):
            lon, lat = run_axes(lambda col: _axis_probs(nets[col], x, g))
        return lon.cpu(), lat.cpu()

    def probs(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """π per axis ([B, A_lon], [B, A_lat]) as numpy."""
        p_lon, p_lat = self._probs(obs)
        return p_lon.numpy(), p_lat.numpy()

    def act(self, obs: Observation, *, stochastic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        p_lon, p_lat = self._probs(obs)
        if not stochastic and self.lane_change_scale is not None:  # drawn lane-change starts
            ay = hazard_lateral(p_lat.numpy(), self._lat,
                                obs.states[:, -1, self.schema.columns.index("vy")],
                                lane_state(obs, self.schema), self.lane_change_scale,
                                rng if rng is not None else self._rng)
            with torch.inference_mode():
                ax = (p_lon @ self.model.lon.grid.cpu()).numpy()
            return np.stack([ax, ay], axis=1).astype(np.float32)
        if not stochastic:  # the expected action under π, per axis
            with torch.inference_mode():
                a = torch.stack([p_lon @ self.model.lon.grid.cpu(),
                                 p_lat @ self.model.lat.grid.cpu()], dim=-1)
            return a.numpy().astype(np.float32)
        rng = rng or np.random.default_rng()
        return np.stack([sample_bins(p_lon.numpy(), self._lon, rng),
                         sample_bins(p_lat.numpy(), self._lat, rng)], axis=1).astype(np.float32)
