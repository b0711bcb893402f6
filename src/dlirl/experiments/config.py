"""Experiment configuration: a TOML file naming the source, the targets, the schemes, the
amounts of target data, the seeds and the headline metrics (see docs/experiments.md).

The models below are the one place where its keys are declared; ``dlirl.validation`` makes
them strict (unknown keys, wrong types, non-finite numbers are errors), lists hold no
duplicates, and names that become path components are safe slugs (``dlirl.names``).
Everything is checked before any run starts; a bad value is one ConfigError line naming its
key path (``schemes.cross_cultural[1]: fraction 1.5 is outside (0, 1]``).
"""

from __future__ import annotations

import difflib
import importlib
import math
import tomllib
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

from pydantic import (
    AfterValidator,
    AliasChoices,
    BeforeValidator,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationInfo,
    field_validator,
    model_validator,
)

from dlirl.errors import ConfigError
from dlirl.experiments.metric_registry import DEFAULT_HEADLINE, metric_names
from dlirl.models.limits import MAX_MEMBERS
from dlirl.names import check_name
from dlirl.train.prior import check_prior
from dlirl.validation import Table, key_error, unique, validate

#: The paper's fractions: cross-cultural at 1.33 % and 2.2 %, localized at 5 ... 100 %.
PAPER_CROSS_FRACTIONS = (0.0133, 0.022)
PAPER_LOCALIZED_FRACTIONS = (0.05, 0.2, 0.3, 0.5, 0.8, 1.0)
#: "rollout" (Ψ computed by a rollout of the ego dynamics, dlirl.models.rollout) and "idm" (Ψ =
#: the action times the IDM's terms, dlirl.models.idm_cumulants) are options, not in the
#: default CUMULANT_MODES
Cumulants = Literal["learned", "state", "rollout", "idm"]
Ablation = Literal["w+head", "full"]
Agents = Literal["log", "idm"]
CUMULANT_MODES: tuple[Cumulants, ...] = ("learned", "state")
ABLATIONS: tuple[Ablation, ...] = ("w+head", "full")
AGENTS: tuple[Agents, ...] = ("log", "idm")
#: Seeds go to numpy, torch and SUMO; SUMO's is a signed 32-bit integer.
SEED_MAX = 2**31 - 1


# ------------------------------------------------------------------------------ value types
def _fraction(value: float) -> float:
    if not 0.0 < value <= 1.0:
        raise ValueError(f"fraction {value!r} is outside (0, 1]")
    return value


def _metric(name: str) -> str:
    known = metric_names()
    if name not in known:
        close = difflib.get_close_matches(name, known, n=1)
        hint = f"did you mean {close[0]!r}?" if close else "see metric_names() in " \
            "src/dlirl/experiments/metric_registry.py"
        raise ValueError(f"unknown metric {name!r} ({hint})")
    return name


def _rollouts(k: int) -> int:
    if k != 0 and k < 8:
        raise ValueError(f"must be 0 (off) or at least 8 rollouts, got {k}")
    return k


def _one_or_list(value: Any) -> Any:
    return [value] if isinstance(value, str) else value


Seed = Annotated[StrictInt, Field(ge=0, le=SEED_MAX)]
PositiveInt = Annotated[StrictInt, Field(ge=1)]
Fraction = Annotated[StrictFloat, AfterValidator(_fraction)]
Fractions = Annotated[tuple[Fraction, ...], AfterValidator(unique)]
Seeds = Annotated[tuple[Seed, ...], Field(min_length=1), AfterValidator(unique)]


# ---------------------------------------------------------------------------------- cultures
def _resolve(value: str, info: ValidationInfo) -> str:
    """A file or folder path, relative ones against the config's folder; must exist unless the
    caller turned path checks off."""
    ctx = info.context or {}
    p = Path(value)
    if not p.is_absolute():
        p = Path(ctx.get("base_dir", ".")) / p
    if ctx.get("check_paths", True):
        try:
            exists = p.exists()
        except (OSError, ValueError) as exc:  # a name too long, a NUL byte
            raise ValueError(f"{str(p)[:80]!r} cannot be a path ({exc})") from None
        if not exists:
            raise ValueError(f"{p} does not exist")
    return str(p)


def _one_of(value: str, known: Iterable[str], what: str) -> str:
    """``value`` if it is one of ``known``, else the one-line error listing them."""
    names = list(known)
    if value not in names:
        raise ValueError(f"unknown {what} {value!r} (known: {', '.join(names)})")
    return value


