"""Experiment configs: bad values are one-line errors naming the key, before any run."""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dlirl.errors import ConfigError
from dlirl.experiments.config import SEED_MAX, load_config, parse_config
from dlirl.experiments.runner import plan_runs
from dlirl.names import is_safe_name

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


def test_lane_change_keys_enter_the_archetype_key_only_off_their_defaults() -> None:
    """Caches made before the keys existed keep their archetype and run keys."""
    from dlirl.experiments.runner import archetype_train_key

    plain = parse_config(GOOD).train.__dict__
    assert "lane_changes" not in archetype_train_key(plain)
    assert "lane_change_weight" not in archetype_train_key(plain)
    hazard = parse_config(_with(train={"lane_changes": "hazard", "lane_change_weight": 20}))
    key = archetype_train_key(hazard.train.__dict__)
    assert key["lane_changes"] == "hazard" and key["lane_change_weight"] == 20
    # the localized scheme's ensemble size is no archetype setting at all
    ens = parse_config(_with(train={"localized_ensemble": 5})).train
    assert ens.localized_ensemble == 5 and "localized_ensemble" not in archetype_train_key(
        ens.__dict__)


@pytest.mark.parametrize(("changes", "key"), [
    ({"source__preset": "atlantis"}, "source.preset"),
    ({"targets": [{"dataset": "/no/such/folder"}]}, "targets[0].dataset"),
    ({"schemes__cross_cultural": [0.0133, 1.5]}, "schemes.cross_cultural[1]"),
    ({"schemes__localized": [0.0, 1.0]}, "schemes.localized[0]"),
    ({"seeds": []}, "seeds"),
    ({"schemes__cumulants": ["magic"]}, "schemes.cumulants"),
    ({"train": {"recalibration_prior": -0.1}}, "train.recalibration_prior"),
    ({"train": {"recalibration_prior": "strong"}}, "train.recalibration_prior"),
    ({"train": {"selection": "driving"}}, "train.selection"),
    ({"train": {"recovery": "magic"}}, "train.recovery"),
    ({"train": {"lane_changes": "always"}}, "train.lane_changes"),
    ({"train": {"lane_change_weight": 0.5}}, "train.lane_change_weight"),
    ({"train": {"localized_ensemble": 0}}, "train.localized_ensemble"),
    ({"train": {"localized_ensemble": 2.0}}, "train.localized_ensemble"),
    ({"train": {"recovery": "dagger", "schema": "paper"}}, "train.recovery"),  # no gap there
])
def test_bad_values_name_their_key(changes: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        parse_config(_with(**changes))


def test_selection_and_recovery_default_to_the_measured_best_and_bad_ones_name_the_choices(
        ) -> None:
    # closed-loop selection and perturbed histories drove best (BENCHMARKS.md); the paper
    # state has no gap to perturb, so it trains without recovery unless told otherwise
    assert (parse_config(GOOD).train.selection, parse_config(GOOD).train.recovery) == (
        "closed-loop", "perturb")
    paper = parse_config(_with(train={"schema": "paper"})).train
    assert (paper.selection, paper.recovery) == ("closed-loop", "none")
    cfg = parse_config(_with(train={"selection": "closed-loop", "recovery": "unroll",
                                    "schema": "car-following"}))
    assert (cfg.train.selection, cfg.train.recovery) == ("closed-loop", "unroll")
    with pytest.raises(ConfigError, match=r"^train\.selection: unknown selection 'driving' "
                                          r"\(known: loss, closed-loop\)$"):
        parse_config(_with(train={"selection": "driving"}))
    with pytest.raises(ConfigError, match=r"^train\.recovery: unknown recovery method 'magic' "
                                          r"\(known: none, perturb, dagger, unroll, perturb\+unroll\)$"):
        parse_config(_with(train={"recovery": "magic"}))
    with pytest.raises(ConfigError, match=r"^train\.recovery: 'perturb' needs a state with the "
                                          r"front gap .*not 'paper'"):
        parse_config(_with(train={"recovery": "perturb", "schema": "paper"}))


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


def test_missing_tables_say_what_they_are_for() -> None:
    with pytest.raises(ConfigError, match=r"^source: missing \(the culture the archetype is "
                                          r"learned on, a \[source\] table\)$"):
        parse_config({"targets": [{"preset": "china"}]})
    with pytest.raises(ConfigError, match=r"^targets: missing \(give at least one \[\[targets\]\]"):
        parse_config({"source": {"preset": "germany"}})
    assert parse_config({"source": {"preset": "germany"}, "target": [{"preset": "china"}]})


def test_missing_config_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "nope.toml")


