"""A small experiment end to end (tiny SUMO cultures, one seed): metrics JSON against its
schema, every figure in the report, resuming without redoing finished runs, and the Ray
backend giving the same metrics as the local pool."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest

from dlirl.experiments import runner
from dlirl.experiments.config import ExperimentConfig, parse_config
from dlirl.experiments.runner import run_experiment
from dlirl.experiments.schema import validate_metrics
from dlirl.report.html import FIGURES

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
    run_experiment(cfg, out, workers=1, progress=False)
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

    def interrupted(spec: runner.RunSpec, ctx: runner.Context) -> dict[str, Any]:
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(spec.label)
        return real(spec, ctx)

    monkeypatch.setattr(runner, "execute_run", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_experiment(cfg, out, workers=1, progress=False)
    assert len(list((out / "runs").glob("*/result.json"))) == 2

    resumed: list[str] = []

    def counting(spec: runner.RunSpec, ctx: runner.Context) -> dict[str, Any]:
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