def _named(module: str, names: str, what: str) -> AfterValidator:
    """The check of a name that ``module.names`` lists, imported when a value is checked (the
    lists live beside numpy, pandas or torch, which the config does not import)."""
    return AfterValidator(
        lambda value: _one_of(value, getattr(importlib.import_module(module), names), what))


class CultureSpec(Table):
    """Where a culture's data comes from: exactly one of preset, builtin, dataset, raw."""

    name: StrictStr = ""  # default: the preset or built-in name, else the path's last part
    preset: StrictStr | None = None  # synthetic SUMO culture: preset name or TOML path
    minutes: Annotated[StrictFloat, Field(gt=0)] = 10.0  # simulated minutes of a synthetic culture
    seed: Seed = 0  # SUMO seed of a synthetic culture
    builtin: StrictStr | None = None  # a built-in dataset (dlirl data list)
    series: StrictStr | None = None  # series of a built-in dataset that has several
    dataset: StrictStr | None = None  # a canonical dataset folder
    raw: StrictStr | None = None  # a raw file/folder, ingested with ``format``
    # a reader of dlirl.data.readers
    format: Annotated[StrictStr, _named("dlirl.data.readers", "READERS", "format")] | None = None
    longitudinal_only: StrictBool = False  # the data has no lateral motion (e.g. NGSIM I-80 lane 1)

    @field_validator("preset")
    @classmethod
    def _preset(cls, value: str, info: ValidationInfo) -> str:
        from dlirl.synth.presets import list_presets

        if value.endswith(".toml"):
            return _resolve(value, info)
        check_name(value, "culture", ValueError)
        if value not in list_presets():
            raise ValueError(f"unknown culture {value!r} "
                             f"(known: {', '.join(list_presets())}, or a .toml file)")
        return value

    @field_validator("builtin")
    @classmethod
    def _builtin(cls, value: str) -> str:
        from dlirl.data.builtin import list_builtin

        known = [b["name"] for b in list_builtin()]
        if value not in known:
            raise ValueError(f"unknown built-in dataset {value!r} (known: {', '.join(known)})")
        return value

    @field_validator("dataset", "raw")
    @classmethod
    def _path(cls, value: str, info: ValidationInfo) -> str:
        return _resolve(value, info)

    @model_validator(mode="after")
    def _one_source(self) -> CultureSpec:
        from dlirl.data.builtin import list_builtin

        sources = [k for k in ("preset", "builtin", "dataset", "raw") if getattr(self, k) is not None]
        if len(sources) != 1:
            raise ValueError("give exactly one of preset, builtin, dataset, raw")
        if self.raw is not None and self.format is None:
            from dlirl.data.readers import READERS

            raise key_error("format", f"a raw source needs a format ({', '.join(READERS)})")
        if self.raw is None and self.format is not None:
            raise key_error("format", "only a raw source has a format")
        if self.series is not None:
            if self.builtin is None:
                raise key_error("series", "only a built-in dataset has series")
            known = next(b["series"] for b in list_builtin() if b["name"] == self.builtin)
            if self.series not in known:
                raise key_error("series", f"unknown series {self.series!r} of {self.builtin!r} "
                                           f"(known: {', '.join(known)})")
        if "name" in self.model_fields_set:
            check_name(self.name, "culture name", lambda m: key_error("name", m))
            return self
        # the default name comes from the source; a path's last part must be a safe name too
        value = getattr(self, sources[0])
        derived = Path(value).stem if sources[0] == "preset" else (
            value if sources[0] == "builtin" else Path(value).name)
        check_name(derived, f"the name taken from {sources[0]}",
                   lambda m: key_error("name", f"{m}; give one with name = ..."))
        return self.model_copy(update={"name": derived})

    def to_json(self) -> dict[str, Any]:
        return self.model_dump(exclude_none=True)


# ----------------------------------------------------------------------------------- tables
class Schemes(Table):
    direct: StrictBool = True
    replay: StrictBool = True  # reference: the logged drive replayed
    constant_velocity: StrictBool = True  # reference: every ego keeps its speed
    cross_fractions: Fractions = Field(PAPER_CROSS_FRACTIONS, alias="cross_cultural")
    cumulants: Annotated[tuple[Cumulants, ...], AfterValidator(unique)] = CUMULANT_MODES
    localized_fractions: Fractions = Field(PAPER_LOCALIZED_FRACTIONS, alias="localized")
    idm_fractions: Fractions = Field(PAPER_CROSS_FRACTIONS + (1.0,), alias="idm")
    ablations: Annotated[tuple[Ablation, ...], AfterValidator(unique)] = ABLATIONS
    # absolute amounts of target vehicles, for every scheme (checked against each target's
    # training vehicles once its features exist: dlirl.experiments.runner.prepare)
    vehicles: Annotated[tuple[PositiveInt, ...], AfterValidator(unique)] = ()

    @model_validator(mode="after")
    def _reference(self) -> Schemes:
        if 1.0 not in self.localized_fractions:
            raise key_error("localized", "must include 1.0 (the reference of the "
                                          "data-dependence reduction)")
        return self


