"""Experiment configuration: a TOML file naming the source, the targets, the schemes, the
amounts of target data and the seeds. Everything is validated before any run starts; a bad
value is a ConfigError naming its key."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dlirl.errors import ConfigError
from dlirl.train import check_prior

#: The paper's fractions: cross-cultural at 1.33 % and 2.2 %, localized at 5 ... 100 %.
PAPER_CROSS_FRACTIONS = (0.0133, 0.022)
PAPER_LOCALIZED_FRACTIONS = (0.05, 0.2, 0.3, 0.5, 0.8, 1.0)
CUMULANT_MODES = ("learned", "state")
ABLATIONS = ("w+head", "full")
AGENTS = ("log", "idm")


@dataclass(frozen=True)
class CultureSpec:
    """Where a culture's data comes from: exactly one of preset, builtin, dataset, raw."""

    name: str
    preset: str | None = None  # synthetic SUMO culture: preset name or TOML path
    minutes: float = 10.0  # simulated minutes of a synthetic culture
    seed: int = 0  # SUMO seed of a synthetic culture
    builtin: str | None = None  # a built-in dataset (dlirl data list)
    series: str | None = None  # series of a built-in dataset that has several
    dataset: str | None = None  # a canonical dataset folder
    raw: str | None = None  # a raw file/folder, ingested with ``format``
    format: str | None = None
    longitudinal_only: bool = False  # the data has no lateral motion (e.g. NGSIM I-80 lane 1)

    def to_json(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if v is not None}


@dataclass(frozen=True)
class Schemes:
    direct: bool = True
    cross_fractions: tuple[float, ...] = PAPER_CROSS_FRACTIONS
    cumulants: tuple[str, ...] = CUMULANT_MODES
    localized_fractions: tuple[float, ...] = PAPER_LOCALIZED_FRACTIONS
    idm_fractions: tuple[float, ...] = PAPER_CROSS_FRACTIONS + (1.0,)
    ablations: tuple[str, ...] = ABLATIONS
    vehicles: tuple[int, ...] = ()  # absolute amounts of target vehicles, for every scheme
    replay: bool = True  # reference scheme: drives the log (the floor)
    constant_velocity: bool = True  # reference scheme: a = 0


@dataclass(frozen=True)
class TrainSettings:
    archetype_epochs: int = 10
    localized_epochs: int = 10
    batch_size: int = 128
    archetype_seed: int = 0
    recalibration_prior: float | str = "auto"  # dlirl.train.dlirl.recalibrate(prior=...)


@dataclass(frozen=True)
class SimSettings:
    egos: int = 100  # test vehicles driven per run (seeded choice); 0 = every test vehicle
    agents: tuple[str, ...] = ("log",)  # every scheme runs once per entry
    stochastic: bool = False


@dataclass(frozen=True)
class MetricsSettings:
    realism_rollouts: int = 8  # K stochastic rollouts for the realism score; 0 = off


@dataclass(frozen=True)
class ExperimentConfig:
    name: str
    source: CultureSpec
    targets: tuple[CultureSpec, ...]
    seeds: tuple[int, ...]
    schemes: Schemes = field(default_factory=Schemes)
    train: TrainSettings = field(default_factory=TrainSettings)
    sim: SimSettings = field(default_factory=SimSettings)
    metrics: MetricsSettings = field(default_factory=MetricsSettings)
    split_seed: int = 0
    test_share: float = 0.3
    base_dir: str = "."  # relative dataset paths are resolved against the config's folder

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "source": self.source.to_json(),
            "targets": [t.to_json() for t in self.targets],
            "seeds": list(self.seeds),
            "schemes": {k: (list(v) if isinstance(v, tuple) else v)
                        for k, v in self.schemes.__dict__.items()},
            "train": dict(self.train.__dict__),
            "sim": {k: (list(v) if isinstance(v, tuple) else v)
                    for k, v in self.sim.__dict__.items()},
            "metrics": dict(self.metrics.__dict__),
            "split_seed": self.split_seed,
            "test_share": self.test_share,
        }


