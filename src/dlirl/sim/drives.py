"""Drives tables: one row per ego frame at the decision rate, the input of the closed-loop
metrics (see docs/simulator.md, "Drives tables").

A scheme's rollouts and the logged egos (the reference) are measured by the same code: the
reference is the log replayed in the simulator, every ego at its logged place at every frame,
so its neighbours, gaps and TTC come from the same worlds, neighbour rules and sensing range
as any rollout's. (A replayed ego's states equal its training samples: tests/sim.)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import pandas as pd

from dlirl.data.dataset import Dataset
from dlirl.features.schema import FeatureSchema
from dlirl.sim.references import ReplayPolicy
from dlirl.sim.rollout import FOLLOWING_COLUMNS, TTC_COLUMNS, SimResult, simulate

#: The columns of a drives table, in order.
DRIVES_COLUMNS: tuple[str, ...] = (
    "recording_id", "track_id", "rollout", "t", "x", "y", "vx", "vy", "ax", "ay", "lane_id",
    "simulated", *FOLLOWING_COLUMNS, *TTC_COLUMNS, "ttc_paper",
)


def drives_table(result: SimResult) -> pd.DataFrame:
    """The drives table of a simulation: its rollout rows with the recording ids as logged
    (``<rec>~r<k>`` of several rollouts back to ``<rec>``; the ``rollout`` column tells them
    apart), sorted by rollout, recording, track and time."""
    df = result.rollouts.tracks
    rec = df["recording_id"].astype(str).str.replace(r"~r\d+$", "", regex=True)
    out = df.assign(recording_id=rec)[list(DRIVES_COLUMNS)]
    return out.sort_values(["rollout", "recording_id", "track_id", "t"],
                           kind="stable").reset_index(drop=True)


def reference_drives(dataset: Dataset, egos: Sequence[Any],
                     schema: FeatureSchema | None = None) -> tuple[pd.DataFrame, SimResult]:
    """The drives table of the logged ``egos`` (keys as ``simulate`` takes them), measured as
    the simulator measures a rollout: the log replayed with every other vehicle logged. Also
    the replay's SimResult (its rollouts give the reference profile)."""
    res = simulate(ReplayPolicy(schema), dataset, egos=list(egos), agents="log",
                   progress=False)
    return drives_table(res), res