class TrainSettings(Table):
    archetype_epochs: PositiveInt = 10
    localized_epochs: PositiveInt = 10
    batch_size: PositiveInt = 128
    archetype_seed: Seed = 0
    recalibration_prior: float | str = "auto"  # dlirl.train.dlirl.recalibrate(prior=...)
    # the state every model sees: a FeatureSchema.named name (TOML key `schema`)
    # (default driving: it drives best, BENCHMARKS.md "The driving state in closed loop")
    feature_schema: Annotated[StrictStr, _named(
        "dlirl.features.schema", "SCHEMA_NAMES", "state schema")] = Field("driving", alias="schema")
    # the archetype's state encoder: dlirl.models.dlirl.ENCODERS (the CLI's --encoder)
    encoder: Annotated[StrictStr, _named("dlirl.models.dlirl", "ENCODERS", "encoder")] = "small"
    # where torch trains and infers (dlirl.torchdevice.resolve_device); not in the cache keys
    device: Literal["cpu", "cuda", "auto"] = "cpu"
    # training that recovers from its own errors (dlirl.train.recovery.RECOVERY_METHODS), for
    # the archetype's Ψ and the localized LSTM; recalibration of w never uses it. Default:
    # perturbed histories where the state sees the front gap, else none (_default_recovery)
    recovery: Annotated[StrictStr, _named(
        "dlirl.train.choices", "RECOVERY_METHODS", "recovery method")] = "perturb"
    # how the archetype and the localized LSTM choose their epoch (dlirl.train.selection):
    # the validation loss, or driving the validation vehicles in closed loop
    selection: Annotated[StrictStr, _named(
        "dlirl.train.choices", "SELECTIONS", "selection")] = "closed-loop"
    # the archetype's lane-change starts (docs/models.md, "Lane-change starts"): their weight in
    # the lateral loss, and the lateral decision: "expected" (the expected ay) or "hazard"
    # (starts drawn, the scale fitted to the source's logged starts). Left out of the cache
    # keys at these defaults (dlirl.experiments.runner.archetype_train_key)
    lane_change_weight: Annotated[StrictFloat | StrictInt, Field(ge=1, le=1e6)] = 1.0
    lane_changes: Literal["expected", "hazard"] = "expected"
    # the archetype's culture vectors: "none" (one w for every source driver, the paper) or
    # "driver_type" (one w per value of the source dataset's driver_type column, learned on
    # the source; acting uses GPI over them, recalibration starts from their mean; docs/
    # models.md, "Culture vector"). Left out of the cache keys at the default
    groups: Literal["none", "driver_type"] = "none"
    # the localized scheme's model: one LSTM (1) or a seed ensemble of K, members of seeds
    # S..S+K-1 (S the run's seed) driven as one policy (docs/models.md, "Ensembles of seeds");
    # left out of the cache keys at the default
    localized_ensemble: Annotated[StrictInt, Field(ge=1, le=MAX_MEMBERS)] = 1

    @model_validator(mode="before")
    @classmethod
    def _default_recovery(cls, data: Any) -> Any:
        """Without a ``recovery`` key: perturb (the measured best, BENCHMARKS.md) where the
        state has the front gap it needs, none with the paper state."""
        from dlirl.features.schema import SCHEMA_COLUMNS
        from dlirl.train.choices import default_recovery

        if isinstance(data, dict) and "recovery" not in data:
            cols = SCHEMA_COLUMNS.get(str(data.get("schema", "driving")), ())
            data = {**data, "recovery": default_recovery(cols)}
        return data

    @model_validator(mode="after")
    def _recovery_state(self) -> TrainSettings:
        from dlirl.features.schema import FeatureSchema

        # the recovery targets are spacing-based: the state must see the gap (the experiment
        # always has the culture's dataset, the other need of check_recovery)
        if self.recovery != "none" and "gap_front" not in FeatureSchema.named(
                self.feature_schema).columns:
            raise key_error("recovery", f"{self.recovery!r} needs a state with the front gap "
                                        f"(schema driving or car-following, not "
                                        f"{self.feature_schema!r})")
        return self

    @field_validator("recalibration_prior", mode="before")
    @classmethod
    def _prior(cls, value: Any) -> float | str:
        try:
            prior = check_prior(value)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        if prior != "auto" and not math.isfinite(float(prior)):
            raise ValueError(f"prior must be 'auto' or a finite number >= 0, not {value!r}")
        return prior


