"""Splits by recording or by vehicle (never by window) and seeded data fractions by vehicle.

A vehicle key is ``"recording/track"``. Every draw starts from the sorted unique keys and one
seeded permutation, so the same seed gives the same split whatever order the keys came in, and
fractions are nested: the vehicles of 1 % are a subset of those of 2 % for the same seed.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dlirl.data.dataset import Dataset
from dlirl.errors import ConfigError, DataFormatError
from dlirl.features.samples import Samples
from dlirl.io import read_json, write_json

SPLITS = ("train", "val", "test")
METHODS = ("vehicle", "recording")
MANIFEST_VERSION = 1


def vehicle_keys(data: Dataset | Samples | np.ndarray) -> np.ndarray:
    """Sorted unique "recording/track" keys of a dataset's or samples' vehicles (or of an
    array of such keys)."""
    if isinstance(data, np.ndarray):
        return np.unique(data)
    if isinstance(data, Samples):
        return np.unique(data.vehicle_keys())
    v = data.tracks[["recording_id", "track_id"]].drop_duplicates()
    keys = v["recording_id"].astype(str).to_numpy().astype("U") + "/" + v["track_id"].astype(
        str).to_numpy().astype("U")
    return np.unique(keys)


def _permutation(keys: Iterable[str], seed: int) -> np.ndarray:
    uniq = np.unique(np.asarray(list(keys), dtype=str))
    return uniq[np.random.default_rng(seed).permutation(uniq.size)]


def _counts(n: int, test: float, val: float, what: str) -> tuple[int, int]:
    for name, f in (("test", test), ("val", val)):
        if not 0.0 <= f < 1.0:
            raise ConfigError(f"split share {name}={f} must lie in [0, 1)")
    if test + val >= 1.0:
        raise ConfigError(f"split shares test={test} + val={val} leave nothing to train on")
    n_test = max(1, round(test * n)) if test > 0 else 0
    n_val = max(1, round(val * n)) if val > 0 else 0
    if n - n_test - n_val < 1:
        raise ConfigError(f"{n} {what}(s) are too few for test={test} and val={val}: "
                          "nothing is left to train on")
    return n_test, n_val


@dataclass
class Split:
    """Vehicle keys per split, with how they were drawn."""

    method: str
    seed: int
    test_share: float
    val_share: float
    train: list[str]
    val: list[str]
    test: list[str]
    recordings: dict[str, list[str]] = field(default_factory=dict)  # by-recording splits only

    def keys(self, split: str) -> list[str]:
        if split not in SPLITS:
            raise ConfigError(f"unknown split {split!r} (choose from {', '.join(SPLITS)})")
        return list(getattr(self, split))

    def mask(self, samples: Samples, split: str) -> np.ndarray:
        """Boolean mask of the samples of ``split``."""
        return np.isin(samples.vehicle_keys(), np.asarray(self.keys(split), dtype=str))

    def samples(self, samples: Samples, split: str) -> Samples:
        return samples.select(self.mask(samples, split))

    def dataset(self, dataset: Dataset, split: str) -> Dataset:
        """The rows of ``split``'s vehicles."""
        pairs = [(k.rsplit("/", 1)[0], int(k.rsplit("/", 1)[1])) for k in self.keys(split)]
        return dataset.filter(tracks=pairs)

    def fraction(self, fraction: float, seed: int | None = None) -> list[str]:
        """A seeded fraction of the training vehicles (see ``select_fraction``)."""
        return select_fraction(self.train, fraction, self.seed if seed is None else seed)

    def to_json(self) -> dict[str, Any]:
        return {"manifest_version": MANIFEST_VERSION, "method": self.method, "seed": self.seed,
                "test_share": self.test_share, "val_share": self.val_share,
                "counts": {s: len(getattr(self, s)) for s in SPLITS},
                "recordings": self.recordings,
                **{s: list(getattr(self, s)) for s in SPLITS}}

    @classmethod
    def from_json(cls, d: dict[str, Any], *, file: object = None) -> Split:
        try:
            split = cls(method=str(d["method"]), seed=int(d["seed"]),
                        test_share=float(d["test_share"]), val_share=float(d["val_share"]),
                        train=[str(k) for k in d["train"]], val=[str(k) for k in d["val"]],
                        test=[str(k) for k in d["test"]],
                        recordings={str(k): [str(r) for r in v]
                                    for k, v in d.get("recordings", {}).items()})
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise DataFormatError(f"not a split manifest ({exc})", file=file) from None
        if split.method not in METHODS:
            raise DataFormatError(f"unknown split method {split.method!r}", file=file,
                                  column="method")
        return split

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> Split:
        d = read_json(path, what="split manifest")
        if not isinstance(d, dict):
            raise DataFormatError("not a split manifest", file=path)
        return cls.from_json(d.get("split", d), file=path)


def make_split(data: Dataset | Samples | np.ndarray, method: str = "vehicle", test: float = 0.2,
               val: float = 0.1, seed: int = 0) -> Split:
    """Split the vehicles of ``data`` by vehicle or by whole recording, seeded."""
    keys = vehicle_keys(data)
    if keys.size == 0:
        raise DataFormatError("no vehicles to split")
    if method == "vehicle":
        perm = _permutation(keys, seed)
        n_test, n_val = _counts(perm.size, test, val, "vehicle")
        parts = {"test": perm[:n_test], "val": perm[n_test:n_test + n_val],
                 "train": perm[n_test + n_val:]}
        recs: dict[str, list[str]] = {}
    elif method == "recording":
        rec_of = np.array([k.rsplit("/", 1)[0] for k in keys])
        perm = _permutation(rec_of, seed)
        n_test, n_val = _counts(perm.size, test, val, "recording")
        recs = {"test": sorted(perm[:n_test].tolist()),
                "val": sorted(perm[n_test:n_test + n_val].tolist()),
                "train": sorted(perm[n_test + n_val:].tolist())}
        parts = {s: keys[np.isin(rec_of, recs[s])] for s in SPLITS}
    else:
        raise ConfigError(f"unknown split method {method!r} (choose from {', '.join(METHODS)})")
    return Split(method=method, seed=seed, test_share=test, val_share=val,
                 recordings=recs, **{s: sorted(parts[s].tolist()) for s in SPLITS})


def select_fraction(keys: Sequence[str] | np.ndarray, fraction: float, seed: int) -> list[str]:
    """A seeded sample of ``fraction`` of the vehicles ``keys`` (at least one), sorted.

    Nested: for one seed, a smaller fraction's vehicles are a subset of a larger one's.
    """
    if not (isinstance(fraction, int | float) and 0.0 < fraction <= 1.0):
        raise ConfigError(f"data fraction must lie in (0, 1], got {fraction}")
    perm = _permutation(keys, seed)
    if perm.size == 0:
        raise ConfigError("no vehicles to draw a fraction from")
    n = min(perm.size, max(1, round(fraction * perm.size)))
    return sorted(perm[:n].tolist())


def select_vehicles(keys: Sequence[str] | np.ndarray, n: int, seed: int) -> list[str]:
    """``n`` seeded vehicles of ``keys``, sorted; the same draw as ``select_fraction``."""
    perm = _permutation(keys, seed)
    if not (isinstance(n, int | np.integer) and 1 <= n <= perm.size):
        raise ConfigError(f"vehicle count must lie in [1, {perm.size}], got {n}")
    return sorted(perm[:n].tolist())
