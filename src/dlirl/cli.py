"""The ``dlirl`` command line. Each subpackage registers its own commands (``register``)."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import signal
import sys
import threading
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

#: Exit code when the reader of stdout went away (``dlirl data info ... | head``), as for SIGPIPE.
BROKEN_PIPE = 141


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # argparse's own usage errors: one line, exit 2
        self.exit(2, f"dlirl: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="dlirl", description="Drive like the locals: learn a driving archetype "
                     "in a data-rich culture, recalibrate its culture vector from 1-2 % of the "
                     "local data, and prove it in closed loop.")
    parser.add_argument("--version", action="version", version=f"dlirl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _os_error(exc: OSError, args: argparse.Namespace) -> str:
    """One line for a failed read or write: the path (the command's output if the error has
    none) and the system's reason."""
    where = exc.filename if exc.filename is not None else _output(args)
    if exc.filename2 is not None and exc.filename2 != exc.filename:
        where = f"{where} -> {exc.filename2}"
    why = exc.strerror or str(exc) or type(exc).__name__
    return f"{where}: {why}" if where is not None else why


def _output(args: argparse.Namespace) -> str | None:
    out = getattr(args, "output", None) or getattr(args, "out", None)
    return None if out is None else str(out)


def _quiet_stdout() -> None:
    """Point stdout at /dev/null so that the flush at exit does not fail a second time."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())


def _terminated(signum: int, _frame: object) -> NoReturn:
    raise SystemExit(128 + signum)  # unwinds like an error: temporary outputs are removed


def main(argv: Sequence[str] | None = None) -> int:
    if threading.current_thread() is not threading.main_thread():
        return _main(argv)
    previous = signal.signal(signal.SIGTERM, _terminated)
    try:
        return _main(argv)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a usage error already printed as one line
        return exc.code if isinstance(exc.code, int) else int(exc.code is not None)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        code = int(func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's exit
        return code
    except BrokenPipeError:
        _quiet_stdout()
        return BROKEN_PIPE
    except DlirlError as exc:
        print(f"dlirl: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # disk full, read-only or missing folder, permission denied
        print(f"dlirl: error: {_os_error(exc, args)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dlirl: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        # safetensors raises its own error (not an OSError) when the disk is full or read-only
        if type(exc).__name__ != "SafetensorError":
            raise
        print(f"dlirl: error: {_output(args) or 'model'}: cannot write ({' '.join(str(exc).split())})",
              file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