def _fraction_list(value: Any, key: str) -> tuple[float, ...]:
    if not isinstance(value, list):
        raise ConfigError(f"{key}: expected a list of fractions, got {value!r}")
    out = []
    for i, f in enumerate(value):
        if isinstance(f, bool) or not isinstance(f, int | float) or not (0.0 < float(f) <= 1.0):
            raise ConfigError(f"{key}[{i}]: fraction {f!r} is outside (0, 1]")
        out.append(float(f))
    return tuple(out)


def _culture(d: Any, key: str, base: Path, *, check_paths: bool = True) -> CultureSpec:
    from dlirl.data.builtin import list_builtin
    from dlirl.synth.presets import list_presets

    if not isinstance(d, dict):
        raise ConfigError(f"{key}: expected a table")
    known = {"name", "preset", "minutes", "seed", "builtin", "series", "dataset", "raw", "format",
             "longitudinal_only"}
    extra = set(d) - known
    if extra:
        raise ConfigError(f"{key}.{sorted(extra)[0]}: unknown key (known: {', '.join(sorted(known))})")
    sources = [k for k in ("preset", "builtin", "dataset", "raw") if k in d]
    if len(sources) != 1:
        raise ConfigError(f"{key}: give exactly one of preset, builtin, dataset, raw")
    kind = sources[0]
    value = str(d[kind])
    if kind == "preset" and not value.endswith(".toml") and value not in list_presets():
        raise ConfigError(f"{key}.preset: unknown culture {value!r} "
                          f"(known: {', '.join(list_presets())}, or a .toml file)")
    if kind == "builtin" and value not in [b["name"] for b in list_builtin()]:
        raise ConfigError(f"{key}.builtin: unknown built-in dataset {value!r}")
    if kind in ("dataset", "raw") or (kind == "preset" and value.endswith(".toml")):
        p = Path(value) if Path(value).is_absolute() else base / value
        if check_paths and not p.exists():
            raise ConfigError(f"{key}.{kind}: {p} does not exist")
        value = str(p)
    if kind == "raw" and "format" not in d:
        raise ConfigError(f"{key}.format: a raw source needs a format (highd, ad4che, ngsim, sumo-fcd)")
    minutes = d.get("minutes", 10.0)
    if not isinstance(minutes, int | float) or minutes <= 0:
        raise ConfigError(f"{key}.minutes: must be a positive number, got {minutes!r}")
    name = str(d.get("name", d.get("preset", d.get("builtin", Path(value).name))))
    return CultureSpec(
        name=name, minutes=float(minutes), seed=int(d.get("seed", 0)),
        series=d.get("series"), format=d.get("format"),
        longitudinal_only=bool(d.get("longitudinal_only", False)),
        **{kind: value},
    )


