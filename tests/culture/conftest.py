"""Fixtures of the culture tests: the hand-built datasets of dlirl.testing.features."""

from __future__ import annotations

import pytest

from dlirl.data.dataset import Dataset
from dlirl.testing.features import highway_dataset


@pytest.fixture
def highway() -> Dataset:
    """Three vehicles, 4 s at 25 Hz: a leader and a follower in lane 2, one car in lane 3."""
    return highway_dataset()
