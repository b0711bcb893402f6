"""Samples (s, a, s', a') at the decision rate, the unit of training data.

``states[i]`` is the window (i_{t-3} .. i_t) of the schema's state values, ``actions[i]`` is
a_t = (v_{t+1} - v_t) / dt (ax, ay): never inside ``states[i]``. ``next_states``/``next_actions``
are the same vehicle one decision step later (for inverse TD); ``has_next`` is False at the end
of a track, where the next entries are copies and must be masked. ``gaps``/``closing_speeds``
hold, per direction of DIRECTIONS, the bumper-to-bumper gap (m) and closing speed (m/s,
positive = approaching) behind each TTC at frame t; NaN where there is no neighbour.

On disk (docs/features.md): a shard folder of one ``.npy`` per array and ``samples.json``
(length, dtypes, shapes, schema, content hash), opened memory-mapped so that data larger than
memory streams; ``write_shard`` fills one from parts in turn. The older single ``.npz`` file
is still read and written where the path ends in ``.npz``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import zipfile
import zlib
from collections import Counter, deque
from collections.abc import Iterable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from dlirl.errors import DataFormatError
from dlirl.features.schema import FeatureSchema
from dlirl.io import atomic_dir, atomic_file, read_json, write_json

#: The manifest of a shard folder, and its format tag.
SHARD_MANIFEST = "samples.json"
SHARD_FORMAT = "dlirl-samples"
#: Rows per pass of the checks and copies of a shard (bounded memory whatever its length).
CHUNK_ROWS = 262_144
#: Arrays of a shard handed to its writing thread and not yet written and hashed, at most.
WRITES_AHEAD = 2 * 11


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
        return _keys(self.recording_id, self.track_id)

    def vehicle_runs(self) -> tuple[np.ndarray, np.ndarray]:
        """The 'recording/track' key of each run of consecutive samples of one vehicle, and
        the run of each sample: ``keys[run]`` equals ``vehicle_keys()``, without a string per
        sample (samples come in runs of thousands, one per track)."""
        rec, tid = self.recording_id, self.track_id
        new = np.ones(len(tid), dtype=bool)
        new[1:] = (rec[1:] != rec[:-1]) | (tid[1:] != tid[:-1])
        starts = np.flatnonzero(new)
        return _keys(rec[starts], tid[starts]), np.cumsum(new) - 1

    @classmethod
    def concat(cls, parts: Sequence[Samples]) -> Samples:
        if not parts:
            raise ValueError("no samples to concatenate")
        if len(parts) == 1:  # no copy (a memory-mapped shard stays on disk)
            return parts[0]
        schema = parts[0].schema
        for p in parts[1:]:
            schema.check_compatible(p.schema, what="other shard")
        return cls(schema=schema,
                   **{k: np.concatenate([getattr(p, k) for p in parts]) for k in cls._ARRAYS})

    def save(self, path: str | Path) -> None:
        """Write a shard folder (or, where ``path`` ends in ``.npz``, one .npz file, no pickle),
        atomically; checked first (``check``), so no shard with non-finite or mis-shaped arrays
        is ever written."""
        if Path(path).suffix != ".npz":
            write_shard(path, self.schema, len(self), [self])
            return
        self.check(file=path)
        arrays = {k: getattr(self, k) for k in self._ARRAYS}
        arrays["recording_id"] = arrays["recording_id"].astype("U")
        arrays["schema_json"] = np.array(json.dumps(self.schema.to_json()))
        with atomic_file(path, "wb") as fh:
            np.savez(fh, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> Samples:
        """Read a shard folder (memory-mapped: rows are read when indexed) or an .npz file
        written by ``save``; DataFormatError naming the file (and the array) for an unreadable
        or truncated file, a missing array, a content hash that does not match or one that
        fails ``check``. Checked here, once, in chunks of CHUNK_ROWS rows."""
        if Path(path).is_dir():
            return _open_shard(Path(path))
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
                _check_finite(name, a, file)


def _keys(recording_id: np.ndarray, track_id: np.ndarray) -> np.ndarray:
    return np.char.add(np.char.add(recording_id.astype(str), "/"), track_id.astype(str))


def _check_finite(name: str, a: np.ndarray, file: object, offset: int = 0) -> None:
    """Finite values in ``a`` (rows ``offset`` ..), CHUNK_ROWS rows at a time; gaps and closing
    speeds may be NaN (no neighbour), never infinite."""
    nan_ok = name in ("gaps", "closing_speeds")
    for lo in range(0, a.shape[0], CHUNK_ROWS):
        c = a[lo:lo + CHUNK_ROWS]
        bad = np.isinf(c) if nan_ok else ~np.isfinite(c)
        if bad.any():
            row = offset + lo + int(np.flatnonzero(bad.reshape(len(c), -1).any(axis=1))[0])
            raise DataFormatError(f"array {name!r}: non-finite value in sample {row}", file=file)


_KIND_NAMES = {"f": "a float array", "b": "bool", "U": "strings", "iu": "integers"}


def write_shard(path: str | Path, schema: FeatureSchema, n: int, parts: Iterable[Samples], *,
                id_width: int | None = None) -> None:
    """Write the shard folder ``path`` of ``n`` samples from ``parts`` in turn (their lengths
    add up to ``n``), atomically: each part is checked, copied into memory-mapped ``.npy``
    files and hashed, so that only one part is in memory at a time. ``samples.json`` records
    the length, dtypes, shapes, schema and a sha256 of the contents. ``id_width``: characters
    of the longest recording id of all parts (default: the first part's).

    The writes and hashes run on a second thread, in order (both release the GIL), while
    this one checks and copies the next part; at most WRITES_AHEAD arrays wait for it."""
    with atomic_dir(path) as tmp, contextlib.ExitStack() as stack, \
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="dlirl-shard") as pool:
        files: dict[str, Any] = {}  # array -> (open file, dtype)
        hashes: dict[str, Any] = {k: hashlib.sha256() for k in Samples._ARRAYS}
        pending: deque[Future[None]] = deque()
        at = 0
        try:
            for part in parts:
                part.check(file=path)
                m = len(part)
                if at + m > n:
                    raise ValueError(f"parts hold more than the {n} samples announced")
                for k in Samples._ARRAYS:
                    a = getattr(part, k)
                    if k not in files:  # dtypes from the first part
                        dtype = (np.dtype(f"U{max(id_width or a.astype('U').dtype.itemsize // 4, 1)}")
                                 if k == "recording_id" else a.dtype)
                        fh = stack.enter_context(open(tmp / f"{k}.npy", "wb"))
                        np.lib.format.write_array_header_1_0(fh, {
                            "descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                            "shape": (n, *a.shape[1:])})
                        files[k] = (fh, dtype)
                    fh, dtype = files[k]
                    if k == "recording_id" and a.astype("U").dtype.itemsize > dtype.itemsize:
                        raise ValueError("a recording id longer than id_width")
                    data = np.ascontiguousarray(a, dtype=dtype).data
                    # sequential writes (no page faults of a memory map), hashed in turn
                    pending.append(pool.submit(_write_and_hash, fh, hashes[k], data))
                    while len(pending) > WRITES_AHEAD:
                        pending.popleft().result()
                at += m
        finally:  # every write done (or failed) before the files close
            while pending:
                pending.popleft().result()
        if at != n:
            raise ValueError(f"parts hold {at} samples, not the {n} announced")
        if not files:
            raise ValueError("no samples to write")
        arrays = {k: {"dtype": d.str, "shape": [n, *getattr(part, k).shape[1:]]}
                  for k, (_, d) in files.items()}
        stack.close()
        write_json(tmp / SHARD_MANIFEST, {
            "format": SHARD_FORMAT, "version": 1, "samples": n, "schema": schema.to_json(),
            "arrays": arrays, "sha256": _digest(hashes)})


def _write_and_hash(fh: Any, hash_: Any, data: memoryview) -> None:
    fh.write(data)
    hash_.update(data)


def _digest(hashes: dict[str, Any]) -> str:
    """One sha256 over the per-array sha256s, in the order of Samples._ARRAYS."""
    h = hashlib.sha256()
    for k in Samples._ARRAYS:
        h.update(k.encode() + hashes[k].digest())
    return h.hexdigest()


def _open_shard(path: Path) -> Samples:
    mpath = path / SHARD_MANIFEST
    if not mpath.is_file():
        raise DataFormatError(f"not a dlirl samples shard (no {SHARD_MANIFEST})", file=path)
    man = read_json(mpath, what=SHARD_MANIFEST)
    try:
        if man.get("format") != SHARD_FORMAT or man.get("version") != 1:
            raise DataFormatError(f"not a dlirl samples shard (format {man.get('format')!r}, "
                                  f"version {man.get('version')!r})", file=mpath)
        schema = FeatureSchema.from_json(man["schema"])
        n, want, digest = int(man["samples"]), man["arrays"], str(man["sha256"])
    except (AttributeError, KeyError, TypeError, ValueError) as exc:
        raise DataFormatError(f"not a dlirl samples manifest ({type(exc).__name__}: {exc})",
                              file=mpath) from None
    arrays: dict[str, np.ndarray] = {}
    for k in Samples._ARRAYS:
        f = path / f"{k}.npy"
        try:
            # copy-on-write: torch may wrap the arrays writable; the file is never changed
            a = np.load(f, mmap_mode="c", allow_pickle=False)
        except FileNotFoundError:
            raise DataFormatError(f"missing array file of {k!r}", file=f) from None
        except (OSError, ValueError) as exc:
            raise DataFormatError(f"not a readable .npy array ({str(exc)[:120]})",
                                  file=f) from None
        spec = want.get(k) if isinstance(want, dict) else None
        if not isinstance(spec, dict) or spec.get("dtype") != a.dtype.str or \
                spec.get("shape") != list(a.shape):
            raise DataFormatError(f"array {k!r} has dtype {a.dtype.str} and shape "
                                  f"{list(a.shape)}, {SHARD_MANIFEST} says {spec}", file=f)
        arrays[k] = a.view(np.ndarray)  # backed by the file; no memmap subclass downstream
    out = Samples(schema=schema, **arrays)
    if len(out) != n:
        raise DataFormatError(f"{len(out)} samples, {SHARD_MANIFEST} says {n}", file=path)
    out.check(file=path)  # lengths, dtypes, shapes of the schema, finite values (in chunks)
    hashes = {k: hashlib.sha256() for k in Samples._ARRAYS}
    for k in Samples._ARRAYS:
        a = arrays[k]
        for lo in range(0, n, CHUNK_ROWS):
            hashes[k].update(np.ascontiguousarray(a[lo:lo + CHUNK_ROWS]).data)
    if _digest(hashes) != digest:
        raise DataFormatError(f"contents do not match the sha256 in {SHARD_MANIFEST} (a changed "
                              "or partly written array file)", file=path)
    return out


assert {f.name for f in fields(Samples)} == {"schema", *Samples._ARRAYS}
