"""Every path of an experiment folder, in one place (docs/experiments.md, "The experiment
folder"). The runner, metrics.json, the commands and the report ask a ``Workspace`` where a
file lives; none of them spells the layout itself::

    OUT/config.json                    the config as run
    OUT/metrics.json, OUT/report.html  the results and the page
    OUT/timing.json                    wall times of the last invocation
    OUT/cache/cultures/<key>/          canonical datasets (synthetic, built-in or ingested)
    OUT/cache/features/<key>/          {train,val,test}.npz, manifest.json, vehicles.json
    OUT/cache/archetypes/<key>/        an archetype model (<key>.checkpoints/ while it trains)
    OUT/cache/reference/<target>.*     .parquet (drives), .per_ego.parquet, .json (profile), .key
    OUT/runs/<key>/                    result.json, timing.json, profile.json, rollouts/, model/
    OUT/runs/.<key>.model/             a run's trained model before its folder is written
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from dlirl.data.dataset import META_FILE, TRACKS_FILE

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class FeaturesDir:
    """A prepared features folder: the samples of each split, the split manifest, and the km
    each vehicle drove."""

    path: Path

    def split(self, name: str) -> Path:
        return self.path / f"{name}.npz"

    @property
    def manifest(self) -> Path:
        return self.path / "manifest.json"

    @property
    def vehicles(self) -> Path:
        """Written last: a folder that has it is complete."""
        return self.path / "vehicles.json"


@dataclass(frozen=True)
class ReferenceFiles:
    """The logged drives of a target's test egos and what is measured on them."""

    drives: Path  # drives table (parquet)
    per_ego: Path  # the replay's per-ego table (parquet)
    profile: Path  # their culture profile (json)
    key: Path  # the cache key they were made for, written last


@dataclass(frozen=True)
class RunDir:
    """The folder of one run (``RunDir.at(path)``); a run whose ``result`` exists is finished."""

    path: Path
    result: Path  # result.json: the run's record (no timing)
    timing: Path  # timing.json: its wall times
    profile: Path  # profile.json: the rollouts' culture profile
    rollouts: Path  # the simulator's output folder
    tracks: Path  # the rollouts' tracks (a canonical dataset's tracks file)
    model: Path  # the model the run trained, where it trained one

    @classmethod
    def at(cls, path: Path) -> RunDir:
        return cls(path=path, result=path / "result.json", timing=path / "timing.json",
                   profile=path / "profile.json", rollouts=path / "rollouts",
                   tracks=path / "rollouts" / TRACKS_FILE, model=path / "model")

    @property
    def key(self) -> str:
        return self.path.name

    def is_finished(self) -> bool:
        return self.result.is_file()


@dataclass(frozen=True)
class Cache:
    """The prepared inputs shared by the runs (OUT/cache, or any folder a benchmark keeps)."""

    root: Path

    def culture(self, key: str) -> Path:
        return self.root / "cultures" / key

    def features(self, key: str) -> FeaturesDir:
        return FeaturesDir(self.root / "features" / key)

    def archetype(self, key: str) -> Path:
        return self.root / "archetypes" / key

    def archetype_checkpoints(self, key: str) -> Path:
        return self.root / "archetypes" / f"{key}.checkpoints"

    @property
    def reference_dir(self) -> Path:
        return self.root / "reference"

    def reference(self, target: str) -> ReferenceFiles:
        d = self.reference_dir
        return ReferenceFiles(drives=d / f"{target}.parquet",
                              per_ego=d / f"{target}.per_ego.parquet",
                              profile=d / f"{target}.json", key=d / f"{target}.key")


@dataclass(frozen=True)
class Workspace:
    """An experiment folder ``out``: where each of its files lives."""

    out: Path
    config: Path = field(init=False)  # the config as run
    metrics: Path = field(init=False)
    report: Path = field(init=False)
    timing: Path = field(init=False)  # wall times of the last invocation
    cache: Cache = field(init=False)
    runs: Path = field(init=False)

    def __post_init__(self) -> None:
        out = Path(self.out)
        for name, value in (("out", out), ("config", out / "config.json"),
                            ("metrics", out / "metrics.json"), ("report", out / "report.html"),
                            ("timing", out / "timing.json"), ("cache", Cache(out / "cache")),
                            ("runs", out / "runs")):
            object.__setattr__(self, name, value)  # frozen: set once, here

    def run(self, key: str) -> RunDir:
        return RunDir.at(self.runs / key)

    def run_staging_model(self, key: str) -> Path:
        """Where a run's trained model is saved before the run's folder is written (hidden:
        never taken for a run)."""
        return self.runs / f".{key}.model"

    def finished_runs(self) -> list[RunDir]:
        """The run folders holding a result, sorted by key."""
        return [RunDir.at(p.parent) for p in sorted(self.runs.glob("*/result.json"))]


def is_dataset(path: Path) -> bool:
    """A complete canonical dataset folder (its meta is written last)."""
    return (path / META_FILE).is_file()


def is_model(path: Path) -> bool:
    """A complete model folder."""
    from dlirl.models.format import META  # imports torch: only where a model is checked

    return (path / META).is_file()


def tracks_file(dataset: Path) -> Path:
    return dataset / TRACKS_FILE