class SimSettings(Table):
    egos: Annotated[StrictInt, Field(ge=0)] = 100  # test vehicles per run; 0 = every one
    # every scheme runs under each setting: "log" replays the others, "idm" makes followers react
    agents: Annotated[tuple[Agents, ...], BeforeValidator(_one_or_list),
                      Field(min_length=1), AfterValidator(unique)] = ("log",)
    stochastic: StrictBool = False


class MetricsSettings(Table):
    headline: Annotated[tuple[Annotated[StrictStr, AfterValidator(_metric)], ...],
                        Field(min_length=1), AfterValidator(unique)] = DEFAULT_HEADLINE
    margin: Annotated[StrictFloat, Field(ge=0)] = 0.1  # relative non-inferiority margin
    bootstrap: Annotated[StrictInt, Field(ge=100)] = 1000  # resamples
    confidence: Annotated[StrictFloat, Field(gt=0, lt=1)] = 0.9
    realism_rollouts: Annotated[StrictInt, AfterValidator(_rollouts)] = 8  # K; 0 = off


class ExperimentConfig(Table):
    internal_keys: ClassVar[frozenset[str]] = frozenset({"base_dir"})

    name: StrictStr = "experiment"
    source: CultureSpec = Field(description="the culture the archetype is learned on, a "
                                            "[source] table")
    targets: Annotated[tuple[CultureSpec, ...], Field(
        min_length=1, validation_alias=AliasChoices("targets", "target"),
        description="give at least one [[targets]] table")]
    seeds: Seeds = (0,)
    # the defaults are immutable, so one instance each serves every config
    schemes: Schemes = Schemes.model_validate({})
    train: TrainSettings = TrainSettings.model_validate({})
    sim: SimSettings = SimSettings()
    metrics: MetricsSettings = MetricsSettings()
    split_seed: Seed = 0
    test_share: Annotated[StrictFloat, Field(gt=0, lt=1)] = 0.3
    base_dir: str = "."  # relative dataset paths are resolved against the config's folder

    @model_validator(mode="after")
    def _unique_targets(self) -> ExperimentConfig:
        names = [t.name for t in self.targets]
        for i, n in enumerate(names):
            if n in names[:i]:
                raise key_error("targets", f"names must be unique, {n!r} is given twice")
        return self

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "source": self.source.to_json(),
            "targets": [t.to_json() for t in self.targets],
            **self.model_dump(mode="json", include={"seeds", "schemes", "train", "sim", "metrics",
                                                    "split_seed", "test_share"}),
        }


# --------------------------------------------------------------------------------- defaults
#: The tables of a config file by name ([source] and [[targets]] are cultures alike).
_TABLES: dict[str, type[Table]] = {"": ExperimentConfig, "train": TrainSettings,
                                   "sim": SimSettings, "metrics": MetricsSettings,
                                   "schemes": Schemes, "source": CultureSpec,
                                   "targets": CultureSpec}


def default(key: str) -> Any:
    """The default of a config key, by its path in the file (``train.archetype_epochs``,
    ``sim.agents``, ``split_seed``, ``targets.minutes``). The CLI's flags that set what a key
    sets take their defaults from here, so that the two cannot disagree
    (docs/architecture.md, "Configuration")."""
    table, _, name = key.rpartition(".")
    for field_name, f in _TABLES[table].model_fields.items():
        if (f.alias or field_name) == name and not f.is_required():
            return f.default
    raise KeyError(f"no config key {key!r} with a default")


# ----------------------------------------------------------------------------------- entry
def parse_config(doc: dict[str, Any], *, base_dir: Path = Path("."),
                 check_paths: bool = True) -> ExperimentConfig:
    """Validate a config document (the parsed TOML) into an ExperimentConfig; ConfigError names
    the key path of the first bad value."""
    cfg = validate(ExperimentConfig, doc,
                   context={"base_dir": Path(base_dir), "check_paths": check_paths})
    return cfg.model_copy(update={"base_dir": str(base_dir)})


def load_config(path: str | Path, *, check_paths: bool = True) -> ExperimentConfig:
    """Read and validate an experiment TOML file (``check_paths=False``: dataset and raw paths
    may be missing, for ``--plan``)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file")
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    try:
        return parse_config(doc, base_dir=path.parent.resolve(), check_paths=check_paths)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
