"""``dlirl report OUT``: re-render an experiment's report from its metrics.json."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from dlirl.cliutil import add_json_flag, emit


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("report", help="re-render OUT/report.html from OUT/metrics.json")
    p.add_argument("out", type=Path, help="experiment folder (made by dlirl experiment)")
    add_json_flag(p)
    p.set_defaults(func=_report)


def _report(args: argparse.Namespace) -> int:
    from dlirl.report.html import render_report

    path = render_report(args.out)
    emit({"report": str(path)}, args, _human)
    return 0


def _human(out: dict[str, Any]) -> str:
    return f"report: {out['report']}"
