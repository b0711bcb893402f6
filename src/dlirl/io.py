"""Safe outputs: what ``-o`` may replace (``check_output``) and atomic writes (nothing
half-written is ever left at the destination). The rules are in docs/safety.md."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from dlirl.errors import ConfigError, DataFormatError, DlirlError

# ------------------------------------------------------------------ what -o may replace


def _json_keys(path: Path) -> dict[str, Any]:
    """The top-level object of a JSON file, or {} if it is not one (a marker test, never raises)."""
    try:
        if path.stat().st_size > 50_000_000:
            return {}
        d = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) else {}


def _has(folder: Path, marker: str, test: Callable[[dict[str, Any]], bool]) -> bool:
    return folder.is_dir() and test(_json_keys(folder / marker))


def _is_dataset(p: Path) -> bool:  # Dataset.write: meta.json + tracks.parquet
    return _has(p, "meta.json", lambda d: "format_version" in d and "recordings" in d)


def _only(names: Iterable[str]) -> Callable[[Path], bool]:
    allowed = set(names)
    return lambda p: p.is_dir() and {q.name for q in p.iterdir()} <= allowed


_HIGHD_FILE = re.compile(r"\d+_(tracks|tracksMeta|recordingMeta)\.csv")

#: Marker that ``dlirl synth --format highd`` leaves beside the highD files (a raw highD
#: folder of the user's has none, so it is never taken for a synth output).
SYNTH_MARKER = "synth.json"

#: kind -> (a file rather than a folder, what it is in words, how an existing one is recognised)
OUTPUT_KINDS: dict[str, tuple[bool, str, Callable[[Path], bool]]] = {
    "dataset": (False, "canonical dataset folder", _is_dataset),
    "rollouts": (False, "rollouts folder",
                 lambda p: _is_dataset(p) and (p / "totals.json").is_file()),
    "highd": (False, "synthetic highD folder",
              lambda p: _has(p, SYNTH_MARKER, lambda d: d.get("format") == "dlirl-synth-highd")
              and all(q.name == SYNTH_MARKER or _HIGHD_FILE.fullmatch(q.name)
                      for q in p.iterdir())),
    "features": (False, "features folder",
                 lambda p: _has(p, "manifest.json", lambda d: "shards" in d and "split" in d)),
    "model": (False, "dlirl model folder",
              lambda p: _has(p, "model.json", lambda d: d.get("format") == "dlirl-model")),
    "checkpoint": (False, "training checkpoint folder",
                   lambda p: all(_has(q, "state.json",
                                      lambda d: d.get("format") == "dlirl-checkpoint")
                                 for q in p.iterdir())),
    "ensemble-partial": (False, "partial ensemble folder",
                         lambda p: _has(p, "partial.json",
                                        lambda d: d.get("format") == "dlirl-ensemble-partial")),
    "plots": (False, "plots folder", _only(("densities.png", "styles.png", "ttc.png"))),
    "experiment": (False, "dlirl experiment folder",
                   lambda p: _has(p, "config.json", lambda d: "source" in d and "targets" in d)),
    "profile": (True, "culture profile JSON", lambda p: "profile_version" in _json_keys(p)),
    "comparison": (True, "comparison JSON", lambda p: "comparison_version" in _json_keys(p)),
}


def _within(inner: Path, outer: Path) -> bool:
    return inner == outer or outer in inner.parents


def check_output(path: str | os.PathLike[str], kind: str, *,
                 inputs: Iterable[str | os.PathLike[str] | None] = (), force: bool = False,
                 flag: str = "-o") -> Path:
    """Refuse an output path that writing ``kind`` there would destroy something at.

    Allowed: a path that does not exist yet, an empty folder, or an existing dlirl output of
    the same ``kind`` (recognised by the marker its writer leaves); anything else only with
    ``force``. Never, even with ``force``: one of ``inputs``, a folder holding one or inside
    one, the current folder or a folder above it, a path under a file, a special file, and a
    folder where a file is to go. Raises ConfigError naming ``flag`` and the path; returns the
    path. Reads only, never writes.
    """
    is_file, what, recognise = OUTPUT_KINDS[kind]

    def refuse(why: str) -> ConfigError:
        return ConfigError(f"{flag} {path}: {why}")

    if str(path) == "":
        raise refuse("empty path")
    try:
        p = Path(os.path.abspath(path))  # as the atomic writes will see it ("a/.." is ".")
        real = p.resolve()
        cwd = Path.cwd().resolve()
        if _within(cwd, real):
            raise refuse("is the current folder" if real == cwd
                         else "holds the current folder; name a new folder")
        for inp in inputs:
            if inp is None or str(inp) == "":
                continue
            r = Path(inp).resolve()
            if real == r:
                raise refuse("is an input of this command")
            if _within(r, real):
                raise refuse(f"holds the input {inp}")
            if _within(real, r):
                raise refuse(f"lies inside the input {inp}")
        parent = p.parent
        while not parent.exists():
            parent = parent.parent
        if not parent.is_dir():
            raise refuse(f"{parent} is a file, not a folder")
        if not os.path.lexists(p):
            return Path(path)
        if p.is_dir():
            if is_file:
                raise refuse(f"is a folder; name the {what} to write")
            if force or not any(p.iterdir()) or recognise(p):
                return Path(path)
            raise refuse(f"a folder that is not a {what}; name a new folder, or add --force "
                         "to replace it")
        if not p.is_file():
            raise refuse("not a regular file or folder")
        if force or (is_file and recognise(p)):
            return Path(path)
        raise refuse(f"a file that is not a {what}; name another path, or add --force to "
                     "replace it")
    except DlirlError:
        raise
    except (OSError, ValueError, RuntimeError) as exc:  # unreadable, name too long, NUL byte
        raise refuse(f"cannot check it ({getattr(exc, 'strerror', None) or exc})") from None


# ------------------------------------------------------------------ atomic writes


def _umask() -> int:
    """The process umask, read without changing it where Linux allows."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _make_parents(folder: Path) -> list[Path]:
    """Create ``folder`` and its missing ancestors; return those created, deepest first."""
    missing = []
    p = folder
    while not os.path.lexists(p):
        missing.append(p)
        p = p.parent
    try:
        for m in reversed(missing):
            m.mkdir()
    except BaseException:
        _remove_empty(missing)
        raise
    return missing


