"""The CLI and the experiment config agree: every flag of ``dlirl train``, ``simulate`` and
``synth`` that sets what a config key sets has that key's default (dlirl.experiments.config),
unless it is listed below as an intended difference, with its reason (docs/architecture.md,
"Configuration")."""

from __future__ import annotations

import argparse
from typing import Any

import pytest

from dlirl.cli import build_parser
from dlirl.experiments.config import (
    CultureSpec,
    ExperimentConfig,
    SimSettings,
    TrainSettings,
    default,
)
from dlirl.validation import Table

#: Per command: the config tables whose keys its flags set, and the flags named otherwise
#: than their key.
COMMANDS: dict[str, tuple[tuple[type[Table], ...], dict[str, str]]] = {
    "train archetype": ((TrainSettings, ExperimentConfig),
                        {"epochs": "archetype_epochs", "seed": "archetype_seed"}),
    "train localized": ((TrainSettings, ExperimentConfig), {"epochs": "localized_epochs"}),
    "train recalibrate": ((TrainSettings, ExperimentConfig), {"prior": "recalibration_prior"}),
    "simulate": ((SimSettings, TrainSettings, ExperimentConfig), {}),
    "synth": ((CultureSpec,), {}),
}
#: Flags whose default differs from their key's on purpose.
INTENDED = {
    ("train archetype", "schema"): "the CLI's state is the paper's, as in `dlirl features`",
    ("train localized", "schema"): "the CLI's state is the paper's, as in `dlirl features`",
    ("train archetype", "selection"): "None: closed-loop on a DATASET, loss on a features folder",
    ("train localized", "selection"): "None: closed-loop on a DATASET, loss on a features folder",
    ("train archetype", "recovery"): "None: default_recovery of the state, the config's rule",
    ("train localized", "recovery"): "None: default_recovery of the state, the config's rule",
    ("simulate", "egos"): "None: every ego of the split; an experiment caps its many runs",
    ("synth", "format"): "the layout written, not a raw culture's reader",
}


def _subparser(parser: argparse.ArgumentParser, words: list[str]) -> argparse.ArgumentParser:
    for word in words:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[word]
    return parser


def _key_defaults(tables: tuple[type[Table], ...]) -> dict[str, Any]:
    """Each key (its name in a file) of ``tables`` with its default; the first table wins."""
    out: dict[str, Any] = {}
    for table in reversed(tables):
        for name, field in table.model_fields.items():
            if not field.is_required():
                out[field.alias or name] = field.default
    return out


def _pairs() -> list[tuple[str, str, str, Any, Any]]:
    """(command, flag dest, config key, flag default, key default) of every flag with a key."""
    parser = build_parser(["train", "simulate", "synth"])
    out = []
    for command, (tables, renamed) in COMMANDS.items():
        keys = _key_defaults(tables)
        for action in _subparser(parser, command.split())._actions:
            key = renamed.get(action.dest, action.dest)
            if key in keys:
                out.append((command, action.dest, key, action.default, keys[key]))
    return out


def _same(flag: Any, key: Any) -> bool:
    # a list key that a flag gives one value of ([sim] agents, --agents)
    return flag == key or (isinstance(key, tuple) and (flag,) == key)


def test_every_flag_with_a_config_key_has_its_default() -> None:
    pairs = _pairs()
    found = {(c, d) for c, d, *_ in pairs}
    # the walk finds the flags it is meant to (else it would pass by checking nothing)
    assert {("train archetype", "epochs"), ("train archetype", "batch_size"),
            ("train archetype", "encoder"), ("train archetype", "device"),
            ("train localized", "epochs"), ("train recalibrate", "prior"),
            ("simulate", "agents"), ("simulate", "stochastic"), ("simulate", "split_seed"),
            ("synth", "minutes"), ("synth", "seed")} <= found
    wrong = [p for p in pairs if (p[0], p[1]) not in INTENDED and not _same(p[3], p[4])]
    assert not wrong, wrong


def test_the_intended_differences_are_real_and_have_a_flag() -> None:
    pairs = {(c, d): (f, k) for c, d, _, f, k in _pairs()}
    for where, reason in INTENDED.items():
        assert where in pairs, where  # a stale entry
        assert not _same(*pairs[where]), (where, reason)


def test_the_epochs_of_the_cli_are_the_configs() -> None:
    """What the issue found: ``dlirl train`` ran 30 epochs where an experiment runs 10."""
    parser = build_parser(["train"])
    assert TrainSettings.model_fields["archetype_epochs"].default == 10
    args = parser.parse_args(["train", "archetype", "data", "-o", "m"])
    assert (args.epochs, args.batch_size, args.encoder) == (10, 128, "small")
    args = parser.parse_args(["train", "localized", "data", "--fraction", "0.5", "-o", "m"])
    assert args.epochs == 10
    assert "default 10, as [train] localized_epochs" in " ".join(
        _subparser(parser, ["train", "localized"]).format_help().split())


def test_default_reads_a_key_by_its_path_in_the_file() -> None:
    assert default("train.schema") == "driving"  # the file's key, not the field's name
    assert default("sim.agents") == ("log",)
    assert default("split_seed") == 0
    assert default("targets.minutes") == 10.0
    with pytest.raises(KeyError, match=r"'train\.epochs'"):
        default("train.epochs")
    with pytest.raises(KeyError, match="'targets'"):  # required: no default
        default("targets")
