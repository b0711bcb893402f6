"""Training: the DLIRL archetype, w recalibration (and its ablations), the localized baseline.

The functions are imported lazily, so that the CLI starts without loading torch.
"""

from __future__ import annotations

from typing import Any

from dlirl.train.choices import RECOVERY_METHODS, SELECTIONS
from dlirl.train.prior import (
    AUTO_AXES,
    CV_FOLDS,
    PRIOR_GRID,
    RECALIBRATION_PRIOR,
    check_prior,
)

__all__ = ["AUTO_AXES", "CV_FOLDS", "PRIOR_GRID", "RECALIBRATION_PRIOR", "RECOVERY_METHODS",
           "SELECTIONS", "check_prior",
           "one_step_error", "recalibrate", "train_archetype", "train_localized"]


def __getattr__(name: str) -> Any:
    if name in ("one_step_error", "recalibrate", "train_archetype"):
        from dlirl.train import dlirl

        return getattr(dlirl, name)
    if name == "train_localized":
        from dlirl.train.localized import train_localized

        return train_localized
    raise AttributeError(name)
