"""The culture tests share the hand-built datasets of tests/features (featkit.py)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "features"))

import pytest
from featkit import highway_dataset

from dlirl.data.dataset import Dataset


@pytest.fixture
def highway() -> Dataset:
    """Three vehicles, 4 s at 25 Hz: a leader and a follower in lane 2, one car in lane 3."""
    return highway_dataset()
