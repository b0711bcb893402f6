"""Training data for the CLI: a canonical dataset (features extracted on the fly) or a features
folder from ``dlirl features``, split by vehicle, with a seeded fraction of training vehicles."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dlirl.errors import ConfigError, DataFormatError
from dlirl.features.samples import Samples
from dlirl.features.schema import PREV_ACTION_COLUMNS, FeatureSchema
from dlirl.features.splits import SPLITS, Split, make_split, select_fraction

MANIFEST = "manifest.json"


@dataclass
class SplitSamples:
    """Samples per split of one culture, with the split and the culture label."""

    train: Samples
    val: Samples
    test: Samples
    split: Split
    culture: str | None

    def fraction(self, fraction: float, seed: int, *, what: str, min_samples: int
                 ) -> tuple[Samples, Samples, int]:
        """Samples of a seeded ``fraction`` of the training vehicles (and the same fraction of the
        validation vehicles), and the number of training vehicles drawn.

        ConfigError where the draw has fewer than ``min_samples`` training samples.
        """
        if not (0.0 < fraction <= 1.0):
            raise ConfigError(f"--fraction must lie in (0, 1], got {fraction}")
        keys = np.unique(self.train.vehicle_keys())
        if keys.size == 0:
            raise ConfigError("the dataset has no training vehicles")
        chosen = select_fraction(keys, fraction, seed)
        tr = self.train.select(np.isin(self.train.vehicle_keys(), chosen))
        if len(tr) < min_samples:
            raise ConfigError(
                f"fraction {fraction:g} of {keys.size} training vehicles ({len(self.train)} samples) "
                f"selects {len(chosen)} vehicle(s) with {len(tr)} samples; {what} needs at least "
                f"{min_samples} samples: use a larger --fraction or more data")
        vkeys = np.unique(self.val.vehicle_keys())
        va = self.val
        if vkeys.size:
            va = self.val.select(np.isin(self.val.vehicle_keys(), select_fraction(vkeys, fraction, seed)))
        return tr, va, len(chosen)


def load_split_samples(path: str | Path, *, schema: FeatureSchema | None = None,
                       split_seed: int = 0, progress: bool = False) -> SplitSamples:
    """Samples of ``path`` per split: a features folder (manifest.json + shards) as written, or a
    canonical dataset, extracted with ``schema`` and split by vehicle with ``split_seed``.

    A split of one shard folder stays memory-mapped (docs/features.md): the trainers draw
    their minibatches from it by index, and ``SplitSamples.fraction`` gathers only the rows of
    the vehicles it draws."""
    path = Path(path)
    if (path / MANIFEST).is_file():
        return _from_features(path, schema)
    from dlirl.data.dataset import Dataset
    from dlirl.features.extract import extract

    ds = Dataset.open(path)
    samples, _ = extract(ds, schema or FeatureSchema(), progress=progress)
    split = make_split(samples, "vehicle", seed=split_seed)
    parts = {s: split.samples(samples, s) for s in SPLITS}
    return SplitSamples(parts["train"], parts["val"], parts["test"], split, ds.meta.culture)


def _from_features(path: Path, schema: FeatureSchema | None) -> SplitSamples:
    mpath = path / MANIFEST
    try:
        manifest = json.loads(mpath.read_text())
        own = FeatureSchema.from_json(manifest["schema"])
        split = Split.from_json(manifest["split"], file=mpath)
        shards = manifest["shards"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise DataFormatError(f"not a dlirl features manifest ({exc})", file=mpath) from None
    dropped = schema is not None and schema == own.without(*PREV_ACTION_COLUMNS)
    if schema is not None and not dropped:
        schema.check_compatible(own, what=f"features in {path}")
    parts: dict[str, Samples] = {}
    for s in SPLITS:
        loaded = [Samples.load(path / f) for f in shards.get(s, [])]
        parts[s] = Samples.concat(loaded) if loaded else _empty(own)
    if dropped:  # a model trained without the previous action takes these features without it
        from dlirl.train.copycat import without_prev_action

        parts = {s: without_prev_action(p) for s, p in parts.items()}
    return SplitSamples(parts["train"], parts["val"], parts["test"], split, manifest.get("culture"))


def _empty(schema: FeatureSchema) -> Samples:
    w, f = schema.window, schema.n_features
    z = np.zeros
    return Samples(schema=schema, states=z((0, w, f), np.float32), actions=z((0, 2), np.float32),
                   next_states=z((0, w, f), np.float32), next_actions=z((0, 2), np.float32),
                   has_next=z(0, bool), gaps=z((0, 8), np.float32),
                   closing_speeds=z((0, 8), np.float32), recording_id=np.array([], dtype="U1"),
                   track_id=z(0, np.int64), frame=z(0, np.int64), t=z(0, np.float64))
