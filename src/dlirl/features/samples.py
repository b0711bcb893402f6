"""Samples (s, a, s', a') at the decision rate, the unit of training data.

``states[i]`` is the window (i_{t-3} .. i_t) of the schema's state values, ``actions[i]`` is
a_t = (v_{t+1} - v_t) / dt (ax, ay): never inside ``states[i]``. ``next_states``/``next_actions``
are the same vehicle one decision step later (for inverse TD); ``has_next`` is False at the end
of a track, where the next entries are copies and must be masked. ``gaps``/``closing_speeds``
hold, per direction of DIRECTIONS, the bumper-to-bumper gap (m) and closing speed (m/s,
positive = approaching) behind each TTC at frame t; NaN where there is no neighbour.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from dlirl.errors import DataFormatError
from dlirl.features.schema import FeatureSchema
from dlirl.io import atomic_file


@dataclass
class Samples:
    schema: FeatureSchema
    states: np.ndarray  # float32 [N, W, F]
    actions: np.ndarray  # float32 [N, 2]
    next_states: np.ndarray  # float32 [N, W, F]
    next_actions: np.ndarray  # float32 [N, 2]
    has_next: np.ndarray  # bool [N]
    gaps: np.ndarray  # float32 [N, 8], m
    closing_speeds: np.ndarray  # float32 [N, 8], m/s
    recording_id: np.ndarray  # str [N]
    track_id: np.ndarray  # int64 [N]
    frame: np.ndarray  # int64 [N], native frame of decision step t
    t: np.ndarray  # float64 [N], s

    _ARRAYS = ("states", "actions", "next_states", "next_actions", "has_next", "gaps",
               "closing_speeds", "recording_id", "track_id", "frame", "t")

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def select(self, index: np.ndarray) -> Samples:
        """Rows by boolean mask or integer index."""
        return Samples(schema=self.schema, **{k: getattr(self, k)[index] for k in self._ARRAYS})

    def vehicle_keys(self) -> np.ndarray:
        """'recording/track' string per sample, for splits and fractions by vehicle."""
        return np.char.add(np.char.add(self.recording_id.astype(str), "/"), self.track_id.astype(str))

    @classmethod
    def concat(cls, parts: Sequence[Samples]) -> Samples:
        if not parts:
            raise ValueError("no samples to concatenate")
        schema = parts[0].schema
        for p in parts[1:]:
            schema.check_compatible(p.schema, what="other shard")
        return cls(schema=schema,
                   **{k: np.concatenate([getattr(p, k) for p in parts]) for k in cls._ARRAYS})

    def save(self, path: str | Path) -> None:
        """One .npz shard (no pickle), written atomically; checked first (``check``), so no
        shard with non-finite or mis-shaped arrays is ever written."""
        self.check(file=path)
        arrays = {k: getattr(self, k) for k in self._ARRAYS}
        arrays["recording_id"] = arrays["recording_id"].astype("U")
        arrays["schema_json"] = np.array(json.dumps(self.schema.to_json()))
        with atomic_file(path, "wb") as fh:
            np.savez(fh, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> Samples:
        """Read a shard written by ``save``; DataFormatError naming the file (and the array) for
        an unreadable or truncated file, a missing array or one that fails ``check``."""
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in ("schema_json", *cls._ARRAYS) if k not in z.files]
                if missing:
                    raise DataFormatError(f"not a dlirl samples shard (no array {missing[0]!r})",
                                          file=path)
                schema = FeatureSchema.from_json(json.loads(str(z["schema_json"][()])))
                arrays = {k: z[k] for k in cls._ARRAYS}
        except DataFormatError:
            raise
        except (OSError, EOFError, KeyError, TypeError, ValueError, zipfile.BadZipFile,
                zlib.error) as exc:
            raise DataFormatError(f"not a dlirl samples shard ({type(exc).__name__}: "
                                  f"{str(exc)[:120]})", file=path) from None
        out = cls(schema=schema, **arrays)
        out.check(file=path)
        return out

    def check(self, *, file: object = None) -> None:
        """The one validation point of samples: every array has N rows, its dtype kind and shape
        ([N, W, F] states of the schema, [N, 2] actions, [N, 8] gaps), and finite values (gaps
        and closing speeds may be NaN = no neighbour, never infinite). DataFormatError naming
        ``file`` and the array."""
        rows = {k: getattr(self, k).shape[0] if np.ndim(getattr(self, k)) else -1
                for k in self._ARRAYS}
        n = Counter(rows.values()).most_common(1)[0][0]  # the length most arrays agree on
        odd = next((k for k, r in rows.items() if r != n), None)
        if odd is not None:
            raise DataFormatError(f"array {odd!r} has {rows[odd]} rows, the others {n}", file=file)
        w, f = self.schema.window, self.schema.n_features
        shapes = {"states": (n, w, f), "next_states": (n, w, f), "actions": (n, 2),
                  "next_actions": (n, 2), "gaps": (n, 8), "closing_speeds": (n, 8),
                  "has_next": (n,), "recording_id": (n,), "track_id": (n,), "frame": (n,),
                  "t": (n,)}
        kinds = {"has_next": "b", "recording_id": "U", "track_id": "iu", "frame": "iu"}
        for name in self._ARRAYS:
            a = getattr(self, name)
            if not isinstance(a, np.ndarray):
                raise DataFormatError(f"array {name!r} is not an array", file=file)
            kind = kinds.get(name, "f")
            if a.dtype.kind not in kind and not (name == "recording_id" and a.dtype.kind in "OS"):
                raise DataFormatError(f"array {name!r} has dtype {a.dtype}, expected "
                                      f"{_KIND_NAMES[kind]}", file=file)
            if a.shape != shapes[name]:
                raise DataFormatError(f"array {name!r} has shape {a.shape}, expected "
                                      f"{shapes[name]} (N = {n} samples, schema window {w}, "
                                      f"{f} features)", file=file)
            if kind == "f":
                bad = np.isinf(a) if name in ("gaps", "closing_speeds") else ~np.isfinite(a)
                if bad.any():
                    row = int(np.flatnonzero(bad.reshape(n, -1).any(axis=1))[0])
                    raise DataFormatError(f"array {name!r}: non-finite value in sample {row}",
                                          file=file)


_KIND_NAMES = {"f": "a float array", "b": "bool", "U": "strings", "iu": "integers"}


assert {f.name for f in fields(Samples)} == {"schema", *Samples._ARRAYS}
