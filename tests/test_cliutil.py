"""The shared argparse pieces of dlirl.cliutil: every command that writes a file or folder
takes ``-o`` and ``--force`` the same way."""

from __future__ import annotations

import argparse

import pytest

from dlirl.cli import build_parser
from dlirl.cliutil import add_output_flags


def _leaves(parser: argparse.ArgumentParser, name: str = "") -> dict[str, argparse.ArgumentParser]:
    """Every command's own parser by its words ("train archetype")."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        return {name: parser}
    out: dict[str, argparse.ArgumentParser] = {}
    for word, sp in subs[0].choices.items():
        out.update(_leaves(sp, f"{name} {word}".strip()))
    return out


def _flags(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {s: a for a in parser._actions for s in a.option_strings}


def test_the_output_flags_parse_the_output_and_force() -> None:
    p = argparse.ArgumentParser(exit_on_error=False)
    add_output_flags(p, "what it writes", metavar="OUT")
    assert vars(p.parse_args(["-o", "x"])) == {"output": "x", "force": False}
    assert vars(p.parse_args(["--output", "y", "--force"])) == {"output": "y", "force": True}
    with pytest.raises(SystemExit):  # required: argparse refuses a missing -o
        p.parse_args([])
    q = argparse.ArgumentParser()
    add_output_flags(q, "rollouts", long="--out", required=False)
    assert vars(q.parse_args([])) == {"out": None, "force": False}
    assert vars(q.parse_args(["--out", "r"])) == {"out": "r", "force": False}


#: command -> (long flag, metavar, required) of its output, as `dlirl COMMAND --help` shows it
WRITERS = {
    "ingest": ("--output", "OUT", True),
    "synth": ("--output", None, False),  # not needed with --list
    "features": ("--output", None, True),
    "profile": ("--output", None, True),
    "compare": ("--output", None, True),
    "train archetype": ("--output", "MODEL", True),
    "train recalibrate": ("--output", "MODEL", True),
    "train localized": ("--output", "MODEL", True),
    "simulate": ("--out", "ROLLOUTS", True),
}


def test_every_writing_command_takes_the_shared_output_flags() -> None:
    leaves = _leaves(build_parser())
    force_help = _flags(leaves["features"])["--force"].help
    assert force_help is not None and "docs/safety.md" in force_help
    # experiment and demo write into their folder and resume it: their --force says so
    shared = {name for name, p in leaves.items() if "--force" in _flags(p)
              and _flags(p)["--force"].help == force_help}
    assert shared == set(WRITERS)
    for name, (long, metavar, required) in WRITERS.items():
        flags = _flags(leaves[name])
        o = flags["-o"]
        assert (o.option_strings, o.metavar, o.required) == (["-o", long], metavar, required), name
        actions = leaves[name]._actions
        assert actions.index(flags["--force"]) == actions.index(o) + 1, name  # --force beside -o
