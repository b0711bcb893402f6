"""Drives tables: the reference drives of the logged egos are measured as the features are."""

from __future__ import annotations

import numpy as np
import pandas as pd

from dlirl.data.dataset import Dataset
from dlirl.features.extract import extract_samples
from dlirl.features.resample import resample
from dlirl.sim import ReplayPolicy, simulate
from dlirl.sim.drives import DRIVES_COLUMNS, drives_table, reference_drives


def test_reference_drives_are_the_log_with_the_features_gaps(wavy_highd: Dataset) -> None:
    ref, _ = reference_drives(wavy_highd, [("r1", 1), ("r1", 2), ("r1", 3)])
    assert tuple(ref.columns) == DRIVES_COLUMNS
    log = resample(wavy_highd, 5.0)
    both = ref.merge(log, on=["track_id", "t"], suffixes=("", "_log"))
    assert len(both) == len(ref) == len(log)  # every decision frame of every ego
    for c in ("x", "y", "vx", "vy"):
        assert np.abs(both[c] - both[f"{c}_log"]).max() < 1e-6, c
    # the gaps to the leader equal the training samples' at the same vehicle and frame
    s = extract_samples(wavy_highd)
    feats = pd.DataFrame({"track_id": s.track_id, "t": s.t, "gap": s.gaps[:, 0],
                          "close": s.closing_speeds[:, 0]})
    m = ref.merge(feats, on=["track_id", "t"])
    assert len(m) == len(s)
    np.testing.assert_array_equal(m["gap_front"].to_numpy(np.float32), m["gap"].to_numpy())
    np.testing.assert_array_equal(m["dv_front"].to_numpy(np.float32), m["close"].to_numpy())
    assert m["gap"].notna().any()  # vehicle 1 follows vehicle 2 in lane 2


def test_several_rollouts_keep_the_logged_recording_ids(wavy_highd: Dataset) -> None:
    res = simulate(ReplayPolicy(), wavy_highd, rollouts=3, progress=False)
    d = drives_table(res)
    assert set(d["recording_id"]) == {"r1"} and sorted(set(d["rollout"])) == [0, 1, 2]
    one = d[d["rollout"] == 0].drop(columns="rollout").reset_index(drop=True)
    two = d[d["rollout"] == 2].drop(columns="rollout").reset_index(drop=True)
    pd.testing.assert_frame_equal(one, two)  # replay: the same drive three times