def parse_config(doc: dict[str, Any], *, base_dir: Path = Path("."),
                 check_paths: bool = True) -> ExperimentConfig:
    """Validate a config document (the parsed TOML) into an ExperimentConfig."""
    if "source" not in doc:
        raise ConfigError("source: missing (the culture the archetype is learned on)")
    source = _culture(doc["source"], "source", base_dir, check_paths=check_paths)
    targets_doc = doc.get("targets", doc.get("target"))
    if not isinstance(targets_doc, list) or not targets_doc:
        raise ConfigError("targets: give at least one [[targets]] table")
    targets = tuple(_culture(t, f"targets[{i}]", base_dir, check_paths=check_paths)
                    for i, t in enumerate(targets_doc))
    names = [t.name for t in targets]
    if len(set(names)) != len(names):
        raise ConfigError(f"targets: names must be unique, got {names}")
    seeds = doc.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds:
        raise ConfigError("seeds: give at least one seed (a non-empty list of integers)")
    if not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise ConfigError(f"seeds: expected integers, got {seeds!r}")
    s = doc.get("schemes", {})
    if not isinstance(s, dict):
        raise ConfigError("schemes: expected a table")
    cum = tuple(s.get("cumulants", CUMULANT_MODES))
    for c in cum:
        if c not in CUMULANT_MODES:
            raise ConfigError(f"schemes.cumulants: unknown mode {c!r} (known: learned, state)")
    abl = tuple(s.get("ablations", ABLATIONS))
    for a in abl:
        if a not in ABLATIONS:
            raise ConfigError(f"schemes.ablations: unknown ablation {a!r} (known: w+head, full)")
    vehicles = s.get("vehicles", [])
    if not isinstance(vehicles, list) or any(
            not isinstance(v, int) or isinstance(v, bool) or v < 1 for v in vehicles):
        raise ConfigError(f"schemes.vehicles: expected positive integers, got {vehicles!r}")
    schemes = Schemes(
        direct=bool(s.get("direct", True)),
        cross_fractions=_fraction_list(s.get("cross_cultural", list(PAPER_CROSS_FRACTIONS)),
                                       "schemes.cross_cultural"),
        cumulants=cum,
        localized_fractions=_fraction_list(s.get("localized", list(PAPER_LOCALIZED_FRACTIONS)),
                                           "schemes.localized"),
        idm_fractions=_fraction_list(s.get("idm", [*PAPER_CROSS_FRACTIONS, 1.0]), "schemes.idm"),
        ablations=abl,
        vehicles=tuple(int(v) for v in vehicles),
        replay=bool(s.get("replay", True)),
        constant_velocity=bool(s.get("constant_velocity", True)),
    )
    if 1.0 not in schemes.localized_fractions:
        raise ConfigError("schemes.localized: must include 1.0 (the reference of the "
                          "data-dependence reduction)")
    t = doc.get("train", {})
    train = TrainSettings(
        archetype_epochs=_positive_int(t.get("archetype_epochs", 10), "train.archetype_epochs"),
        localized_epochs=_positive_int(t.get("localized_epochs", 10), "train.localized_epochs"),
        batch_size=_positive_int(t.get("batch_size", 128), "train.batch_size"),
        archetype_seed=int(t.get("archetype_seed", 0)),
        recalibration_prior=_keyed(check_prior, t.get("recalibration_prior", "auto"),
                                   "train.recalibration_prior"),
    )
    m = doc.get("sim", {})
    agents = m.get("agents", "log")
    agents = [agents] if isinstance(agents, str) else agents
    if not isinstance(agents, list) or not agents:
        raise ConfigError(f"sim.agents: expected 'log', 'idm' or a list of them, got {agents!r}")
    for a in agents:
        if a not in AGENTS:
            raise ConfigError(f"sim.agents: unknown value {a!r} (known: log, idm)")
    egos = m.get("egos", 100)
    if not isinstance(egos, int) or egos < 0:
        raise ConfigError(f"sim.egos: expected a non-negative integer, got {egos!r}")
    sim = SimSettings(egos=egos, agents=tuple(dict.fromkeys(agents)),
                      stochastic=bool(m.get("stochastic", False)))
    k = doc.get("metrics", {}).get("realism_rollouts", 8)
    if not isinstance(k, int) or isinstance(k, bool) or (k != 0 and k < 8):
        raise ConfigError(f"metrics.realism_rollouts: expected 0 (off) or at least 8, got {k!r}")
    metrics = MetricsSettings(realism_rollouts=k)
    test_share = doc.get("test_share", 0.3)
    if not isinstance(test_share, int | float) or not (0.0 < test_share < 1.0):
        raise ConfigError(f"test_share: must lie in (0, 1), got {test_share!r}")
    return ExperimentConfig(
        name=str(doc.get("name", "experiment")), source=source, targets=targets,
        seeds=tuple(int(x) for x in seeds), schemes=schemes, train=train, sim=sim,
        metrics=metrics,
        split_seed=int(doc.get("split_seed", 0)), test_share=float(test_share),
        base_dir=str(base_dir),
    )


def _keyed(check: Any, v: Any, key: str) -> Any:
    """``check(v)``, its ConfigError prefixed with the config key."""
    try:
        return check(v)
    except ConfigError as exc:
        raise ConfigError(f"{key}: {exc}") from None


def _positive_int(v: Any, key: str) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
        raise ConfigError(f"{key}: expected a positive integer, got {v!r}")
    return v


def load_config(path: str | Path) -> ExperimentConfig:
    """Read and validate an experiment TOML file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file")
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    return parse_config(doc, base_dir=path.parent.resolve())
