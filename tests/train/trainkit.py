"""Kept for tests that import ``trainkit``: the builders live in dlirl.testing.train (import that)."""

from dlirl.testing.train import (
    idm_samples,
    split_by_vehicle,
    toy_dataset,
)

__all__ = ["idm_samples", "split_by_vehicle", "toy_dataset"]
