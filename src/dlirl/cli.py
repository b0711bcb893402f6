"""The ``dlirl`` command line. Each subpackage registers its own commands (``register``)."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NoReturn

from dlirl import __version__
from dlirl.errors import DlirlError

#: Modules that each define ``register(subparsers)``; each command sets ``func(args) -> int``.
COMMAND_MODULES: tuple[str, ...] = (
    "dlirl.data.commands",
    "dlirl.synth.commands",
    "dlirl.features.commands",
    "dlirl.culture.commands",
    "dlirl.train.commands",
    "dlirl.sim.commands",
    "dlirl.experiments.commands",
    "dlirl.report.commands",
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # argparse's own usage errors: one line, exit 2
        self.exit(2, f"dlirl: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="dlirl", description="Drive like the locals: learn a driving archetype "
                     "in a data-rich culture, recalibrate its culture vector from 1-2 %% of the "
                     "local data, and prove it in closed loop.")
    parser.add_argument("--version", action="version", version=f"dlirl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        return int(func(args) or 0)
    except DlirlError as exc:
        print(f"dlirl: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dlirl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
