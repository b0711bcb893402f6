"""The named choices of the trainers of states (a leaf module: the CLI and the experiment
config list them without importing numpy, pandas or torch)."""

from __future__ import annotations

#: Training that recovers from its own errors (dlirl.train.recovery, dlirl.train.unroll;
#: docs/models.md, "Recovery training" and "Multi-step loss").
#: "perturb+unroll" trains on the perturbed histories and adds the unrolled loss.
RECOVERY_METHODS: tuple[str, ...] = ("none", "perturb", "dagger", "unroll", "perturb+unroll")
#: How the archetype and the localized LSTM choose their epoch: the validation loss, or the
#: closed-loop score on validation egos (dlirl.train.selection; docs/models.md).
SELECTIONS: tuple[str, ...] = ("loss", "closed-loop")
#: How w is recalibrated: the likelihood of the target's actions (dlirl.train.dlirl), or
#: feature matching in closed loop (dlirl.train.feature_matching; docs/models.md); and the
#: most simulations the second runs by default.
RECALIBRATION_FITS: tuple[str, ...] = ("likelihood", "feature-matching")
FEATURE_MATCHING_BUDGET = 48


def recovery_parts(method: str) -> tuple[str, ...]:
    """The single methods a recovery method combines ("perturb+unroll" -> perturb, unroll)."""
    return tuple(method.split("+"))


def default_recovery(columns: tuple[str, ...]) -> str:
    """The recovery method a state with ``columns`` trains with when none is asked for:
    perturbed histories (the measured best, docs/models.md) where it has the front gap they
    perturb, else none (the paper state)."""
    return "perturb" if "gap_front" in columns else "none"
