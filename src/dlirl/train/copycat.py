"""Against the copycat problem: a model that sees its previous action learns to repeat it
(docs/models.md, "Previous-action dropout").

Two remedies, options of every trainer of states (the archetype's Ψ and the localized LSTM):

* ``drop_prev_action``: the model's schema loses ax_prev and ay_prev (the simplest form of the
  remedy of Wen et al. 2020): it never sees them, in training or driving.
* ``ax_prev_dropout = p``: past-motion dropout as in ChauffeurNet (Bansal et al. 2018): per
  sample and epoch, with probability p, ax_prev and ay_prev are set to their training mean in
  every frame of the state window (and of the next-state window of the inverse-TD term). The
  mean is what the input transform maps to 0, the least telling value; the model is not told
  which samples were blanked, so it must predict from speed and gaps where they were.

``sensitivities`` measures the copycat effect: the change of the mean predicted ax when one
input moves and nothing else does.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from dlirl.errors import ConfigError
from dlirl.features.samples import Samples
from dlirl.features.schema import DIRECTIONS, PREV_ACTION_COLUMNS, TTC_CAP, FeatureSchema
from dlirl.models.policy import Observation, Policy


def check_dropout(p: float) -> float:
    """A dropout probability in [0, 1) as float; ConfigError otherwise."""
    if isinstance(p, bool) or not isinstance(p, int | float) or not 0.0 <= p < 1.0:
        raise ConfigError(f"ax_prev_dropout must be a probability in [0, 1), not {p!r}")
    return float(p)


def project(samples: Samples, schema: FeatureSchema) -> Samples:
    """``samples`` with only the state columns of ``schema``, which must be a subset of
    theirs at the same rate and window (SchemaError otherwise)."""
    if samples.schema == schema:
        return samples
    missing = [c for c in schema.columns if c not in samples.schema.columns]
    if missing or (schema.decision_rate_hz, schema.window) != (samples.schema.decision_rate_hz,
                                                               samples.schema.window):
        schema.check_compatible(samples.schema, what="samples")
    idx = [samples.schema.index(c) for c in schema.columns]
    return replace(samples, schema=schema, states=samples.states[..., idx],
                   next_states=samples.next_states[..., idx])


def without_prev_action(samples: Samples) -> Samples:
    """``samples`` without the previous-action columns."""
    return project(samples, samples.schema.without(*PREV_ACTION_COLUMNS))


def for_schema(samples: Samples, schema: FeatureSchema) -> Samples:
    """``samples`` as a model of ``schema`` takes them: without the previous-action columns
    where the model was trained without them, else unchanged (for ``check_compatible``)."""
    if schema != samples.schema and schema == samples.schema.without(*PREV_ACTION_COLUMNS):
        return without_prev_action(samples)
    return samples


class PrevActionDropout:
    """Blanks the previous action of a seeded share of the rows of each minibatch.

    ``start_epoch(e)`` reseeds from (seed, e), so that a resumed run draws what an
    uninterrupted one does; within an epoch the minibatches come in a fixed order.
    """

    def __init__(self, p: float, schema: FeatureSchema, train_states: np.ndarray, seed: int
                 ) -> None:
        self.p, self.seed = check_dropout(p), seed
        cols = [schema.index(c) for c in PREV_ACTION_COLUMNS if c in schema.columns]
        if self.p > 0 and not cols:
            raise ConfigError("ax_prev_dropout needs ax_prev/ay_prev in the state; the schema "
                              f"has {list(schema.columns)}")
        neutral = np.zeros(schema.n_features, np.float32)
        flat = np.nan_to_num(np.asarray(train_states[..., cols], np.float64))  # no full copy
        if cols and flat.size:
            neutral[cols] = flat.reshape(-1, len(cols)).mean(axis=0)
        self.neutral = torch.from_numpy(neutral)
        self.columns = torch.zeros(schema.n_features, dtype=torch.bool)
        self.columns[cols] = True
        self.rng = np.random.default_rng([seed, 0, 7])

    def start_epoch(self, epoch: int) -> None:
        self.rng = np.random.default_rng([self.seed, epoch, 7])

    def rows(self, n: int) -> torch.Tensor:
        """Which of the next ``n`` rows to blank (bool [n])."""
        return torch.from_numpy(self.rng.random(n) < self.p)

    def apply(self, states: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """``states`` [B, W, F] with the previous action of ``rows`` [B] set to the mean."""
        if self.p == 0:
            return states
        where = (rows[:, None, None] & self.columns[None, None, :]).to(states.device)
        return torch.where(where, self.neutral.to(states.device), states)


#: The perturbations of ``sensitivities``: name -> what moves.
SENSITIVITIES = {
    "ax_prev_last": "ax_prev -1 m/s² in the last frame",
    "ax_prev_all": "ax_prev -1 m/s² in all frames",
    "vx_all": "vx -1 m/s in all frames",
    "gap_half": "front gap halved in all frames (gap, headway and TTC where closing) and in "
                "the observation's gaps",
}


def _mean_ax(policy: Policy, states: np.ndarray, s: Samples, gaps: np.ndarray | None = None,
             batch: int = 8192) -> float:
    g = s.gaps if gaps is None else gaps
    pred = [policy.act(Observation(states=states[i:i + batch], gaps=g[i:i + batch],
                                   closing_speeds=s.closing_speeds[i:i + batch]))[:, 0]
            for i in range(0, len(states), batch)]
    return float(np.concatenate(pred).astype(np.float64).mean())


def sensitivities(policy: Policy, samples: Samples) -> dict[str, float]:
    """Change (m/s²) of the mean deterministic ax of ``policy`` on ``samples`` under each
    perturbation of SENSITIVITIES (0 where the policy's state lacks the column: it cannot
    react to it), plus ``mean_ax`` unperturbed. ``samples`` may hold more columns than the
    policy's schema; only the front gap's columns of the policy move with the gap."""
    s = project(samples, policy.schema)  # the ``samples`` may have more columns
    cols = s.schema.columns
    base = s.states.astype(np.float32)
    mean = _mean_ax(policy, base, s)
    out = {"mean_ax": mean}

    def moved(edit, gaps: np.ndarray | None = None) -> float:  # type: ignore[no-untyped-def]
        st = base.copy()
        if not edit(st) and gaps is None:
            return 0.0
        return _mean_ax(policy, st, s, gaps) - mean

    def ax_prev(frames: slice):  # type: ignore[no-untyped-def]
        def edit(st: np.ndarray) -> bool:
            if "ax_prev" not in cols:
                return False
            st[:, frames, cols.index("ax_prev")] -= 1.0
            return True
        return edit

    def vx(st: np.ndarray) -> bool:
        st[:, :, cols.index("vx")] -= 1.0
        return True

    def gap(st: np.ndarray) -> bool:
        hit = False
        valid = st[:, :, cols.index("front_valid")] > 0 if "front_valid" in cols else True
        for c in ("gap_front", "headway_front"):
            if c in cols:
                st[:, :, cols.index(c)] *= np.where(valid, 0.5, 1.0)
                hit = True
        if "ttc_front" in cols:
            t = st[:, :, cols.index("ttc_front")]
            t[(t > 0) & (t < TTC_CAP)] *= 0.5
            hit = True
        return hit

    out["ax_prev_last"] = moved(ax_prev(slice(-1, None)))
    out["ax_prev_all"] = moved(ax_prev(slice(None)))
    out["vx_all"] = moved(vx)
    half = s.gaps.copy()  # what gap-reading policies (IDM) see
    half[:, DIRECTIONS.index("front")] *= 0.5
    out["gap_half"] = moved(gap, half)
    return out
