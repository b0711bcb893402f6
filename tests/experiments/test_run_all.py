"""The experiment folder (Workspace), the run records (RunResult) and run_all's handling of
workers that die: a run whose worker process dies is run again, a finished run never is. The
runs are the stand-ins of runkit.py."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import runkit

from dlirl.errors import DataFormatError, DlirlError
from dlirl.experiments import runner
from dlirl.experiments.runner import Context, RunResult, RunSpec, run_all, run_key
from dlirl.experiments.workspace import Workspace
from dlirl.io import write_json

#: result.json as the runner wrote it before RunResult existed (key order included).
OLD_RESULT: dict[str, Any] = {
    "run": {"target": "china", "scheme": "cross", "cumulants": "learned", "mode": "w",
            "fraction": 0.05, "vehicles": None, "seed": 0, "agents": "log"},
    "label": "cross-cultural (learned)", "key": "0123456789abcdef",
    "amount": {"fraction": 0.05, "vehicles": 3, "km": 1.25, "samples": 412},
    "metrics": {"ade": 2.5, "wasserstein.vx": 0.125, "realism.composite": None},
    "ego_stats": {"ego": ["r/1", "r/2"], "ade": [2.0, 3.0]},
    "comparison": {"speed": {"wasserstein": 0.5}},
    "sim_totals": {"ego_runs": 2, "collisions": 0},
    "w": {"ax": [0.25] * 12, "ay": [-0.5] * 12},
    "one_step": {"rmse_ax": 0.75, "rmse_ay": 0.0625},
}


def _never(spec: RunSpec, ctx: Context) -> RunResult:
    raise AssertionError(f"run {spec} executed")


# ---------------------------------------------------------------------------- records
def test_run_result_writes_the_result_json_it_reads() -> None:
    res = RunResult.from_json(json.loads(json.dumps(OLD_RESULT)))
    assert res.spec == RunSpec("china", "cross", "learned", "w", 0.05, None, 0, "log")
    assert res.w == OLD_RESULT["w"] and res.one_step == OLD_RESULT["one_step"]
    assert json.dumps(res.to_json(), indent=2) == json.dumps(OLD_RESULT, indent=2)
    # a reference scheme: no w, no one-step error (null), the keys in the same order
    ref = {**{k: v for k, v in OLD_RESULT.items() if k != "w"}, "one_step": None}
    assert list(RunResult.from_json(ref).to_json().items()) == list(ref.items())


def test_a_broken_result_json_names_the_file_and_the_key(tmp_path: Path) -> None:
    path = tmp_path / "result.json"
    path.write_text(json.dumps({k: v for k, v in OLD_RESULT.items() if k != "amount"}))
    with pytest.raises(DataFormatError, match=r"result\.json.*no 'amount'"):
        RunResult.read(path)


# -------------------------------------------------------------------------- workspace
def test_the_workspace_finds_a_folder_written_before(tmp_path: Path) -> None:
    """The layout as the runner spelled it before the Workspace: the same paths, and its
    finished run is taken from the folder, byte for byte, without running it."""
    out = tmp_path / "exp"
    ctx = runkit.context(out)
    spec = runkit.specs(1)[0]
    key = run_key(spec, ctx)
    run = out / "runs" / key
    run.mkdir(parents=True)
    text = json.dumps({**OLD_RESULT, "run": spec.to_json(), "key": key}, indent=2) + "\n"
    (run / "result.json").write_text(text)
    ws = Workspace(out)
    assert ws.run(key).result == run / "result.json"
    assert ws.run(key).tracks == run / "rollouts" / "tracks.parquet"
    assert ws.run(key).profile == run / "profile.json"
    assert ws.run(key).timing == run / "timing.json"
    assert ws.run_staging_model(key) == out / "runs" / f".{key}.model"
    assert ws.finished_runs() == [ws.run(key)]
    assert (ws.config, ws.metrics, ws.report, ws.timing) == (
        out / "config.json", out / "metrics.json", out / "report.html", out / "timing.json")
    ref = ws.cache.reference("china")
    assert (ref.drives, ref.per_ego, ref.profile, ref.key) == tuple(
        out / "cache" / "reference" / f"china{s}"
        for s in (".parquet", ".per_ego.parquet", ".json", ".key"))
    assert ws.cache.culture("k") == out / "cache" / "cultures" / "k"
    assert ws.cache.features("k").split("test") == out / "cache" / "features" / "k" / "test.npz"
    assert ws.cache.features("k").vehicles == out / "cache" / "features" / "k" / "vehicles.json"
    assert ws.cache.archetype("k") == out / "cache" / "archetypes" / "k"
    (res,) = run_all([spec], ctx, progress=False, execute=_never)
    assert res.metrics == OLD_RESULT["metrics"] and res.key == key
    write_json(tmp_path / "again.json", res.to_json())
    assert (tmp_path / "again.json").read_text() == text


# ------------------------------------------------------------------------- dying runs
def test_pool_retries_a_run_whose_worker_dies_and_never_redoes_finished_runs(
        tmp_path: Path) -> None:
    ctx = runkit.context(tmp_path)
    ctx.sim.update(die_seed=2, wait_for=[0, 1, 3])
    specs = runkit.specs(5)
    runkit.execute(specs[4], ctx)  # finished before: never run again
    (tmp_path / "executed.log").unlink()
    results = run_all(specs, ctx, workers=2, progress=False, execute=runkit.execute)
    assert [r.metrics["ade"] for r in results] == [0.0, 1.0, 2.0, 3.0, 4.0]
    # seed 2 died once and ran again; the others ran once (a run whose future the break
    # took after it had finished is read from its folder), the finished one not at all
    assert runkit.executed(tmp_path) == [0, 1, 2, 2, 3]
    assert len(Workspace(tmp_path).finished_runs()) == 5


def test_pool_gives_up_on_a_run_that_always_kills_its_worker(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(runner, "RUN_RETRIES", 1)
    ctx = runkit.context(tmp_path)
    ctx.sim.update(die_seed=1, die_times=99, wait_for=[0])
    with pytest.raises(DlirlError, match=r"died 2 times running: china localized LSTM seed 1"):
        run_all(runkit.specs(2), ctx, workers=2, progress=False, execute=runkit.execute)
    assert (tmp_path / "died-1").read_text() == "2"  # the first attempt and one retry
    assert [r.key for r in Workspace(tmp_path).finished_runs()] == [
        run_key(runkit.specs(2)[0], ctx)]
