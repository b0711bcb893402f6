"""Small helpers shared by the command modules: JSON or human output."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from typing import Any


def add_json_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print machine-readable JSON on stdout")


def emit(result: Any, args: argparse.Namespace, human: Callable[[Any], str] | None = None) -> None:
    """Print ``result`` as JSON with --json, else as the human text ``human(result)``."""
    if getattr(args, "json", False) or human is None:
        json.dump(result, sys.stdout, indent=2, default=str)
        sys.stdout.write("\n")
    else:
        print(human(result))