# ------------------------------------------------------------------ strictness and new keys
@pytest.mark.parametrize(("changes", "message"), [
    ({"sim": {"ego": 2}}, "sim.ego: unknown key (did you mean 'egos'?)"),
    ({"sedes": [0]}, "sedes: unknown key (did you mean 'seeds'?)"),
    ({"schemes__crosscultural": [0.1]},
     "schemes.crosscultural: unknown key (did you mean 'cross_cultural'?)"),
    ({"train": {"archetype_epoch": 2}},
     "train.archetype_epoch: unknown key (did you mean 'archetype_epochs'?)"),
    ({"source__minute": 2}, "source.minute: unknown key (did you mean 'minutes'?)"),
    ({"base_dir": "/etc"}, "base_dir: unknown key"),  # set by the program, not the file
])
def test_unknown_keys_name_the_nearest_known_one(changes: dict, message: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_config(_with(**changes))
    assert str(exc.value).startswith(message)


@pytest.mark.parametrize(("changes", "message"), [
    ({"schemes__direct": "no"}, "schemes.direct: must be true or false, got 'no'"),
    ({"sim": {"stochastic": "false"}}, "sim.stochastic: must be true or false, got 'false'"),
    ({"targets": [{"preset": "china", "longitudinal_only": "false"}]},
     "targets[0].longitudinal_only: must be true or false, got 'false'"),
    ({"source__seed": "abc"}, "source.seed: must be an integer, got 'abc'"),
    ({"split_seed": 1.5}, "split_seed: must be an integer, got 1.5"),
    ({"train": {"archetype_seed": "x"}}, "train.archetype_seed: must be an integer, got 'x'"),
    ({"schemes__cumulants": "learned"}, "schemes.cumulants: must be a list, got 'learned'"),
    ({"seeds": [0, True]}, "seeds[1]: must be an integer, got True"),
    ({"seeds": [-1]}, "seeds[0]: must be greater than or equal to 0, got -1"),
    ({"source__minutes": float("inf")}, "source.minutes: must be a finite number, got inf"),
    ({"test_share": float("nan")}, "test_share: must be a finite number, got nan"),
    ({"train": {"recalibration_prior": float("inf")}}, "train.recalibration_prior: prior must"),
    ({"schemes": "all"}, "schemes: must be a table, got 'all'"),
])
def test_no_coercion_wrong_types_are_errors(changes: dict, message: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_config(_with(**changes))
    assert str(exc.value).startswith(message)


def test_floats_accept_integers() -> None:
    cfg = parse_config(_with(source__minutes=2, schemes__cross_cultural=[1],
                             train={"recalibration_prior": 1}))
    assert cfg.source.minutes == 2.0 and isinstance(cfg.source.minutes, float)
    assert cfg.schemes.cross_fractions == (1.0,) and isinstance(cfg.schemes.cross_fractions[0], float)
    assert cfg.train.recalibration_prior == 1.0


@pytest.mark.parametrize(("changes", "message"), [
    ({"seeds": [0, 0]}, "seeds: 0 is given twice"),
    ({"schemes__cross_cultural": [0.022, 0.022]}, "schemes.cross_cultural: 0.022 is given twice"),
    ({"schemes__vehicles": [2, 2]}, "schemes.vehicles: 2 is given twice"),
    ({"schemes__cumulants": ["state", "state"]}, "schemes.cumulants: 'state' is given twice"),
    ({"sim": {"agents": ["idm", "idm"]}}, "sim.agents: 'idm' is given twice"),
])
def test_duplicates_are_refused(changes: dict, message: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_config(_with(**changes))
    assert str(exc.value) == message


def test_sources_are_checked_before_any_work(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"^targets\[0\]\.format: unknown format 'foo' \(known: "
                                          r"highd, ad4che, ngsim, sumo-fcd\)$"):
        parse_config(_with(targets=[{"raw": str(tmp_path), "format": "foo"}]))
    with pytest.raises(ConfigError, match=r"^targets\[0\]\.series: unknown series 'bogus' of "
                                          r"'ngsim-i80-lane1' \(known: reconstructed, "):
        parse_config(_with(targets=[{"builtin": "ngsim-i80-lane1", "series": "bogus"}]))
    with pytest.raises(ConfigError, match=r"^targets\[0\]\.format: only a raw source"):
        parse_config(_with(targets=[{"preset": "china", "format": "highd"}]))
    ok = parse_config(_with(targets=[{"builtin": "ngsim-i80-lane1", "series": "ngsim_original"}]))
    assert ok.targets[0].series == "ngsim_original" and ok.targets[0].name == "ngsim-i80-lane1"


@pytest.mark.parametrize("name", ["../../ESC", "/abs/dir/X", "..", ".", "", "a b", "x" * 65])
def test_names_that_would_escape_the_output_folder_are_refused(name: str) -> None:
    with pytest.raises(ConfigError, match=r"^targets\[0\]\.name: culture name .* is not a safe name"):
        parse_config(_with(targets=[{"preset": "china", "name": name}]))
    with pytest.raises(ConfigError, match=r"^source\.name: "):
        parse_config(_with(source={"preset": "germany", "name": name}))


def test_names_taken_from_paths_are_checked_too(tmp_path: Path) -> None:
    (tmp_path / "highd-01").mkdir()
    (tmp_path / "my data").mkdir()
    (tmp_path / "mine.toml").write_text("")
    cfg = parse_config(_with(targets=[{"dataset": "highd-01"}, {"preset": "mine.toml"}]),
                       base_dir=tmp_path)
    assert [t.name for t in cfg.targets] == ["highd-01", "mine"]
    assert cfg.targets[0].dataset == str(tmp_path / "highd-01")  # resolved against the config
    with pytest.raises(ConfigError, match=r"^targets\[0\]\.name: the name taken from dataset "
                                          r"'my data' is not a safe name .*give one with name"):
        parse_config(_with(targets=[{"dataset": "my data"}]), base_dir=tmp_path)
    named = parse_config(_with(targets=[{"dataset": "my data", "name": "mine"}]), base_dir=tmp_path)
    assert named.targets[0].name == "mine"


def test_new_keys_defaults_and_values() -> None:
    from dlirl.experiments.metric_registry import DEFAULT_HEADLINE

    cfg = parse_config(GOOD)
    assert cfg.schemes.replay is True and cfg.schemes.constant_velocity is True
    assert cfg.sim.agents == ("log",) and cfg.sim.stochastic is False
    m = cfg.metrics
    assert (m.headline, m.margin, m.bootstrap, m.confidence, m.realism_rollouts) == (
        DEFAULT_HEADLINE, 0.1, 1000, 0.9, 8)
    cfg = parse_config(_with(schemes__replay=False, sim={"agents": "idm"},
                             metrics={"headline": ["ade", "wasserstein.vx"], "margin": 0,
                                      "bootstrap": 100, "confidence": 0.95,
                                      "realism_rollouts": 0}))
    assert cfg.schemes.replay is False and cfg.sim.agents == ("idm",)
    assert cfg.metrics.headline == ("ade", "wasserstein.vx") and cfg.metrics.margin == 0.0
    assert parse_config(_with(sim={"agents": ["log", "idm"]})).sim.agents == ("log", "idm")
    doc = parse_config(_with(sim={"agents": ["log", "idm"]})).to_json()
    assert doc["sim"]["agents"] == ["log", "idm"] and doc["metrics"]["bootstrap"] == 1000
    assert doc["schemes"]["cross_fractions"] == [0.0133, 0.022] and "base_dir" not in doc


@pytest.mark.parametrize(("metrics", "message"), [
    ({"headline": ["wasserstein.vxx"]},
     "metrics.headline[0]: unknown metric 'wasserstein.vxx' (did you mean 'wasserstein.vx'?)"),
    ({"headline": []}, "metrics.headline: must not be empty, got []"),
    ({"margin": -0.1}, "metrics.margin: must be greater than or equal to 0, got -0.1"),
    ({"bootstrap": 99}, "metrics.bootstrap: must be greater than or equal to 100, got 99"),
    ({"confidence": 1}, "metrics.confidence: must be less than 1, got 1"),
    ({"realism_rollouts": 4}, "metrics.realism_rollouts: must be 0 (off) or at least 8 "
                              "rollouts, got 4"),
    ({"headlines": []}, "metrics.headlines: unknown key (did you mean 'headline'?)"),
])
def test_metrics_table_is_checked(metrics: dict, message: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_config(_with(metrics=metrics))
    assert str(exc.value) == message


def test_config_is_immutable_and_picklable() -> None:
    import pickle

    from pydantic import ValidationError

    cfg = parse_config(GOOD)
    with pytest.raises(ValidationError):
        cfg.seeds = (5,)  # type: ignore[misc]
    with pytest.raises(ValidationError):
        cfg.targets[0].name = "x"  # type: ignore[misc]
    back = pickle.loads(pickle.dumps(cfg))
    assert back == cfg and back.to_json() == cfg.to_json()


def test_demo_config_is_valid() -> None:
    from dlirl.experiments import config

    demo = Path(config.__file__).parent / "configs" / "demo.toml"
    cfg = load_config(demo)
    assert [t.name for t in cfg.targets] == ["china", "usa", "usa-i80"]
    assert cfg.targets[2].longitudinal_only is True and cfg.sim.agents == ("log",)
    assert len(cfg.seeds) >= 3 and cfg.schemes.replay and cfg.schemes.constant_velocity
    assert cfg.train.feature_schema == "driving"  # it drives better than the paper's state


def test_the_larger_config_runs_what_the_demo_leaves_out() -> None:
    from dlirl.experiments import config

    full = load_config(Path(config.__file__).parent / "configs" / "full.toml")
    assert full.sim.agents == ("log", "idm") and set(full.schemes.cumulants) == {"learned", "state"}
    assert full.schemes.ablations and full.schemes.vehicles and len(full.seeds) >= 5


def test_load_config_names_the_file_and_the_key(tmp_path: Path) -> None:
    cfg = tmp_path / "typo.toml"
    cfg.write_text('[source]\npreset = "germany"\n[[targets]]\npreset = "china"\n[sim]\nego = 2\n')
    with pytest.raises(ConfigError) as exc:
        load_config(cfg)
    assert str(exc.value) == f"{cfg}: sim.ego: unknown key (did you mean 'egos'?)"


def test_too_many_vehicles_fail_before_any_training(tmp_path: Path) -> None:
    # known only once a target's features exist: runner.prepare checks it right then
    from dlirl.experiments.runner import prepare
    from dlirl.testing.train import toy_dataset

    toy_dataset(12, 20.0, seed=0).write(tmp_path / "src")
    toy_dataset(10, 20.0, seed=1).write(tmp_path / "tgt")
    # 10 target vehicles: 3 test (30 %), 1 validation (10 %), 6 training
    doc = _with(source={"dataset": "src"}, targets=[{"dataset": "tgt", "name": "few"}],
                schemes__vehicles=[2, 1000])
    cfg = parse_config(doc, base_dir=tmp_path)
    out = tmp_path / "out"
    with pytest.raises(ConfigError, match=r"^schemes\.vehicles: 1000 vehicles asked for, but "
                                          r"target 'few' has 6 training vehicles$"):
        prepare(cfg, out, progress=False)
    assert not (out / "cache" / "archetypes").exists()


# ----------------------------------------------------------------------- property-based
PATH_LIKE = ["../../ESC", "/abs/dir/X", "..", ".", "", "a/b", "C:\\x", "x\x00y", "china",
             "ok-name", "mine.toml", "~/data", " china", "é", "a\nb", "x" * 65]


def _documents() -> st.SearchStrategy[tuple[dict, bool]]:
    """GOOD with a few keys replaced by hostile values: wrong types, unknown keys, non-finite
    and huge numbers, path-like names."""
    paths = st.sampled_from(PATH_LIKE)
    leaves = st.one_of(
        st.booleans(), st.integers(), st.integers(min_value=-2**80, max_value=2**80),
        st.floats(), st.sampled_from([float("inf"), float("-inf"), float("nan"), 1e308, 0.0]),
        st.text(max_size=12), paths,
    )
    values = st.recursive(leaves, lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=3)),
        max_leaves=6)
    small, share = st.integers(0, 20), st.floats(0.01, 1.0)
    fractions = st.lists(st.sampled_from([0.05, 0.5, 1.0]), min_size=1, max_size=3, unique=True)
    names = st.one_of(paths, st.from_regex(r"[a-z][a-z0-9-]{0,8}", fullmatch=True))
    # each key with values it could take, so that a fair share of the documents is accepted
    keys: dict[tuple, st.SearchStrategy[Any]] = {
        ("name",): names, ("seeds",): st.lists(small, min_size=1, max_size=3),
        ("split_seed",): small, ("test_share",): share, ("source",): st.just({"preset": "usa"}),
        ("targets",): st.just([{"builtin": "ngsim-i80-lane1"}]),
        ("source", "preset"): st.sampled_from(["usa", "china", "mine.toml"]),
        ("source", "minutes"): share, ("source", "seed"): small, ("source", "name"): names,
        ("targets", 0, "name"): names, ("targets", 0, "preset"): names,
        ("targets", 0, "builtin"): st.just("ngsim-i80-lane1"), ("targets", 0, "dataset"): paths,
        ("targets", 0, "raw"): paths, ("targets", 0, "format"): st.just("ngsim"),
        ("targets", 0, "series"): st.just("reconstructed"),
        ("targets", 0, "longitudinal_only"): st.booleans(), ("schemes", "direct"): st.booleans(),
        ("schemes", "cross_cultural"): fractions, ("schemes", "localized"): fractions,
        ("schemes", "idm"): fractions, ("schemes", "cumulants"): st.just(["state"]),
        ("schemes", "ablations"): st.just(["w+head"]),
        ("schemes", "vehicles"): st.lists(st.integers(1, 9), max_size=3, unique=True),
        ("schemes", "replay"): st.booleans(), ("train", "archetype_epochs"): small,
        ("train", "recalibration_prior"): st.one_of(st.just("auto"), share),
        ("train", "archetype_seed"): small, ("sim", "egos"): small,
        ("sim", "agents"): st.sampled_from(["idm", ["log", "idm"]]),
        ("sim", "stochastic"): st.booleans(), ("metrics", "headline"): st.just(["ade"]),
        ("metrics", "margin"): share, ("metrics", "bootstrap"): st.integers(100, 5000),
        ("metrics", "confidence"): share, ("metrics", "realism_rollouts"): st.integers(8, 16),
        ("schemes", "unknown"): values, ("sim", "ego"): small, ("sedes",): small,
        ("targets", 0, "nam"): names,
    }
    edit = st.sampled_from(sorted(keys, key=str)).flatmap(
        lambda k: st.tuples(st.just(k), st.one_of(values, keys[k], keys[k])))
    edits = st.lists(edit, min_size=1, max_size=3)
    return st.tuples(edits, st.booleans()).map(lambda e: (_apply(e[0]), e[1]))


def _apply(edits: list[tuple[tuple, object]]) -> dict:
    doc = copy.deepcopy(GOOD)
    doc["targets"] = [{"preset": "china", "minutes": 2}]
    for path, value in edits:
        node: Any = doc
        for part in path[:-1]:
            if isinstance(part, int):
                if not (isinstance(node, list) and node and isinstance(node[0], dict)):
                    break
                node = node[part]
            else:
                if not isinstance(node, dict):
                    break
                node = node.setdefault(part, {})
        else:
            if isinstance(node, dict):
                node[path[-1]] = value
    return doc


@settings(max_examples=800, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_documents())
def test_any_document_is_a_config_or_one_config_error(case: tuple[dict, bool]) -> None:
    doc, check_paths = case
    try:
        cfg = parse_config(doc, check_paths=check_paths)
    except ConfigError as exc:
        message = str(exc)
        assert message and "\n" not in message and "validation error" not in message
        return
    names = [cfg.source.name, *(t.name for t in cfg.targets)]
    assert all(is_safe_name(n) for n in names), names
    assert all(0 <= s <= SEED_MAX for s in (*cfg.seeds, cfg.split_seed))


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.text(max_size=70), st.sampled_from(PATH_LIKE),
                 st.from_regex(r"[A-Za-z0-9][A-Za-z0-9._~-]{0,70}", fullmatch=True)))
def test_a_target_name_is_accepted_exactly_when_it_is_a_safe_slug(name: str) -> None:
    doc = _with(targets=[{"preset": "china", "name": name}])
    safe = (len(name) <= 64 and name[:1].isascii() and name[:1].isalnum()
            and all(c.isascii() and (c.isalnum() or c in "._-~") for c in name))
    if safe:
        assert parse_config(doc).targets[0].name == name
    else:
        with pytest.raises(ConfigError, match=r"^targets\[0\]\.name: culture name .* is not a safe"):
            parse_config(doc)


def test_the_state_schema_is_chosen_by_name_and_checked() -> None:
    base = {"source": {"preset": "germany"}, "targets": [{"preset": "china"}]}
    assert parse_config(base).train.feature_schema == "driving"  # it drives best by default
    assert parse_config({**base, "train": {"schema": "paper"}}).train.feature_schema == "paper"
    assert parse_config({**base, "train": {"schema": "driving"}}).train.feature_schema == "driving"
    with pytest.raises(ConfigError, match=r"^train\.schema: unknown state schema 'gaps' \(known: "
                                          r"paper, driving, car-following\)$"):
        parse_config({**base, "train": {"schema": "gaps"}})
