"""A small experiment end to end (tiny SUMO cultures, one seed): metrics JSON against its
schema, every figure in the report, the replay floor, identical bytes from identical runs,
resuming without redoing finished runs, and the Ray backend giving the same metrics as the
local pool."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dlirl.experiments import runner
from dlirl.experiments.config import ExperimentConfig, parse_config
from dlirl.experiments.metric_registry import DEFAULT_HEADLINE
from dlirl.experiments.runner import run_experiment
from dlirl.experiments.schema import validate_metrics
from dlirl.report.html import FIGURES, write_report

pytestmark = pytest.mark.slow

TINY = {
    "name": "tiny",
    "seeds": [0],
    "source": {"preset": "germany", "minutes": 2},
    "targets": [{"preset": "china", "minutes": 2}],
    "schemes": {"cross_cultural": [0.05], "cumulants": ["learned", "state"],
                "localized": [0.5, 1.0], "idm": [1.0], "ablations": [], "vehicles": [2]},
    "train": {"archetype_epochs": 1, "localized_epochs": 1},
    "sim": {"egos": 4},
}


@pytest.fixture(scope="module")
def cfg() -> ExperimentConfig:
    return parse_config(TINY)


@pytest.fixture(scope="module")
def finished(cfg: ExperimentConfig, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("exp")
    run_experiment(cfg, out, workers=1, progress=False, report=write_report)
    return out


def _run_metrics(doc: dict[str, Any]) -> dict[str, dict[str, float]]:
    return {r["key"]: r["metrics"] for r in doc["runs"]}


def test_metrics_json_matches_schema_and_plan(finished: Path, cfg: ExperimentConfig) -> None:
    doc = json.loads((finished / "metrics.json").read_text())
    validate_metrics(doc)
    assert len(doc["runs"]) == len(runner.plan_runs(cfg))
    labels = set(doc["aggregates"]["china"])
    assert {"direct (learned)", "cross-cultural (state)", "localized LSTM",
            "calibrated IDM"} <= labels
    cross = [r for r in doc["runs"] if r["run"]["scheme"] == "cross"]
    # the amounts are given in vehicles and kilometres too
    assert all(r["amount"]["vehicles"] >= 1 and r["amount"]["km"] > 0 for r in cross)
    assert set(doc["data_dependence_reduction"]["china"]) == {"learned", "state"}


#: The replay scheme drives the log and is measured by the same code as the reference drives:
#: its headline metrics are 0 up to float rounding.
REPLAY_TOLERANCE = 1e-6
TIMING_KEYS = {"wall_s", "ego_steps_per_s", "km_per_s"}


def _keys(obj: Any) -> set[str]:
    if isinstance(obj, dict):
        return set(obj) | set().union(*(_keys(v) for v in obj.values()))
    if isinstance(obj, list):
        return set().union(*(_keys(v) for v in obj))
    return set()


def test_replay_is_the_floor_and_the_references_are_in_metrics(finished: Path) -> None:
    doc = json.loads((finished / "metrics.json").read_text())
    assert {"replay", "constant velocity"} <= set(doc["aggregates"]["china"])
    runs = {r["label"]: r for r in doc["runs"]}
    replay, cv = runs["replay"]["metrics"], runs["constant velocity"]["metrics"]
    measured = [m for m in DEFAULT_HEADLINE if m in replay]
    assert {"wasserstein.vx", "wasserstein.ax", "time_headway.wasserstein", "ade"} <= set(measured)
    for m in measured:
        assert abs(replay[m]) <= REPLAY_TOLERANCE, m
    # constant velocity leaves the log: tens of metres of ADE on these 2-minute drives
    assert cv["ade"] > 1.0 and cv["wasserstein.ax"] > 0.01
    assert runs["replay"]["amount"]["vehicles"] == 0  # no target data
    assert "realism.composite" in replay  # K = 8 stochastic rollouts (the default)


def test_no_distribution_metric_is_constant_across_the_schemes(finished: Path) -> None:
    # A metric that every scheme scores alike measures nothing (time headway did, before the
    # rollouts carried gaps): metrics.json leaves such metrics out of applicable_metrics, and
    # these must never be among them on a target with traffic, lanes and lateral data.
    doc = json.loads((finished / "metrics.json").read_text())
    must_vary = {"wasserstein.vx", "wasserstein.ax", "ttc.paper_wasserstein",
                 "time_headway.wasserstein", "styles.rmse", "ade"}
    assert must_vary <= set(doc["applicable_metrics"]["china"])
    values = {m: {r["metrics"].get(m) for r in doc["runs"]} for m in must_vary}
    assert all(len(v) > 1 for v in values.values()), values


def test_rollouts_and_reference_drives_carry_headways(finished: Path) -> None:
    import pandas as pd

    from dlirl.sim.drives import DRIVES_COLUMNS

    ref = pd.read_parquet(finished / "cache" / "reference" / "china.parquet")
    assert tuple(ref.columns) == DRIVES_COLUMNS
    # the localized LSTM at 100 % (glob order is the file system's; a 2-vehicle model may
    # fall back beyond the sensing range, which is driving, not what this test is about)
    run = next(p for p in sorted((finished / "runs").glob("*/result.json"))
               if json.loads(p.read_text())["run"]["scheme"] == "localized"
               and json.loads(p.read_text())["run"].get("fraction") == 1.0)
    tracks = pd.read_parquet(run.parent / "rollouts" / "tracks.parquet")
    for df in (ref, tracks):
        has = df["thw"].notna()
        assert has.mean() > 0.5  # most frames follow a leader within the sensing range
        assert (df.loc[has, "vx"] > 1.0).all() and df.loc[has, "gap_front"].notna().all()
        np.testing.assert_allclose(df.loc[has, "thw"], df.loc[has, "gap_front"] / df.loc[has, "vx"])


def test_no_timing_in_results_and_identical_runs_give_identical_bytes(
        finished: Path, cfg: ExperimentConfig, tmp_path: Path) -> None:
    doc = json.loads((finished / "metrics.json").read_text())
    assert not TIMING_KEYS & _keys(doc)
    ctx = runner.prepare(cfg, finished, progress=False)  # all cached
    spec = next(s for s in runner.plan_runs(cfg) if s.scheme == "localized")
    first = finished / "runs" / runner.run_key(spec, ctx)
    assert not TIMING_KEYS & _keys(json.loads((first / "result.json").read_text()))
    assert json.loads((first / "timing.json").read_text())["run_wall_s"] > 0
    shutil.copytree(finished / "cache" / "reference", tmp_path / "cache" / "reference")
    runner.execute_run(spec, dataclasses.replace(ctx, out=tmp_path))  # trains the LSTM again
    second = tmp_path / "runs" / runner.run_key(spec, ctx)
    assert (second / "result.json").read_bytes() == (first / "result.json").read_bytes()
    assert (second / "rollouts" / "totals.json").read_bytes() == (
        first / "rollouts" / "totals.json").read_bytes()


def test_report_has_every_figure(finished: Path) -> None:
    page = (finished / "report.html").read_text()
    for fid in FIGURES:
        assert f"id='fig-{fid}" in page, fid
    # self-contained: figures are embedded, nothing is fetched
    assert page.count("data:image/png;base64,") >= len(FIGURES)
    assert "http://" not in page and "https://" not in page
    assert "Data-dependence reduction" in page


def test_interrupted_experiment_resumes_without_redoing_runs(
        cfg: ExperimentConfig, finished: Path, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "exp"
    shutil.copytree(finished / "cache", out / "cache")  # cultures/archetypes as prepared
    real = runner.execute_run
    calls: list[str] = []

    def interrupted(spec: runner.RunSpec, ctx: runner.Context) -> runner.RunResult:
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(spec.label)
        return real(spec, ctx)

    monkeypatch.setattr(runner, "execute_run", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_experiment(cfg, out, workers=1, progress=False)
    assert len(list((out / "runs").glob("*/result.json"))) == 2

    resumed: list[str] = []

    def counting(spec: runner.RunSpec, ctx: runner.Context) -> runner.RunResult:
        resumed.append(spec.label)
        return real(spec, ctx)

    monkeypatch.setattr(runner, "execute_run", counting)
    doc = run_experiment(cfg, out, workers=1, progress=False)
    assert len(resumed) == len(runner.plan_runs(cfg)) - 2
    assert _run_metrics(doc) == _run_metrics(json.loads((finished / "metrics.json").read_text()))


def test_ray_backend_gives_the_local_metrics(cfg: ExperimentConfig, finished: Path,
                                             tmp_path: Path) -> None:
    import ray

    out = tmp_path / "exp"
    shutil.copytree(finished / "cache", out / "cache")
    try:
        doc = run_experiment(cfg, out, backend="ray", workers=2, progress=False)
    finally:
        ray.shutdown()
    assert _run_metrics(doc) == _run_metrics(json.loads((finished / "metrics.json").read_text()))


def test_a_localized_seed_ensemble_runs_and_its_first_member_is_the_single_lstm(
        finished: Path, cfg: ExperimentConfig, tmp_path: Path) -> None:
    """[train] localized_ensemble = K: the localized run trains K LSTMs of seeds S..S+K-1 on
    its vehicles and drives them as one policy; member S is the run's single LSTM, and the
    default K = 1 leaves the run keys (the caches) as they were."""
    from dlirl.models.checkpoint import load_policy
    from dlirl.models.ensemble import member_folder
    from dlirl.models.policy import EnsemblePolicy

    ctx = runner.prepare(cfg, finished, progress=False)  # all cached
    spec = next(s for s in runner.plan_runs(cfg) if s.scheme == "localized"
                and s.fraction == 1.0)
    single = finished / "runs" / runner.run_key(spec, ctx)
    assert runner.run_key(spec, dataclasses.replace(
        ctx, train={**ctx.train, "localized_ensemble": 1})) == single.name
    pair = dataclasses.replace(ctx, out=tmp_path, train={**ctx.train, "localized_ensemble": 2})
    shutil.copytree(finished / "cache" / "reference", tmp_path / "cache" / "reference")
    res = runner.execute_run(spec, pair)
    run = tmp_path / "runs" / runner.run_key(spec, pair)
    assert run.name != single.name
    policy = load_policy(run / "model")
    assert isinstance(policy, EnsemblePolicy) and len(policy.members) == 2
    assert (run / "model" / member_folder(0) / "model.json").read_bytes() == (
        single / "model" / "model.json").read_bytes()
    first = json.loads((single / "result.json").read_text())["metrics"]
    assert res.metrics["ade"] != first["ade"]  # the pair drives otherwise than its first member
