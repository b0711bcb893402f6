"""``dlirl experiment --plan``: run counts, sizes and the wall-time estimate, by hand on made-up
rates, against the demo's measured wall time, and on the paper's configs without their data."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import pytest

from dlirl.cli import main
from dlirl.experiments.config import load_config, parse_config
from dlirl.experiments.plan import culture_size, load_rates, plan_experiment

CONFIGS = Path(str(resources.files("dlirl.experiments") / "configs"))
#: `./run demo` of 2026-12-15 07:28-07:37 UTC (BENCHMARKS.md): 8 min 23 s wall, 2 workers.
DEMO_WALL_S = 503.0

RATES = {
    "measured": "by hand", "machine": "none", "sample_yield": 1.0,
    "features_rows_per_s": 1000.0, "ingest_rows_per_s": 500.0,
    "archetype_sample_epochs_per_s": {"small": 100.0, "paper": 50.0},
    "reference_s_per_ego_step": 0.01, "finish_s_per_run": 1.0, "presets": {}, "builtin": {},
    "nominal": {"highd": {"rows": 10000, "vehicles": 100, "km": 50.0, "frame_rate": 5.0,
                          "bytes_per_row": 10}},
    "runs": {"cross": {"fit_s": 1.0, "fit_s_per_sample": 0.01, "simulate_s_per_ego_step": 0.001,
                       "realism_s_per_ego_step": 0.0, "other_s": 0.0},
             "localized": {"fit_s": 2.0, "fit_s_per_sample": 0.001,
                           "simulate_s_per_ego_step": 0.002, "realism_s_per_ego_step": 0.0,
                           "other_s": 0.0}},
}
HAND = {
    "seeds": [0], "test_share": 0.3,
    "source": {"name": "src", "raw": "nowhere/src", "format": "highd"},
    "targets": [{"name": "tgt", "raw": "nowhere/tgt", "format": "highd"}],
    "schemes": {"replay": False, "constant_velocity": False, "direct": False,
                "cross_cultural": [0.5], "cumulants": ["learned"], "localized": [1.0],
                "idm": [], "ablations": []},
    "train": {"archetype_epochs": 2, "localized_epochs": 3},
    "sim": {"egos": 0}, "metrics": {"realism_rollouts": 0},
}


def test_estimate_by_hand_on_made_up_rates() -> None:
    plan = plan_experiment(parse_config(HAND, check_paths=False), workers=2, rates=RATES)
    # 10,000 rows at 5 Hz = 10,000 samples; 60 % train (test 0.3, val 0.1), 30 % test
    assert [c["samples"] for c in plan["cultures"]] == [10000, 10000]
    assert plan["missing"] == ["nowhere/src", "nowhere/tgt"]
    e = plan["estimate_s"]
    assert e["prepare"] == pytest.approx(2 * (10000 / 500 + 10000 / 1000))  # ingest + features
    assert e["archetypes"] == pytest.approx(6000 * 2 / 100)
    assert e["references"] == pytest.approx(3000 * 0.01)
    # cross at 0.5: 1 + 0.01 * 3000 + 0.001 * 3000; localized: 2 + 0.001 * 3 * 6000 + 0.002 * 3000
    assert e["runs"] == pytest.approx((34.0 + 26.0) / 2)
    assert e["metrics_report"] == pytest.approx(2.0)
    assert e["total"] == pytest.approx(60 + 120 + 30 + 30 + 2)
    groups = {g["scheme"]: g for g in plan["groups"]}
    assert groups["cross-cultural (learned)"]["samples"] == 3000
    assert groups["cross-cultural (learned)"]["km"] == pytest.approx(50 * 0.6 * 0.5)
    assert groups["localized LSTM"]["km"] == pytest.approx(50 * 0.6)
    assert plan["simulated_km_per_run"] == {"tgt": 15.0}


def test_a_localized_ensemble_of_k_is_estimated_at_k_times_the_fit_and_the_drive() -> None:
    base = plan_experiment(parse_config(HAND, check_paths=False), workers=1, rates=RATES)
    cfg = parse_config({**HAND, "train": {**HAND["train"], "localized_ensemble": 3}},
                       check_paths=False)
    plan = plan_experiment(cfg, workers=1, rates=RATES)
    # localized: 2 + 3 members x (0.001 x 3 epochs x 6000 samples + 0.002 x 3000 ego-steps)
    assert plan["estimate_s"]["runs"] - base["estimate_s"]["runs"] == pytest.approx(
        (2 + 3 * (18 + 6)) - (2 + 18 + 6))


def test_raw_file_is_sized_by_its_bytes(tmp_path: Path) -> None:
    raw = tmp_path / "01_tracks.csv"
    raw.write_bytes(b"x" * 2500)
    cfg = parse_config({**HAND, "source": {"name": "src", "raw": str(raw), "format": "highd"}},
                       check_paths=False)
    size = culture_size(cfg.source, RATES)
    assert (size.rows, size.vehicles, size.km, size.basis) == (250, 2.5, 1.25, "file size")
    assert size.missing is None


def test_demo_plan_counts_its_runs_and_its_wall_within_a_factor_of_two() -> None:
    cfg = load_config(CONFIGS / "demo.toml")
    plan = plan_experiment(cfg, workers=2)
    assert plan["runs"] == 99 == sum(g["runs"] for g in plan["groups"])
    assert plan["missing"] == []
    assert DEMO_WALL_S / 2 <= plan["estimate_s"]["total"] <= DEMO_WALL_S * 2
    # the rates say when and where they were measured
    assert load_rates()["measured"].startswith("2026-")


@pytest.mark.parametrize("name", ["paper.toml", "paper-ad4che.toml", "paper-ngsim.toml"])
def test_paper_configs_plan_without_their_data(name: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    cfg = load_config(CONFIGS / name, check_paths=False)
    assert (cfg.train.encoder, cfg.train.feature_schema, len(cfg.seeds)) == ("paper", "paper", 50)
    assert main(["experiment", str(CONFIGS / name), "--plan", "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)
    # per target: replay, constant velocity, direct once; 2 cross + 6 localized fractions x 50
    assert plan["runs"] == 2 * (3 + 8 * 50)
    assert len(plan["missing"]) == 3 and all(not Path(m).exists() for m in plan["missing"])
    assert plan["estimate_s"]["total"] > 3600  # far beyond the demo: hours on two cores


def test_plan_needs_no_out_but_a_run_does(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["experiment", str(CONFIGS / "demo.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["dlirl: error: experiment: -o/--out is required (or give --plan)"]
    assert main(["experiment", str(CONFIGS / "demo.toml"), "--plan"]) == 0
    out = capsys.readouterr().out
    assert "99 runs" in out and "estimated wall time" in out
