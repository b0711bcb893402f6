"""Small helpers shared by the command modules: JSON or human output, checked numbers,
the output check."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

from dlirl.io import check_output


def add_json_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print machine-readable JSON on stdout")


def add_force_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true",
                   help="replace the output even if it is not a dlirl output of this kind "
                   "(never an input or the current folder; docs/safety.md)")


def add_output_flags(p: argparse.ArgumentParser, help: str, *, long: str = "--output",
                     required: bool = True, **kw: Any) -> None:
    """``-o`` / ``long``, what the command writes (``kw``: metavar, type), and ``--force``
    beside it: ``output`` below checks the two together."""
    p.add_argument("-o", long, required=required, help=help, **kw)
    add_force_flag(p)


def output(args: argparse.Namespace, kind: str, *inputs: str | Path | None,
           attr: str = "output", flag: str = "-o") -> Path:
    """``args.<attr>`` checked by ``dlirl.io.check_output`` against the command's inputs."""
    return check_output(getattr(args, attr), kind, inputs=inputs,
                        force=getattr(args, "force", False), flag=flag)


T = TypeVar("T")


def progress_bar(items: Iterable[T], enabled: bool, *, desc: str, unit: str) -> Iterable[T]:
    """``items`` behind a tqdm bar on stderr where ``enabled``, else ``items`` as they are;
    tqdm is imported only then (its import costs more than a small command's work)."""
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit=unit, file=sys.stderr)


def fmt(x: Any, spec: str = ".3g") -> str:
    """``format(x, spec)``, "n/a" for a missing value (the human summaries)."""
    return "n/a" if x is None else format(x, spec)


def emit(result: Any, args: argparse.Namespace, human: Callable[[Any], str] | None = None) -> None:
    """Print ``result`` as JSON with --json, else as the human text ``human(result)``."""
    if getattr(args, "json", False) or human is None:
        json.dump(result, sys.stdout, indent=2, default=str)
        sys.stdout.write("\n")
    else:
        print(human(result))


def number(cast: Callable[[str], float], what: str,
           ok: Callable[[float], bool]) -> Callable[[str], Any]:
    """An argparse ``type``: ``cast(text)`` that must satisfy ``ok``, else one line
    ``argument --flag: expected WHAT, got 'TEXT'``."""
    def parse(text: str) -> Any:
        try:
            value = cast(text)
        except (ValueError, OverflowError):
            value = None
        if value is None or not ok(value):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    parse.__name__ = what
    return parse


POSITIVE_INT = number(int, "a whole number >= 1", lambda v: v >= 1)
COUNT = number(int, "a whole number >= 0", lambda v: v >= 0)
SEED = number(int, "a whole number in [0, 2**32)", lambda v: 0 <= v < 2**32)
POSITIVE = number(float, "a finite number > 0", lambda v: math.isfinite(v) and v > 0)
NON_NEGATIVE = number(float, "a finite number >= 0", lambda v: math.isfinite(v) and v >= 0)
SHARE = number(float, "a number in [0, 1)", lambda v: 0 <= v < 1)
FRACTION = number(float, "a number in (0, 1]", lambda v: 0 < v <= 1)

