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

from dataclasses import dataclass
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
    """The folder of one run."""

    path: Path

    @property
    def key(self) -> str:
        return self.path.name

    @property
    def result(self) -> Path:
        """result.json: the run's record (no timing); a run that has it is finished."""
        return self.path / "result.json"

    @property
    def timing(self) -> Path:
        return self.path / "timing.json"

    @property
    def profile(self) -> Path:
        return self.path / "profile.json"

    @property
    def rollouts(self) -> Path:
        return self.path / "rollouts"

    @property
    def tracks(self) -> Path:
        """The rollouts' tracks (a canonical dataset's tracks file)."""
        return self.rollouts / TRACKS_FILE

    @property
    def model(self) -> Path:
        return self.path / "model"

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

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))

    # ------------------------------------------------------------------------ top level
    @property
    def config(self) -> Path:
        return self.out / "config.json"

    @property
    def metrics(self) -> Path:
        return self.out / "metrics.json"

    @property
    def report(self) -> Path:
        return self.out / "report.html"

    @property
    def timing(self) -> Path:
        return self.out / "timing.json"

    @property
    def cache(self) -> Cache:
        return Cache(self.out / "cache")

    # ----------------------------------------------------------------------------- runs
    @property
    def runs(self) -> Path:
        return self.out / "runs"

    def run(self, key: str) -> RunDir:
        return RunDir(self.runs / key)

    def run_staging_model(self, key: str) -> Path:
        """Where a run's trained model is saved before the run's folder is written (hidden:
        never taken for a run)."""
        return self.runs / f".{key}.model"

    def finished_runs(self) -> list[RunDir]:
        """The run folders holding a result, sorted by key."""
        return [RunDir(p.parent) for p in sorted(self.runs.glob("*/result.json"))]


def is_dataset(path: Path) -> bool:
    """A complete canonical dataset folder (its meta is written last)."""
    return (path / META_FILE).is_file()


def is_model(path: Path) -> bool:
    """A complete model folder."""
    from dlirl.models.format import META  # imports torch: only where a model is checked

    return (path / META).is_file()


def tracks_file(dataset: Path) -> Path:
    return dataset / TRACKS_FILE
