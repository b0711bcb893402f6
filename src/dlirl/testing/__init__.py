"""Builders for the tests and the benchmarks, one copy: small canonical datasets, samples,
raw-format files, drives tables and worlds, every value chosen so that the right answer is
known by hand. Nothing else in the package imports them.

- dlirl.testing.features: hand-made tracks and worlds (3.5 m lanes, 25 Hz) for features and
  culture profiles;
- dlirl.testing.sim: tracks on a time grid (3.75 m lanes, 5 Hz) and a scripted policy for the
  simulator;
- dlirl.testing.train: IDM-like drivers as samples and as a dataset for training;
- dlirl.testing.raw: highD / AD4CHE and NGSIM files written by hand for the readers;
- dlirl.testing.drives: drives tables and run results for the metrics;
- dlirl.testing.recording, dlirl.testing.timing: the benchmarks' generated recording and timer.
"""

from __future__ import annotations

from collections.abc import Mapping

import pandas as pd

from dlirl.data.dataset import COLUMNS, Dataset, DatasetMeta, RecordingMeta, sort_tracks


def canonical(tracks: pd.DataFrame, recordings: Mapping[str, RecordingMeta], *,
              culture: str, source_format: str = "test") -> Dataset:
    """A validated canonical dataset from rows (any column order) in any row order."""
    ds = Dataset(tracks=sort_tracks(tracks[list(COLUMNS)]),
                 meta=DatasetMeta(source_format=source_format, culture=culture,
                                  recordings=dict(recordings)))
    ds.validate()
    return ds
