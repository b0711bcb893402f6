"""The one list of closed-loop metrics (interface skeleton; filled in by the closed-loop-measure
work). Each metric: name, unit, lower-is-better, which targets it applies to, and how it is
computed from a reference (the logged egos) and a candidate (a scheme's rollouts)."""

from __future__ import annotations

#: The headline set when a config names none: closed-loop only.
DEFAULT_HEADLINE: tuple[str, ...] = (
    "wasserstein.vx",
    "wasserstein.ax",
    "ttc.paper_wasserstein",
    "time_headway.wasserstein",
    "lane_change.per_km_abs_diff",
    "styles.rmse",
    "ade",
    "at_fault_collisions_per_100km",
    "offroad_rate_abs_diff",
)


def metric_names() -> tuple[str, ...]:
    """Every registered metric name (headline candidates and diagnostics)."""
    return DEFAULT_HEADLINE + ("one_step.rmse_ax", "one_step.rmse_ay")
