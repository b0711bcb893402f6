"""The scheme registry: which runs an experiment plans, and how they are labelled."""

from __future__ import annotations

from collections import Counter
from typing import Any

import pytest

from dlirl.errors import ConfigError
from dlirl.experiments.config import parse_config
from dlirl.experiments.runner import RunSpec, plan_runs
from dlirl.experiments.schemes import SCHEMES, scheme

BASE: dict[str, Any] = {
    "seeds": [0, 1, 2],
    "source": {"preset": "germany"},
    "targets": [{"preset": "china"}, {"preset": "usa"}],
    "schemes": {"cross_cultural": [0.05, 0.1], "cumulants": ["learned"], "localized": [1.0],
                "idm": [1.0], "ablations": [], "vehicles": []},
}


def _cfg(**over: Any) -> Any:
    doc = {**BASE, **{k: v for k, v in over.items() if k not in ("schemes", "sim")}}
    doc["schemes"] = {**BASE["schemes"], **over.get("schemes", {})}
    doc["sim"] = over.get("sim", {})
    return parse_config(doc, check_paths=False)


def test_references_run_once_per_target_and_the_rest_per_seed() -> None:
    runs = plan_runs(_cfg())
    per = Counter((r.target, r.scheme) for r in runs)
    for tgt in ("china", "usa"):
        # seed-independent: replay, constant velocity, direct (no target data, no randomness)
        assert per[(tgt, "replay")] == per[(tgt, "constant-velocity")] == per[(tgt, "direct")] == 1
        assert per[(tgt, "cross")] == 3 * 2  # 3 seeds x 2 fractions
        assert per[(tgt, "localized")] == per[(tgt, "idm")] == 3
    assert len(runs) == 2 * (3 + 6 + 3 + 3)
    assert len(set(runs)) == len(runs)  # no run planned twice
    ref = next(r for r in runs if r.scheme == "replay")
    assert (ref.fraction, ref.vehicles, ref.cumulants, ref.seed) == (None, None, None, 0)


def test_reference_schemes_can_be_switched_off() -> None:
    runs = plan_runs(_cfg(schemes={"replay": False, "constant_velocity": False}))
    assert not {"replay", "constant-velocity"} & {r.scheme for r in runs}
    assert len(runs) == 2 * (1 + 6 + 3 + 3)


def test_every_scheme_runs_under_each_agents_setting_with_its_label_suffix() -> None:
    one = plan_runs(_cfg())
    both = plan_runs(_cfg(sim={"agents": ["log", "idm"]}))
    assert len(both) == 2 * len(one)
    assert {r.agents for r in one} == {"log"}
    labels = Counter(r.label for r in both)
    assert labels["replay"] == labels["replay | idm agents"] == 2  # one per target
    assert labels["cross-cultural (learned) | idm agents"] == 2 * 6
    for r in both:
        assert r.label.endswith(" | idm agents") == (r.agents == "idm")
    # only idm: every label carries the suffix
    assert all(r.label.endswith(" | idm agents") for r in plan_runs(_cfg(sim={"agents": "idm"})))


def test_labels_come_from_the_registry() -> None:
    def label(name: str, **kw: Any) -> str:
        spec = {"target": "t", "scheme": name, "cumulants": None, "mode": None,
                "fraction": None, "vehicles": None, "seed": 0, **kw}
        return RunSpec(**spec).label

    assert label("replay") == "replay"
    assert label("constant-velocity") == "constant velocity"
    assert label("direct", cumulants="learned") == "direct (learned)"
    assert label("cross", cumulants="state", mode="w") == "cross-cultural (state)"
    assert label("ablation", cumulants="learned", mode="w+head") == "ablation w+head (learned)"
    assert label("localized", fraction=1.0) == "localized LSTM"
    assert label("idm", fraction=1.0, agents="idm") == "calibrated IDM | idm agents"
    assert list(SCHEMES)[:2] == ["replay", "constant-velocity"]  # the references come first
    assert [n for n, s in SCHEMES.items() if s.reference] == ["replay", "constant-velocity"]
    assert not SCHEMES["replay"].one_step and SCHEMES["constant-velocity"].one_step


def test_an_unknown_scheme_or_agents_value_is_one_clear_error() -> None:
    with pytest.raises(ConfigError, match=r"unknown scheme 'lstm' \(known: replay, "):
        scheme("lstm")
    with pytest.raises(ConfigError, match=r"sim\.agents\[1\]: must be 'log' or 'idm', got 'human'"):
        _cfg(sim={"agents": ["log", "human"]})
    with pytest.raises(ConfigError, match=r"metrics\.realism_rollouts"):
        parse_config({**BASE, "metrics": {"realism_rollouts": 4}}, check_paths=False)


def test_trainer_options_drive_the_validation_vehicles(tmp_path) -> None:
    import sys
    from pathlib import Path

    import numpy as np

    from dlirl.data.dataset import Dataset
    from dlirl.experiments.schemes import trainer_options
    from dlirl.features.extract import extract_samples
    from dlirl.features.schema import FeatureSchema
    from dlirl.train.selection import ClosedLoopValidator

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
    from trainkit import toy_dataset

    path = toy_dataset(6, 8, seed=0).write(tmp_path / "toy")
    samples = extract_samples(Dataset.open(path), FeatureSchema())
    keys = samples.vehicle_keys()
    val = samples.select(np.isin(keys, ["r1/2", "r1/5", "r1/6"]))
    settings = {"selection": "loss", "recovery": "none"}
    assert trainer_options(settings, path, val, longitudinal_only=False, seed=0) == {}
    opts = trainer_options({**settings, "selection": "closed-loop"}, path, val,
                           longitudinal_only=True, seed=0)
    v = opts.pop("validate")
    assert opts == {} and isinstance(v, ClosedLoopValidator)
    assert v.egos == ["r1/2", "r1/5", "r1/6"] and v.usable and v.longitudinal_only
    # the localized LSTM at a small amount: one validation vehicle, nothing to select by
    one = trainer_options({**settings, "selection": "closed-loop"}, path,
                          val.select(val.vehicle_keys() == "r1/5"), longitudinal_only=False,
                          seed=0)["validate"]
    assert one.egos == ["r1/5"] and not one.usable
    rec = trainer_options({**settings, "recovery": "dagger"}, path, val,
                          longitudinal_only=False, seed=0)
    assert rec["recovery"] == "dagger" and isinstance(rec["dataset"], Dataset)
    with pytest.raises(ConfigError, match="not a features folder"):
        trainer_options({**settings, "selection": "closed-loop"}, None, val,
                        longitudinal_only=False, seed=0)
