"""metrics.json from hand-built run results (no simulator): intervals, verdicts, the reduction,
applicable metrics, the schema and the CLI summary."""

from __future__ import annotations

from typing import Any

import jsonschema
import numpy as np
import pytest

from dlirl.experiments.commands import _human, summary_rows
from dlirl.experiments.metric_registry import (
    DEFAULT_HEADLINE,
    REGISTRY,
    evaluate_run,
    poisson_interval,
)
from dlirl.experiments.metrics import (
    Bootstrap,
    Settings,
    aggregate,
    applicable_metrics,
    assemble,
)
from dlirl.experiments.schema import validate_metrics
from dlirl.testing.drives import MULTI, ONE_LANE, drive, evaluate, per_ego, result

SEEDS = (0, 1, 2)
BASE = [14.0, 17.0, 19.0, 22.0, 24.0, 26.0, 29.0, 31.0]


def _ref(n_egos: int = 8) -> Any:
    speeds = (BASE * (n_egos // len(BASE) + 1))[:n_egos]
    return drive(speeds, noise=0.7, seed=11)


def _cand(shift: float, seed: int, n_egos: int = 8, spread: float = 0.3) -> Any:
    """The log with every ego shifted by ``shift`` m/s plus a seeded per-ego offset."""
    ref = _ref(n_egos)
    off = np.random.default_rng(seed).normal(0.0, spread, n_egos)
    out = ref.copy()
    out["vx"] = ref["vx"] + shift + off[ref["track_id"].to_numpy()]
    return out


def _results(direct: float, cross: dict[float, float], localized: dict[float, float],
             idm: float = 1.5, target: str = "china") -> list[dict[str, Any]]:
    """Runs whose speeds sit ``shift`` m/s above the log: replay and direct have one run,
    the trained schemes one per seed."""
    ref = _ref()
    rs = [result(target, "replay", "replay", 0, evaluate(ref, ref.copy())),
          result(target, "constant-velocity", "constant velocity", 0,
                 evaluate(ref, _cand(4.0, 99))),
          result(target, "direct", "direct (learned)", 0, evaluate(ref, _cand(direct, 50)),
                 cumulants="learned")]
    for s in SEEDS:
        for f, shift in cross.items():
            rs.append(result(target, "cross", "cross-cultural (learned)", s,
                             evaluate(ref, _cand(shift, 100 * s + int(1e4 * f))), fraction=f,
                             vehicles=100 * f, km=50 * f, cumulants="learned"))
        for f, shift in localized.items():
            rs.append(result(target, "localized", "localized LSTM", s,
                             evaluate(ref, _cand(shift, 7 + 100 * s + int(1e4 * f))),
                             fraction=f, vehicles=100 * f, km=50 * f))
        for f in (*cross, 1.0):
            rs.append(result(target, "idm", "calibrated IDM", s,
                             evaluate(ref, _cand(idm, 3 + 100 * s + int(1e4 * f))),
                             fraction=f, vehicles=100 * f, km=50 * f))
    return rs


def _doc(results: list[dict[str, Any]], **kw: Any) -> dict[str, Any]:
    doc = {"metrics_version": 2, "dlirl_version": "test", "config": {}, "targets": ["china"],
           "culture_vectors": {"source": {}, "targets": {}}}
    doc.update(assemble(results, Settings(bootstrap=400, **kw)))
    return doc


def test_intervals_are_deterministic_and_hold_the_seed_mean() -> None:
    res = _results(3.0, {0.02: 1.0}, {1.0: 0.2})
    a, b = _doc(res), _doc(res)
    assert a["aggregates"] == b["aggregates"] and a["verdicts"] == b["verdicts"]
    stat = a["aggregates"]["china"]["cross-cultural (learned)"]["f=0.02"]["metrics"][
        "speed.mean_diff"]
    assert stat["n"] == 3 and stat["lo"] < stat["mean"] < stat["hi"]
    assert stat["mean"] == pytest.approx(1.0, abs=0.3)
    replay = a["aggregates"]["china"]["replay"]["none"]["metrics"]["wasserstein.vx"]
    assert replay["mean"] == replay["lo"] == replay["hi"] == 0.0


def test_intervals_shrink_with_more_egos() -> None:
    def width(n_egos: int) -> float:
        ref = _ref(n_egos)
        rs = [result("china", "direct", "direct (learned)", 0,
                     evaluate(ref, _cand(1.0, 5, n_egos, spread=1.5)), cumulants="learned")]
        boot = Bootstrap(rs, n=400, confidence=0.9)
        iv = boot.interval(("china", "direct (learned)", "none"), REGISTRY["speed.mean_diff"])
        assert iv is not None
        return iv[1] - iv[0]

    assert width(40) < 0.7 * width(8)


def test_equal_values_are_never_a_win() -> None:
    # cross-cultural drives exactly as direct deployment does
    ref = _ref()
    same = evaluate(ref, _cand(2.0, 1))
    rs = [result("china", "direct", "direct (learned)", 0, same, cumulants="learned")]
    rs += [result("china", "cross", "cross-cultural (learned)", s, same, fraction=0.02,
                  vehicles=2, km=1, cumulants="learned") for s in SEEDS]
    doc = _doc(rs)
    v = doc["verdicts"]["china"]["cross-cultural (learned)"]["f=0.02"]
    assert {x["vs_direct"] for x in v.values()} - {None} == {"indistinguishable"}
    assert v["wasserstein.vx"]["vs_direct"] == "indistinguishable"
    assert v["wasserstein.vx"]["vs_idm"] is None  # no IDM in this experiment


def test_a_clear_difference_is_better_or_worse() -> None:
    doc = _doc(_results(3.0, {0.02: 0.5}, {1.0: 0.5}))
    v = doc["verdicts"]["china"]["cross-cultural (learned)"]["f=0.02"]["speed.mean_diff"]
    assert v["vs_direct"] == "better"
    assert v["vs_idm"] == "better"  # IDM at 1.5 m/s
    d = doc["verdicts"]["china"]["direct (learned)"]["none"]["speed.mean_diff"]
    assert d["vs_direct"] is None and d["vs_localized_full"] == "worse"


def test_reduction_reached_interpolated_with_what_localized_needs() -> None:
    # speeds too fast by: cross 2.0 m/s at 1 %, 0.3 at 2 %; localized 1.0 at 50 %, 0.5 at 100 %
    doc = _doc(_results(3.0, {0.01: 2.0, 0.02: 0.3}, {0.5: 1.0, 1.0: 0.5}), margin=0.1)
    r = doc["data_dependence_reduction"]["china"]["learned"]["wasserstein.vx"]
    assert r["reached"] is True
    assert 0.01 < r["fraction"] <= 0.02
    assert r["km"] == pytest.approx(50 * r["fraction"])
    need = r["localized_needed"]
    assert need is not None and 0.5 < need["fraction"] <= 1.0
    assert r["percent"] == pytest.approx(100 * (1 - r["fraction"] / need["fraction"]))


def test_no_reduction_when_direct_is_as_good_as_recalibrated() -> None:
    doc = _doc(_results(0.5, {0.01: 0.5, 0.02: 0.5}, {1.0: 0.5}))
    r = doc["data_dependence_reduction"]["china"]["learned"]["wasserstein.vx"]
    assert r["reached"] is False and r["fraction"] is None
    assert "never better than direct" in r["note"]


def test_no_reduction_when_never_near_localized() -> None:
    doc = _doc(_results(3.0, {0.01: 2.5, 0.02: 2.0}, {1.0: 0.2}))
    r = doc["data_dependence_reduction"]["china"]["learned"]["wasserstein.vx"]
    assert r["reached"] is False and "not within 10 %" in r["note"]
    assert any("not reached" in s for s in doc["findings"]["china"])


def test_a_metric_constant_across_all_schemes_is_left_out() -> None:
    # one lane and no lane changes anywhere: lane-change metrics are 0 for every scheme
    headline = (*DEFAULT_HEADLINE, "lane_change.per_km_diff")
    res = _results(3.0, {0.02: 0.5}, {1.0: 0.5})
    agg = aggregate(Bootstrap(res, n=100, confidence=0.9))
    assert all(agg["china"][lab][a]["metrics"]["lane_change.per_km_abs_diff"]["mean"] == 0.0
               for lab in agg["china"] for a in agg["china"][lab])
    app = applicable_metrics(agg, headline)["china"]
    assert "lane_change.per_km_abs_diff" not in app
    assert "lane_change.per_km_diff" not in app
    assert "wasserstein.vx" in app
    doc = _doc(res, headline=headline)
    assert "lane_change.per_km_abs_diff" not in doc["data_dependence_reduction"]["china"][
        "learned"]


def test_one_lane_target_metrics_that_do_not_apply_are_absent() -> None:
    ref = _ref()
    rs = [result("i80", "direct", "direct (learned)", 0,
                 evaluate(ref, _cand(1.0, 1), target=ONE_LANE), cumulants="learned"),
          result("i80", "replay", "replay", 0, evaluate(ref, ref.copy(), target=ONE_LANE))]
    agg = aggregate(Bootstrap(rs, n=100, confidence=0.9))
    assert "lane_change.per_km_abs_diff" not in agg["i80"]["replay"]["none"]["metrics"]
    assert "lane_change.per_km_abs_diff" not in applicable_metrics(agg, DEFAULT_HEADLINE)["i80"]


def test_metrics_json_validates_and_refuses_timing() -> None:
    doc = _doc(_results(3.0, {0.01: 2.0, 0.02: 0.5}, {0.5: 1.0, 1.0: 0.5}))
    validate_metrics(doc)
    assert doc["headline_metrics"] == list(DEFAULT_HEADLINE)
    assert {"replay", "constant velocity"} <= set(doc["aggregates"]["china"])
    assert doc["metric_info"]["ade"] == {"unit": "m", "lower_is_better": True,
                                         "kind": "distance",
                                         "description": REGISTRY["ade"].description}
    doc["runs"][0]["sim_totals"] = {"wall_s": 1.0}
    with pytest.raises(jsonschema.ValidationError, match="timing"):
        validate_metrics(doc)
    del doc["runs"][0]["sim_totals"]
    doc["aggregates"]["china"]["replay"]["none"]["metrics"]["ade"].pop("lo")
    with pytest.raises(jsonschema.ValidationError):
        validate_metrics(doc)


def test_summary_first_columns_are_the_headline_set() -> None:
    headline = ("ade", "wasserstein.vx", "speed.mean_diff")
    doc = _doc(_results(3.0, {0.02: 0.5}, {1.0: 0.5}), headline=headline)
    rows = summary_rows(doc)
    assert len(rows) == sum(len(by) for by in doc["aggregates"]["china"].values())
    cols = list(rows[0])
    assert cols[:3] == ["target", "scheme", "amount"]
    assert cols[3:3 + len(headline)] == list(headline)
    replay = next(r for r in rows if r["scheme"] == "replay")
    assert replay["ade"] == 0.0
    text = _human({"summary": rows, "runs": len(doc["runs"]), "wall_s": 1.0,
                   "metrics": "m.json", "report": "r.html"})
    header = text.splitlines()[0]
    pos = [header.index(REGISTRY[m].short) for m in headline]
    assert header.index("amount") < pos[0] and pos == sorted(pos)


def test_collision_interval_is_the_exact_poisson_one_of_the_pooled_count() -> None:
    # 4 egos at 10..40 m/s over 24 steps of 0.2 s: 4.8 s x 100 m/s = 0.48 km; 3 at fault
    ref = drive([10.0, 20.0, 30.0, 40.0])
    run = evaluate_run(ref, ref, per_ego(ref, at_fault=[True, True, True, False]),
                       target=MULTI, one_step=None)
    doc = _doc([result("china", "direct", "direct (learned)", 0, run, cumulants="learned")])
    stat = doc["aggregates"]["china"]["direct (learned)"]["none"]["metrics"][
        "at_fault_collisions_per_100km"]
    lo, hi = poisson_interval(3, 0.9)
    assert stat["mean"] == pytest.approx(300 / 0.48)
    assert (stat["lo"], stat["hi"]) == pytest.approx((100 * lo / 0.48, 100 * hi / 0.48))


def test_at_fault_distance_to_the_log_has_the_shifted_poisson_interval() -> None:
    # as above, the log itself holding one at-fault overlap (found by its replay): 1 / 0.48 km
    ref = drive([10.0, 20.0, 30.0, 40.0])
    run = evaluate_run(ref, ref, per_ego(ref, at_fault=[True, True, True, False]),
                       target=MULTI, one_step=None,
                       reference_per_ego=per_ego(ref, at_fault=[False, True, False, False]))
    doc = _doc([result("china", "direct", "direct (learned)", 0, run, cumulants="learned")])
    stat = doc["aggregates"]["china"]["direct (learned)"]["none"]["metrics"][
        "at_fault_collisions_per_100km_abs_diff"]
    lo, hi = poisson_interval(3, 0.9)
    assert lo < 1 < hi  # the log's rate lies inside the rollout's interval
    assert stat["mean"] == pytest.approx(200 / 0.48)
    assert (stat["lo"], stat["hi"]) == pytest.approx((0.0, 100 * (hi - 1) / 0.48))


def test_the_smallest_amount_finding_says_plainly_whether_cross_beats_direct_and_idm() -> None:
    # speeds 3 m/s off the log for direct and IDM, 0.2 m/s for cross: it beats both
    beats = _doc(_results(3.0, {0.01: 0.2, 0.02: 0.2}, {1.0: 0.2}, idm=3.0))["findings"]["china"]
    assert any(s.startswith("At 1 % of the target data, cross-cultural (learned) beats both")
               for s in beats), beats
    # cross as far off as direct deployment: the finding says it does not beat it
    same = _doc(_results(0.5, {0.01: 0.5, 0.02: 0.5}, {1.0: 0.5}))["findings"]["china"]
    line = next(s for s in same if s.startswith("At 1 % of the target data"))
    assert "does not beat" in line and "beats both" not in line, line
