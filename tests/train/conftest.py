"""Fixtures of the training tests; the builders live in dlirl.testing.train."""

from __future__ import annotations

import pytest

from dlirl.features.samples import Samples
from dlirl.testing.train import idm_samples, split_by_vehicle


@pytest.fixture(scope="session")
def source_split() -> tuple[Samples, Samples]:
    return split_by_vehicle(idm_samples(32.0, 60, 60, seed=1, recording="src"), 0.2, seed=0)
