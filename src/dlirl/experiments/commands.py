"""``dlirl experiment`` and ``dlirl demo``."""

from __future__ import annotations

import argparse
import time
from importlib import resources
from pathlib import Path
from typing import Any

from dlirl.cliutil import POSITIVE_INT, add_json_flag, emit, output
from dlirl.errors import ConfigError
from dlirl.experiments.config import load_config
from dlirl.experiments.metric_registry import DEFAULT_HEADLINE, REGISTRY
from dlirl.experiments.workspace import Workspace

DEMO_CONFIG = "demo.toml"

#: Diagnostics shown after the headline set in the summary table.
SUMMARY_DIAGNOSTICS = ("one_step.rmse_ax", "one_step.rmse_ay")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("experiment", help="run a deployment comparison from a TOML config")
    p.add_argument("config", type=Path, help="experiment TOML (see docs/experiments.md)")
    p.add_argument("-o", "--out", type=Path, default=None,
                   help="experiment folder (resumes; required unless --plan)")
    p.add_argument("--plan", action="store_true",
                   help="print the runs, samples, km and an estimated wall time; run nothing "
                   "(dataset paths may be missing)")
    _runner_flags(p)
    p.set_defaults(func=_experiment)
    d = sub.add_parser("demo", help="the main job: germany -> china, usa and NGSIM I-80")
    d.add_argument("-o", "--out", type=Path, default=Path("demo-out"),
                   help="experiment folder (default: demo-out; resumes)")
    _runner_flags(d)
    d.set_defaults(func=_demo)


def _runner_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--workers", type=POSITIVE_INT, default=None, help="processes (default: 2)")
    p.add_argument("--address", default=None, help="Ray cluster address (default: local Ray)")
    p.add_argument("--device", choices=("cpu", "cuda", "auto"), default=None,
                   help="where torch trains and infers (default: the config's [train] device, "
                   "else cpu)")
    p.add_argument("--force", action="store_true",
                   help="write into OUT even if it is a non-empty folder that is not a dlirl "
                   "experiment (nothing in it is deleted; docs/safety.md)")
    add_json_flag(p)


def _run(config_path: Path, args: argparse.Namespace) -> int:
    from dlirl.experiments.runner import run_experiment
    from dlirl.report.html import write_report

    output(args, "experiment", config_path, attr="out")  # resumes its own folder only
    cfg = load_config(config_path)  # validated before any run starts
    if args.device is not None:
        cfg = cfg.model_copy(update={"train": cfg.train.model_copy(
            update={"device": args.device})})
    t0 = time.perf_counter()
    metrics = run_experiment(cfg, args.out, backend=args.backend, workers=args.workers,
                             address=args.address, progress=True, report=write_report)
    wall = time.perf_counter() - t0
    ws = Workspace(args.out)
    out = {"report": str(ws.report), "metrics": str(ws.metrics),
           "wall_s": round(wall, 1), "runs": len(metrics["runs"]),
           "summary": summary_rows(metrics)}
    emit(out, args, _human)
    return 0


def _experiment(args: argparse.Namespace) -> int:
    if args.plan:
        from dlirl.experiments.plan import human, plan_experiment

        cfg = load_config(args.config, check_paths=False)
        emit(plan_experiment(cfg, workers=args.workers or 2), args, human)
        return 0
    if args.out is None:
        raise ConfigError("experiment: -o/--out is required (or give --plan)")
    return _run(args.config, args)


def _demo(args: argparse.Namespace) -> int:
    with resources.as_file(resources.files("dlirl.experiments") / "configs" / DEMO_CONFIG) as p:
        return _run(Path(p), args)


def summary_columns(metrics: dict[str, Any]) -> list[str]:
    """The metric columns of the summary: the headline set first, then the diagnostics."""
    head = list(metrics.get("headline_metrics") or DEFAULT_HEADLINE)
    return head + [m for m in SUMMARY_DIAGNOSTICS if m not in head]


def summary_rows(metrics: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per target x scheme x amount: the headline metrics' means (None where a metric
    does not apply), the diagnostics, then the amount of target data."""
    cols = summary_columns(metrics)
    rows = []
    for target, by_label in metrics["aggregates"].items():
        for label, by_amount in by_label.items():
            for akey, v in by_amount.items():
                row: dict[str, Any] = {"target": target, "scheme": label, "amount": akey}
                for m in cols:
                    stat = v["metrics"].get(m)
                    row[m] = None if stat is None else stat["mean"]
                row["vehicles"], row["km"] = v["vehicles"], v["km"]
                rows.append(row)
    return rows


def _human(out: dict[str, Any]) -> str:
    rows = out["summary"]
    cols = [c for c in (rows[0] if rows else {}) if c not in
            ("target", "scheme", "amount", "vehicles", "km")]
    cols = [c for c in cols if any(r[c] is not None for r in rows)]
    heads = [REGISTRY[c].short if c in REGISTRY and REGISTRY[c].short else c for c in cols]
    width = max([10, *(len(h) for h in heads)])
    head = f"{'target':<10} {'scheme':<28} {'amount':<9} " + " ".join(
        f"{h:>{width}}" for h in heads) + f" {'veh':>5} {'km':>7}"
    lines = [head, "-" * len(head)]
    for r in rows:
        vals = " ".join(f"{r[c]:>{width}.4g}" if r[c] is not None else f"{'-':>{width}}"
                        for c in cols)
        lines.append(f"{r['target']:<10} {r['scheme']:<28} {r['amount']:<9} {vals} "
                     f"{r['vehicles']:>5.0f} {r['km']:>7.2f}")
    lines += ["", "columns: " + ", ".join(cols) + " (lower is better; signed: closer to 0)",
              f"{out['runs']} runs in {out['wall_s']} s",
              f"metrics: {out['metrics']}", f"report:  {out['report']}"]
    return "\n".join(lines)
