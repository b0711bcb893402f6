"""Hand-built states and samples of the ``driving`` schema, for the computed cumulant modes'
tests (rollout, idm)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from dlirl.features.samples import Samples
from dlirl.features.schema import FeatureSchema

SCHEMA = FeatureSchema.named("driving")  # 5 Hz: dt = 0.2 s


def state(**values: float) -> torch.Tensor:
    """One state [1, W, F] whose frames all hold ``values`` (the other columns 0)."""
    frame = torch.zeros(SCHEMA.n_features, dtype=torch.float64)
    for k, v in values.items():
        frame[SCHEMA.index(k)] = v
    return frame.expand(1, SCHEMA.window, -1).clone()


def random_states(n: int, seed: int) -> torch.Tensor:
    """``n`` states [n, W, F] (float32, every frame the same): speeds 5-35 m/s, a leader 5-100 m
    ahead at ±5 m/s in 80 % of them, small lateral motion."""
    rng = np.random.default_rng(seed)
    cols = {"vx": rng.uniform(5, 35, n), "ax_prev": rng.uniform(-1, 1, n),
            "gap_front": rng.uniform(5, 100, n), "ax_front": rng.uniform(-1, 1, n),
            "front_valid": (rng.random(n) < 0.8).astype(float), "vy": rng.uniform(-0.5, 0.5, n),
            "ay_prev": rng.uniform(-0.3, 0.3, n), "lane_offset": rng.uniform(-1, 1, n)}
    cols["vx_front"] = cols["vx"] + rng.uniform(-5, 5, n)
    frame = np.zeros((n, SCHEMA.n_features), np.float32)
    for k, v in cols.items():
        frame[:, SCHEMA.index(k)] = v
    return torch.from_numpy(np.repeat(frame[:, None, :], SCHEMA.window, axis=1))


def sampled_samples(model: Any, states: torch.Tensor, rng: np.random.Generator) -> Samples:
    """Samples of ``states`` whose actions are drawn from a DLIRL ``model``'s π (inverse CDF
    per axis): data whose right w is the model's."""
    with torch.no_grad():
        probs = [p.numpy().astype(np.float64) for p in model.policy_probs(states)]
    picks = [(p.cumsum(1) < rng.random((len(p), 1))).sum(1).clip(max=p.shape[1] - 1)
             for p in probs]
    return samples_of(states, np.stack([model.lon.grid.numpy()[picks[0]],
                                        model.lat.grid.numpy()[picks[1]]], 1))


def fitted_on_own_samples(model: Any, states: torch.Tensor, cumulants: str,
                          rng: np.random.Generator) -> tuple[Samples, Any]:
    """Samples drawn from ``model``'s π on ``states`` and the archetype of mode ``cumulants``
    trained on them (its first 100 samples as validation): a fit whose right w is the model's."""
    from dlirl.train.dlirl import train_archetype

    train = sampled_samples(model, states, rng)
    return train, train_archetype(train, train.select(np.arange(100)), cumulants=cumulants,
                                  progress=False)


def assert_recovers(got: np.ndarray, want: np.ndarray) -> None:
    """The known-w tests' criterion: ``got`` within 10 % of ``want`` in norm and in direction
    (cosine >= 0.99)."""
    assert np.linalg.norm(got - want) <= 0.1 * np.linalg.norm(want)
    assert got @ want / (np.linalg.norm(got) * np.linalg.norm(want)) >= 0.99


def samples_of(states: torch.Tensor, actions: np.ndarray) -> Samples:
    """Samples of ``states`` with ``actions`` [n, 2]: 50 samples per vehicle, no next state."""
    n = len(actions)
    st = states.numpy()
    return Samples(schema=SCHEMA, states=st, actions=actions.astype(np.float32),
                   next_states=st, next_actions=actions.astype(np.float32),
                   has_next=np.zeros(n, bool), gaps=np.zeros((n, 8), np.float32),
                   closing_speeds=np.zeros((n, 8), np.float32),
                   recording_id=np.array(["r"] * n), track_id=np.arange(n) // 50,
                   frame=np.arange(n) % 50, t=(np.arange(n) % 50) * 0.2)
