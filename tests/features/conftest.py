"""Fixtures of the feature tests; the helpers live in featkit.py beside this file."""

from __future__ import annotations

import pytest
from featkit import highway_dataset

from dlirl.data.dataset import Dataset


@pytest.fixture
def highway() -> Dataset:
    """Three vehicles, 4 s at 25 Hz: a leader and a follower in lane 2, one car in lane 3."""
    return highway_dataset()
