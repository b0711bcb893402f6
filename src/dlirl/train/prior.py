"""The recalibration prior: its settings and its check (a leaf module, so that the training
code and the experiment config share them without importing dlirl.train's lazy exports)."""

from __future__ import annotations

from dlirl.errors import ConfigError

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


def check_prior(value: object) -> float | str:
    """A recalibration prior setting: "auto" or a number >= 0 (as float); else ConfigError."""
    if value == "auto":
        return "auto"
    if isinstance(value, bool) or not isinstance(value, int | float) or not value >= 0:
        raise ConfigError(f"prior must be 'auto' or a number >= 0, not {value!r}")
    return float(value)
