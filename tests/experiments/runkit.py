"""Stand-in runs for the tests of run_all (test_run_all.py, test_ray_cluster.py): each writes
its result.json through the workspace as execute_run does, so that retrying and skipping are
tested without training or simulating anything. The pool's workers import this module (spawn
passes them sys.path), the Ray cluster's nodes from their PYTHONPATH."""

from __future__ import annotations

import os
import time
from pathlib import Path

from dlirl.experiments.runner import Context, RunResult, RunSpec, run_key
from dlirl.io import write_json


def context(out: Path) -> Context:
    return Context(out=out, cultures={"china": ("ds", "feats", False)}, archetypes={},
                   egos={"china": ["r/1"]}, train={}, sim={}, targets={})


def spec_of(seed: int) -> RunSpec:
    return RunSpec("china", "localized", None, None, 1.0, None, seed)


def specs(n: int) -> list[RunSpec]:
    return [spec_of(seed) for seed in range(n)]


def result(spec: RunSpec, ctx: Context) -> RunResult:
    return RunResult(spec=spec, label=spec.label, key=run_key(spec, ctx),
                     amount={"fraction": spec.fraction, "vehicles": 1, "km": 0.5,
                             "samples": 10},
                     metrics={"ade": float(spec.seed)}, ego_stats={}, comparison={},
                     sim_totals={}, one_step=None)


def execute(spec: RunSpec, ctx: Context) -> RunResult:
    """A stand-in run: logs that it ran; the run of seed ``ctx.sim['die_seed']`` kills its
    process on its first attempt (``ctx.sim['die_times']`` attempts), then finishes. It dies
    once the runs of ``ctx.sim['wait_for']`` have finished: none is cut off in another worker
    (the pool ends them all when one dies), so that each runs exactly once."""
    log = ctx.out / "executed.log"
    with log.open("a") as fh:  # O_APPEND: one whole line per execution, also across processes
        fh.write(f"{spec.seed}\n")
    if spec.seed == ctx.sim.get("die_seed"):
        marks = ctx.out / f"died-{spec.seed}"
        died = int(marks.read_text()) if marks.exists() else 0
        if died < int(ctx.sim.get("die_times", 1)):
            marks.write_text(str(died + 1))
            others = [ctx.run_dir(spec_of(s)).result for s in ctx.sim.get("wait_for", [])]
            deadline = time.monotonic() + 60.0
            while not all(p.is_file() for p in others) and time.monotonic() < deadline:
                time.sleep(0.02)
            os._exit(3)  # the worker process dies: no exception reaches the pool
    res = result(spec, ctx)
    write_json(ctx.run_dir(spec).result, res.to_json())
    return res


def executed(out: Path) -> list[int]:
    return sorted(int(x) for x in (out / "executed.log").read_text().split())
