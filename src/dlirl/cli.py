"""The ``dlirl`` command line. Each subpackage registers its own commands (``register``)."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import signal
import sys
import threading
from collections.abc import Iterable, Sequence
from typing import NoReturn

from dlirl import __version__
from dlirl.errors import DlirlError

#: Every command: its name, the module whose ``register(subparsers)`` defines it (each command
#: sets ``func(args) -> int``) and its one-line help. ``dlirl --help`` lists them from here
#: without importing any module (numpy, pandas, torch take a second or more to import); only
#: the module of the command that runs is imported. tests/test_cli.py checks that these helps
#: are the modules' own.
COMMANDS: dict[str, tuple[str, str]] = {
    "ingest": ("dlirl.data.commands",
               "convert raw highD/AD4CHE/NGSIM/SUMO FCD data to a canonical dataset folder"),
    "data": ("dlirl.data.commands", "inspect canonical and built-in datasets"),
    "synth": ("dlirl.synth.commands", "make a synthetic driving culture with SUMO"),
    "features": ("dlirl.features.commands",
                 "samples (s, a, s', a') of a canonical dataset, split by vehicle or recording"),
    "profile": ("dlirl.culture.commands",
                "culture profile of a canonical dataset (logs or rollouts)"),
    "compare": ("dlirl.culture.commands", "compare two culture profiles (or datasets)"),
    "train": ("dlirl.train.commands", "train the DLIRL archetype, recalibrate w, or train the "
              "localized LSTM baseline"),
    "simulate": ("dlirl.sim.commands", "drive egos with a model in logged traffic (closed loop)"),
    "probe": ("dlirl.sim.commands",
              "read a driver's preferences off its driving in scripted scenarios"),
    "experiment": ("dlirl.experiments.commands", "run a deployment comparison from a TOML config"),
    "demo": ("dlirl.experiments.commands", "the main job: germany -> china, usa and NGSIM I-80"),
    "report": ("dlirl.report.commands", "re-render OUT/report.html from OUT/metrics.json"),
}
COMMAND_MODULES: tuple[str, ...] = tuple(dict.fromkeys(m for m, _ in COMMANDS.values()))

#: Exit code when the reader of stdout went away (``dlirl data info ... | head``), as for SIGPIPE.
BROKEN_PIPE = 141


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # argparse's own usage errors: one line, exit 2
        self.exit(2, f"dlirl: error: {message}\n")


def build_parser(commands: Iterable[str] | None = None) -> argparse.ArgumentParser:
    """The parser with the full definitions of ``commands`` (default: all); every other
    command is only listed, with its help, and its module is not imported."""
    parser = _Parser(prog="dlirl", description="Drive like the locals: learn a driving archetype "
                     "in a data-rich culture, recalibrate its culture vector from 1-2 % of the "
                     "local data, and prove it in closed loop.")
    parser.add_argument("--version", action="version", version=f"dlirl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    full = set(COMMAND_MODULES) if commands is None else {
        COMMANDS[c][0] for c in commands if c in COMMANDS}
    for name, (module, help_) in COMMANDS.items():
        if module not in full:
            sub.add_parser(name, help=help_)
        elif name not in sub.choices:  # one register() adds all of its module's commands
            importlib.import_module(module).register(sub)
    return parser


def _command(argv: Sequence[str]) -> str | None:
    """The command named on the line: the first word that is not an option (the top level has
    only --help and --version)."""
    return next((a for a in argv if not a.startswith("-")), None)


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
    argv = sys.argv[1:] if argv is None else list(argv)
    command = _command(argv)
    parser = build_parser([] if command is None else [command])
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
