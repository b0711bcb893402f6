"""Experiment configs: bad values are one-line errors naming the key, before any run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from dlirl.errors import ConfigError
from dlirl.experiments.config import load_config, parse_config
from dlirl.experiments.runner import plan_runs

GOOD = {
    "name": "t",
    "seeds": [0, 1],
    "source": {"preset": "germany", "minutes": 2},
    "targets": [{"preset": "china", "minutes": 2}],
    "schemes": {"cross_cultural": [0.0133, 0.022], "localized": [0.5, 1.0], "idm": [1.0],
                "cumulants": ["learned"], "ablations": ["full"], "vehicles": [2]},
}


def _with(**changes: object) -> dict:
    doc = {k: (dict(v) if isinstance(v, dict) else v) for k, v in GOOD.items()}
    for dotted, value in changes.items():
        *path, last = dotted.split("__")
        node = doc
        for p in path:
            node = node[p]
        node[last] = value
    return doc


def test_good_config_plans_every_scheme_amount_and_seed() -> None:
    cfg = parse_config(GOOD)
    runs = plan_runs(cfg)
    schemes = [r.scheme for r in runs]
    # direct, replay, constant velocity: 1 each (seed 0 only); per seed: cross 2 fractions +
    # 1 vehicle amount, ablation 2, localized 2 + 1, idm 1 + 1 -> 10 per seed.
    assert schemes.count("direct") == schemes.count("replay") == 1
    assert len(runs) == 3 + 2 * 10
    assert {r.seed for r in runs} == {0, 1}
    assert cfg.train.recalibration_prior == "auto"  # the default of recalibrate
    assert parse_config(_with(train={"recalibration_prior": 0})).train.recalibration_prior == 0.0


@pytest.mark.parametrize(("changes", "key"), [
    ({"source__preset": "atlantis"}, "source.preset"),
    ({"targets": [{"dataset": "/no/such/folder"}]}, "targets[0].dataset"),
    ({"schemes__cross_cultural": [0.0133, 1.5]}, "schemes.cross_cultural[1]"),
    ({"schemes__localized": [0.0, 1.0]}, "schemes.localized[0]"),
    ({"seeds": []}, "seeds"),
    ({"schemes__cumulants": ["magic"]}, "schemes.cumulants"),
    ({"train": {"recalibration_prior": -0.1}}, "train.recalibration_prior"),
    ({"train": {"recalibration_prior": "strong"}}, "train.recalibration_prior"),
])
def test_bad_values_name_their_key(changes: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        parse_config(_with(**changes))


def test_cli_bad_config_exits_2_with_one_line_before_any_run(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text('seeds = []\n[source]\npreset = "germany"\n[[targets]]\npreset = "china"\n')
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "dlirl.cli", "experiment", str(cfg), "-o",
                           str(out)], capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "seeds" in lines[0]
    assert not out.exists()


def test_missing_config_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "nope.toml")
