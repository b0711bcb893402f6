"""The input transform every network applies to raw state windows; part of the model, saved with it.

Non-TTC columns (speeds, accelerations, lane position) are standardised with statistics of the
SOURCE culture's training samples. TTC columns are unbounded (up to TTC_CAP) and use -1 for "no
neighbour", so each becomes two bounded values: a presence mask (1 = neighbour) and
1 / (1 + ttc) where present (0 where absent). 1/(1+ttc) is 1 at contact, ~0.01 at TTC_CAP.
Gap columns (``gap_*``, m, of the driving schemas) first become g / (g + GAP_SCALE), which
resolves short gaps finely and is bounded, then are standardised like the others.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from dlirl.errors import SchemaError
from dlirl.features.schema import GAP_SCALE, FeatureSchema

#: Samples per pass of ``input_statistics`` over a large (memory-mapped) training set.
STATS_CHUNK = 262_144


def ttc_columns(schema: FeatureSchema) -> list[int]:
    """Indices of the TTC columns of ``schema``."""
    return [i for i, c in enumerate(schema.columns) if c.startswith("ttc_")]


def plain_columns(schema: FeatureSchema) -> list[int]:
    """Indices of the columns that are standardised (all but TTC)."""
    return [i for i, c in enumerate(schema.columns) if not c.startswith("ttc_")]


def _bounded_gaps(plain: np.ndarray, schema: FeatureSchema) -> np.ndarray:
    """The plain columns [..., n_plain] with the gap columns as g / (g + GAP_SCALE)."""
    names = [schema.columns[i] for i in plain_columns(schema)]
    g = [k for k, c in enumerate(names) if c.startswith("gap_")]
    if g:
        plain = plain.copy()
        plain[..., g] = plain[..., g] / (np.maximum(plain[..., g], 0.0) + GAP_SCALE)
    return plain


def input_statistics(states: np.ndarray, schema: FeatureSchema) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (floored at 1e-3) of the plain columns over every frame of ``states`` [N, W, F]."""
    cols = plain_columns(schema)

    def flat(part: np.ndarray) -> np.ndarray:
        f = np.asarray(part, dtype=np.float64)[..., cols].reshape(-1, len(cols))
        return _bounded_gaps(np.nan_to_num(f), schema)

    n = len(states)
    if n == 0 or states[0].size == 0:
        return np.zeros(len(cols), np.float32), np.ones(len(cols), np.float32)

    def total(rows: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        # numpy sums axis 0 row after row; carrying the sum into the next chunk keeps that
        # order, so the result is bit for bit np.mean/np.std of the whole array
        acc: np.ndarray | None = None
        for i in range(0, n, STATS_CHUNK):
            r = rows(flat(states[i:i + STATS_CHUNK]))
            acc = r.sum(axis=0) if acc is None else np.concatenate([acc[None], r]).sum(axis=0)
        assert acc is not None
        return acc

    # two passes over chunks: a memory-mapped shard is never copied whole in float64
    count = n * (states[0].size // states.shape[-1])
    mean = total(lambda r: r) / count
    std = np.sqrt(total(lambda r: (r - mean) ** 2) / count)
    return mean.astype(np.float32), np.maximum(std, 1e-3).astype(np.float32)


class InputTransform(nn.Module):
    """Raw states [B, W, F] -> network inputs [B, W, n_plain + 2 * n_ttc] (float32)."""

    mean: torch.Tensor
    std: torch.Tensor
    plain_idx: torch.Tensor
    ttc_idx: torch.Tensor
    gap_idx: torch.Tensor

    def __init__(self, schema: FeatureSchema, mean: np.ndarray | None = None,
                 std: np.ndarray | None = None) -> None:
        super().__init__()
        plain = plain_columns(schema)
        ttc = ttc_columns(schema)
        self.register_buffer("plain_idx", torch.tensor(plain, dtype=torch.long), persistent=False)
        self.register_buffer("ttc_idx", torch.tensor(ttc, dtype=torch.long), persistent=False)
        gaps = [k for k, i in enumerate(plain) if schema.columns[i].startswith("gap_")]
        self.register_buffer("gap_idx", torch.tensor(gaps, dtype=torch.long), persistent=False)
        m = np.zeros(len(plain), np.float32) if mean is None else np.asarray(mean, np.float32)
        s = np.ones(len(plain), np.float32) if std is None else np.asarray(std, np.float32)
        self.register_buffer("mean", torch.from_numpy(m.copy()))
        self.register_buffer("std", torch.from_numpy(s.copy()))
        self.out_features = len(plain) + 2 * len(ttc)

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        states = torch.nan_to_num(states)
        plain = states.index_select(-1, self.plain_idx)
        if self.gap_idx.numel():
            g = plain.index_select(-1, self.gap_idx)
            plain = plain.index_copy(-1, self.gap_idx, g / (g.clamp(min=0.0) + GAP_SCALE))
        plain = (plain - self.mean) / self.std
        ttc = states.index_select(-1, self.ttc_idx)
        present = (ttc >= 0).to(states.dtype)
        inv = present / (1.0 + ttc.clamp(min=0.0))
        return torch.cat([plain, present, inv], dim=-1)


def check_states(states: np.ndarray, schema: FeatureSchema) -> torch.Tensor:
    """States [B, W, F] as a float32 tensor, or SchemaError if W/F do not match ``schema``."""
    arr = np.asarray(states)
    want = (schema.window, schema.n_features)
    if arr.ndim != 3 or tuple(arr.shape[1:]) != want:
        raise SchemaError(f"policy expects states of shape [B, {want[0]}, {want[1]}] "
                          f"(columns {list(schema.columns)}), got {list(arr.shape)}")
    return torch.from_numpy(np.ascontiguousarray(arr, dtype=np.float32))
