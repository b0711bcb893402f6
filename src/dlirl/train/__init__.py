"""Training: the DLIRL archetype, w recalibration (and its ablations), the localized baseline.

The functions are imported lazily, so that the CLI starts without loading torch.
"""

from __future__ import annotations

from typing import Any

__all__ = ["CV_FOLDS", "PRIOR_GRID", "RECALIBRATION_PRIOR", "one_step_error", "recalibrate", "train_archetype",
           "train_localized"]

#: Strengths of the prior that keeps a recalibrated w near the archetype's
#: (dlirl.train.dlirl.recalibrate): ``prior="auto"`` picks one per axis by cross-validation over
#: the target's vehicles in CV_FOLDS folds. 0 is the paper's plain fit; 0.03 won on SUMO
#: preference shifts at 2 % of the target, 0 on the demo's large culture shifts
#: (benchmarks/bench_preference_shift.py, BENCHMARKS.md).
PRIOR_GRID = (0.0, 0.003, 0.03, 0.3)
CV_FOLDS = 3
#: The prior of "auto" when the target has a single vehicle (nothing to cross-validate on).
RECALIBRATION_PRIOR = 0.03


def __getattr__(name: str) -> Any:
    if name in ("one_step_error", "recalibrate", "train_archetype"):
        from dlirl.train import dlirl

        return getattr(dlirl, name)
    if name == "train_localized":
        from dlirl.train.localized import train_localized

        return train_localized
    raise AttributeError(name)
