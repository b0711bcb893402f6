"""metrics.json building blocks, with answers known by hand."""

from __future__ import annotations

import pytest

from dlirl.experiments.metrics import aggregate, crossovers, data_dependence_reduction


def _res(scheme: str, label: str, fraction: float | None, seed: int, err: float,
         km: float = 1.0, cumulants: str | None = None) -> dict:
    return {"run": {"target": "china", "scheme": scheme, "cumulants": cumulants, "mode": None,
                    "fraction": fraction, "vehicles": None, "seed": seed},
            "label": label, "key": f"{label}-{fraction}-{seed}",
            "amount": {"fraction": fraction, "vehicles": 10 * (fraction or 0), "km": km,
                       "samples": 100},
            "metrics": {"m": err}}


def _results(cross_errors: dict[float, tuple[float, float]]) -> list[dict]:
    out = [_res("localized", "localized LSTM", 1.0, s, e, km=50.0)
           for s, e in ((0, 0.9), (1, 1.1))]  # mean 1.0, std 0.1
    out += [_res("localized", "localized LSTM", 0.05, s, 3.0, km=2.5) for s in (0, 1)]
    for f, errs in cross_errors.items():
        out += [_res("cross", "cross-cultural (learned)", f, s, e, km=50.0 * f,
                     cumulants="learned") for s, e in enumerate(errs)]
    return out


def test_aggregate_mean_and_spread() -> None:
    agg = aggregate(_results({0.022: (1.0, 2.0)}))
    stat = agg["china"]["cross-cultural (learned)"]["f=0.022"]["metrics"]["m"]
    assert stat["mean"] == pytest.approx(1.5)
    assert stat["std"] == pytest.approx(0.5)
    assert stat["n"] == 2


def test_reduction_is_one_minus_smallest_fraction_within_spread() -> None:
    # 1.33 %: mean 1.5 > 1.0 + 0.1; 2.2 %: mean 1.05 <= 1.1 -> reached at 2.2 %.
    agg = aggregate(_results({0.0133: (1.4, 1.6), 0.022: (1.0, 1.1)}))
    ddr = data_dependence_reduction(agg, ("learned",))["china"]["learned"]["m"]
    assert ddr["reached"] is True
    assert ddr["fraction"] == pytest.approx(0.022)
    assert ddr["reduction"] == pytest.approx(0.978)
    assert ddr["km"] == pytest.approx(1.1)


def test_reduction_not_reached_says_so() -> None:
    agg = aggregate(_results({0.0133: (2.0, 2.2), 0.022: (1.9, 2.1)}))
    ddr = data_dependence_reduction(agg, ("learned",))["china"]["learned"]["m"]
    assert ddr["reached"] is False
    assert ddr["tested_fractions"] == [0.0133, 0.022]


def test_crossover_where_localized_overtakes() -> None:
    # Best cross error 1.5; localized: 3.0 at 2.5 km, 1.0 at 50 km -> overtakes at 50 km.
    agg = aggregate(_results({0.022: (1.4, 1.6)}))
    cr = crossovers(agg, "m")["china"]["cross-cultural (learned)"]
    assert cr["best_cross_error"] == pytest.approx(1.5)
    assert cr["localized_overtakes_at_km"] == pytest.approx(50.0)
