"""Training that recovers from its own errors: the method names and their check.

(The names and ``check_recovery`` as agreed for the trainers' ``recovery=`` keyword; the
methods themselves are wired into the trainers where they are implemented.)
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dlirl.errors import ConfigError

if TYPE_CHECKING:
    from dlirl.data.dataset import Dataset
    from dlirl.features.schema import FeatureSchema

#: "none" = one-step cloning; "perturb" = perturbed histories with recovery targets; "dagger" =
#: aggregation of the model's own log-replay states; "unroll" = a multi-step loss through the
#: ego dynamics.
RECOVERY_METHODS = ("none", "perturb", "dagger", "unroll")


def check_recovery(method: str, schema: FeatureSchema, dataset: Dataset | None) -> str:
    """``method`` if it is known and can run here, else a one-line ConfigError: every method
    but "none" needs the front gap in the state (``gap_front``: the driving and car-following
    schemas), "dagger" and "unroll" also the training culture's dataset to drive in."""
    if method not in RECOVERY_METHODS:
        raise ConfigError(f"recovery: unknown method {method!r} "
                          f"(known: {', '.join(RECOVERY_METHODS)})")
    if method != "none" and "gap_front" not in schema.columns:
        raise ConfigError(f"recovery {method!r} needs the front gap in the state (gap_front: "
                          "the driving or car-following schema)")
    if method in ("dagger", "unroll") and dataset is None:
        raise ConfigError(f"recovery {method!r} drives the model in the training culture: it "
                          "needs that culture's dataset, not only its samples")
    return method
