"""Training: the DLIRL archetype, w recalibration (and its ablations), the localized baseline.

The functions are imported lazily, so that the CLI starts without loading torch.
"""

from __future__ import annotations

from typing import Any

from dlirl.errors import ConfigError

__all__ = ["AUTO_AXES", "CV_FOLDS", "PRIOR_GRID", "RECALIBRATION_PRIOR", "RECOVERY_METHODS",
           "check_prior",
           "one_step_error", "recalibrate", "train_archetype", "train_localized"]

#: Strengths of the prior that keeps a recalibrated w near the archetype's
#: (dlirl.train.dlirl.recalibrate): ``prior="auto"`` picks one by cross-validation over the
#: target's vehicles in CV_FOLDS folds, on the axes of AUTO_AXES. 0 is the paper's plain fit.
#: Measured (benchmarks/bench_preference_shift.py, BENCHMARKS.md): 0 keeps the demo's large
#: longitudinal gains, 0.03 is needed on small SUMO preference shifts.
PRIOR_GRID = (0.0, 0.003, 0.03, 0.3)
CV_FOLDS = 3
#: Lateral error is dominated by lane changes, which a handful of vehicles rarely contain:
#: cross-validating over them cannot see the cost of a weak prior (held-out errors equal within
#: 0.001 m/s² while the test error doubles), so "auto" fixes the lateral prior instead.
AUTO_AXES = ("lon",)
#: The prior of "auto" off AUTO_AXES, and with a single target vehicle (nothing to
#: cross-validate on).
RECALIBRATION_PRIOR = 0.03
#: The recovery methods of the trainers of states (dlirl.train.recovery, which exports them;
#: kept here so that the CLI lists them without importing numpy and torch).
RECOVERY_METHODS: tuple[str, ...] = ("none", "perturb", "dagger", "unroll")


def check_prior(value: object) -> float | str:
    """A recalibration prior setting: "auto" or a number >= 0 (as float); else ConfigError."""
    if value == "auto":
        return "auto"
    if isinstance(value, bool) or not isinstance(value, int | float) or not value >= 0:
        raise ConfigError(f"prior must be 'auto' or a number >= 0, not {value!r}")
    return float(value)


def __getattr__(name: str) -> Any:
    if name in ("one_step_error", "recalibrate", "train_archetype"):
        from dlirl.train import dlirl

        return getattr(dlirl, name)
    if name == "train_localized":
        from dlirl.train.localized import train_localized

        return train_localized
    raise AttributeError(name)