def _remove_empty(folders: list[Path]) -> None:
    for f in folders:  # deepest first; stop at the first one that is not (or no longer) empty
        try:
            f.rmdir()
        except FileNotFoundError:
            continue
        except OSError:
            break


def _blame(exc: BaseException, tmp: Path | None, dest: Path) -> None:
    """Make an OSError name the output the user asked for, not its temporary stand-in."""
    if not isinstance(exc, OSError) or tmp is None:
        return
    for attr in ("filename", "filename2"):
        name = getattr(exc, attr)
        if isinstance(name, str) and (name == str(tmp) or name.startswith(f"{tmp}{os.sep}")):
            setattr(exc, attr, str(dest) + name[len(str(tmp)):])


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _swap_in(tmp: Path, dest: Path) -> None:
    """Rename ``tmp`` onto ``dest``, moving an existing ``dest`` aside first (a folder cannot
    be renamed onto a non-empty one); put it back if the rename fails."""
    old: Path | None = None
    if os.path.lexists(dest):
        n = 0
        aside = dest.parent / f".{dest.name}.old-{os.getpid()}-{n}"
        while os.path.lexists(aside):
            n += 1
            aside = dest.parent / f".{dest.name}.old-{os.getpid()}-{n}"
        os.replace(dest, aside)
        old = aside
    try:
        os.replace(tmp, dest)
    except BaseException:
        if old is not None:
            os.replace(old, dest)
        raise
    if old is not None:
        _remove(old)


@contextlib.contextmanager
def atomic_dir(dest: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary folder beside ``dest``; on success it replaces ``dest`` in one rename.

    On any exception the temporary folder (and any parent folder made for it) is removed and
    ``dest`` is left as it was. The folder gets the mode the umask gives (not mkdtemp's 0700).
    Whether ``dest`` may be replaced at all is ``check_output``'s call.
    """
    dest = Path(os.path.abspath(dest))
    created = _make_parents(dest.parent)
    tmp = None
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
        os.chmod(tmp, 0o777 & ~_umask())
        yield tmp
        _swap_in(tmp, dest)
    except BaseException as exc:
        _blame(exc, tmp, dest)
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        _remove_empty(created)
        raise


@contextlib.contextmanager
def atomic_file(dest: str | os.PathLike[str], mode: str = "w") -> Iterator[Any]:
    """Open a temporary file beside ``dest`` for writing; rename it onto ``dest`` on success.

    The file gets the mode the umask gives (not mkstemp's 0600)."""
    dest = Path(os.path.abspath(dest))
    created = _make_parents(dest.parent)
    tmp = None
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{dest.name}.tmp-", dir=dest.parent)
        os.close(fd)
        tmp = Path(tmp_name)
        os.chmod(tmp, 0o666 & ~_umask())
        with open(tmp, mode) as fh:
            yield fh
        os.replace(tmp, dest)
    except BaseException as exc:
        _blame(exc, tmp, dest)
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        _remove_empty(created)
        raise


def write_json(dest: str | os.PathLike[str], obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically."""
    with atomic_file(dest) as fh:
        json.dump(obj, fh, indent=2, sort_keys=False, allow_nan=False)
        fh.write("\n")


def read_json(path: str | os.PathLike[str], *, what: str = "file") -> Any:
    """Parse a JSON file; DataFormatError naming the file (and line) if it cannot be read."""
    try:
        return json.loads(Path(path).read_text())
    except OSError as exc:
        raise DataFormatError(f"cannot read {what} ({exc.strerror})", file=path) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        where = f"{exc.msg}, line {exc.lineno}" if isinstance(exc, json.JSONDecodeError) else exc
        raise DataFormatError(f"not valid JSON ({where})", file=path) from None
