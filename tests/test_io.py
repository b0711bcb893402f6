"""``dlirl.io``: what ``-o`` may replace (``check_output``) and atomic writes (docs/safety.md)."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import stat
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from dlirl.errors import ConfigError, DlirlError
from dlirl.io import OUTPUT_KINDS, atomic_dir, atomic_file, check_output, write_json


def _json(path: Path, obj: object) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))
    return path


#: kind -> writes a minimal output of that kind at the path, as its writer would leave it
OWN: dict[str, Callable[[Path], object]] = {
    "dataset": lambda p: _json(p / "meta.json", {"format_version": 1, "recordings": {}}),
    "rollouts": lambda p: (_json(p / "meta.json", {"format_version": 1, "recordings": {}}),
                           _json(p / "totals.json", {})),
    "highd": lambda p: (_json(p / "synth.json", {"format": "dlirl-synth-highd"}),
                        (p / "01_tracks.csv").write_text("id\n")),
    "features": lambda p: _json(p / "manifest.json", {"shards": {}, "split": {}}),
    "model": lambda p: _json(p / "model.json", {"format": "dlirl-model", "kind": "dlirl"}),
    "checkpoint": lambda p: _json(p / "last" / "state.json", {"format": "dlirl-checkpoint"}),
    "ensemble-partial": lambda p: _json(p / "partial.json",
                                        {"format": "dlirl-ensemble-partial", "identity": {}}),
    "plots": lambda p: (p.mkdir(parents=True), (p / "ttc.png").write_bytes(b"png")),
    "experiment": lambda p: _json(p / "config.json", {"source": {}, "targets": []}),
    "profile": lambda p: _json(p, {"profile_version": 1}),
    "comparison": lambda p: _json(p, {"comparison_version": 1}),
}


def test_every_kind_has_a_maker_here() -> None:
    assert set(OWN) == set(OUTPUT_KINDS)


@pytest.mark.parametrize("kind", sorted(OUTPUT_KINDS))
def test_new_and_own_outputs_are_allowed_foreign_ones_only_with_force(kind: str,
                                                                     tmp_path: Path) -> None:
    is_file = OUTPUT_KINDS[kind][0]
    assert check_output(tmp_path / "new" / "deeper", kind) == tmp_path / "new" / "deeper"
    OWN[kind](tmp_path / "own")
    assert check_output(tmp_path / "own", kind) == tmp_path / "own"
    if not is_file:
        (tmp_path / "empty").mkdir()
        assert check_output(tmp_path / "empty", kind) == tmp_path / "empty"
    foreign = tmp_path / ("notes.json" if is_file else "thesis")
    if is_file:
        foreign.write_text('{"mine": 1}')
    else:
        foreign.mkdir()
        (foreign / "thesis.txt").write_text("three years")
    with pytest.raises(ConfigError, match=r"^-o .*(notes\.json|thesis): .*--force"):
        check_output(foreign, kind)
    assert check_output(foreign, kind, force=True) == foreign


def test_an_output_of_another_kind_is_foreign(tmp_path: Path) -> None:
    OWN["dataset"](tmp_path / "ds")  # an ingested dataset is not a rollouts folder
    with pytest.raises(ConfigError, match="not a rollouts folder"):
        check_output(tmp_path / "ds", "rollouts")
    OWN["features"](tmp_path / "f")
    with pytest.raises(ConfigError, match="not a dlirl model folder"):
        check_output(tmp_path / "f", "model", flag="--out")
    OWN["profile"](tmp_path / "p.json")
    with pytest.raises(ConfigError, match="not a comparison JSON"):
        check_output(tmp_path / "p.json", "comparison")
    # a raw highD folder (no synth.json) is the user's data, not a synth output
    (tmp_path / "raw").mkdir()
    (tmp_path / "raw" / "01_tracks.csv").write_text("id\n")
    with pytest.raises(ConfigError, match="not a synthetic highD folder"):
        check_output(tmp_path / "raw", "highd")


def test_inputs_cwd_and_odd_paths_are_refused_even_with_force(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data = tmp_path / "data" / "ds"
    OWN["dataset"](data)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    (tmp_path / "afile").write_text("x")
    (tmp_path / "plots").mkdir()
    cases = [
        (data, "dataset", "is an input of this command"),
        (tmp_path / "data", "dataset", f"holds the input {data}"),
        (data / "feats", "features", f"lies inside the input {data}"),
        (Path("."), "features", "is the current folder"),
        (Path(".."), "dataset", "holds the current folder"),
        (Path("../work/../work"), "dataset", "is the current folder"),
        (Path("/"), "dataset", "holds the current folder"),
        (tmp_path / "afile" / "out", "features", "afile is a file, not a folder"),
        (Path("/dev/null"), "profile", "not a regular file or folder"),
        (tmp_path / "plots", "profile", "is a folder; name the culture profile JSON"),
        ("", "model", "empty path"),
        (Path("a\0b"), "model", "cannot check it"),
    ]
    for path, kind, why in cases:
        with pytest.raises(ConfigError) as exc:
            check_output(path, kind, inputs=[data], force=True)
        assert why in str(exc.value) and str(exc.value).startswith(f"-o {path}: ")
    assert (data / "meta.json").is_file()


@pytest.fixture
def umask() -> Iterator[Callable[[int], None]]:
    old = os.umask(0o022)
    yield os.umask
    os.umask(old)


@pytest.mark.parametrize(("mask", "dmode", "fmode"), [(0o022, 0o755, 0o644), (0o077, 0o700, 0o600),
                                                       (0o002, 0o775, 0o664)])
def test_outputs_get_the_modes_the_umask_gives(mask: int, dmode: int, fmode: int,
                                               umask: Callable[[int], None],
                                               tmp_path: Path) -> None:
    umask(mask)
    with atomic_dir(tmp_path / "out") as tmp:
        write_json(tmp / "a.json", {"x": 1})
        (tmp / "sub").mkdir()
    write_json(tmp_path / "b.json", [])
    with atomic_file(tmp_path / "c.bin", "wb") as fh:
        fh.write(b"1")

    def mode(p: Path) -> int:
        return stat.S_IMODE(p.stat().st_mode)

    assert mode(tmp_path / "out") == dmode and mode(tmp_path / "out" / "sub") == dmode
    assert mode(tmp_path / "out" / "a.json") == fmode
    assert mode(tmp_path / "b.json") == fmode and mode(tmp_path / "c.bin") == fmode


def test_a_failed_write_leaves_nothing_not_even_the_parent_folders(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError), atomic_dir(tmp_path / "m.ckpt" / "last") as tmp:
        (tmp / "state.json").write_text("{}")
        raise RuntimeError("disk full")
    with pytest.raises(RuntimeError), atomic_file(tmp_path / "new" / "p.json") as fh:
        fh.write("{")
        raise RuntimeError("disk full")
    assert list(tmp_path.iterdir()) == []


def test_a_failed_rename_puts_the_old_output_back(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "out"
    with atomic_dir(out) as tmp:
        (tmp / "v").write_text("1")
    real_replace = os.replace

    def replace(src: object, dst: object) -> None:
        if ".tmp-" in str(src):  # the new folder onto OUT: the disk is full
            raise OSError(errno.ENOSPC, "No space left on device", str(dst))
        real_replace(src, dst)  # type: ignore[arg-type]

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OSError, match="No space left"), atomic_dir(out) as tmp:
        (tmp / "v").write_text("2")
    assert (out / "v").read_text() == "1"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_symlinked_output_is_replaced_by_a_folder_its_target_kept(tmp_path: Path) -> None:
    (tmp_path / "target").mkdir()
    (tmp_path / "target" / "keep").write_text("k")
    (tmp_path / "link").symlink_to(tmp_path / "target")
    with atomic_dir(tmp_path / "link") as tmp:
        (tmp / "new").write_text("n")
    assert not (tmp_path / "link").is_symlink() and (tmp_path / "link" / "new").is_file()
    assert (tmp_path / "target" / "keep").read_text() == "k"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link", "target"]


# ------------------------------------------------------------------ property: never destroys

NAMES = [".", "..", "input", "sub", "own", "foreign", "afile", "work", "deep", "empty", "new",
         "meta.json", "x", "link"]


def _tree(root: Path, kind: str) -> Path:
    """A small world: the command's input (and a link to it), an own output, a foreign folder,
    a file, the cwd."""
    _json(root / "input" / "meta.json", {"format_version": 1, "recordings": {}})
    (root / "input" / "sub").mkdir()
    (root / "input" / "sub" / "x").write_text("input")
    OWN[kind](root / "own")
    (root / "foreign").mkdir()
    (root / "foreign" / "thesis.txt").write_text("mine")
    (root / "afile").write_text("a file")
    (root / "empty").mkdir()
    (root / "work" / "deep").mkdir(parents=True)
    (root / "work" / "deep" / "notes").write_text("notes")
    (root / "link").symlink_to(root / "input")  # the input under another name
    return root / "work" / "deep"


def _snapshot(root: Path) -> dict[str, str]:
    out = {}
    for dirpath, dirs, files in os.walk(root):
        for d in dirs:
            out[os.path.relpath(os.path.join(dirpath, d), root)] = "dir"
        for f in files:
            p = os.path.join(dirpath, f)
            out[os.path.relpath(p, root)] = hashlib.sha256(Path(p).read_bytes()).hexdigest()
    return out


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(parts=st.lists(st.sampled_from(NAMES), min_size=1, max_size=4),
       absolute=st.booleans(), kind=st.sampled_from(sorted(OUTPUT_KINDS)),
       force=st.booleans())
def test_check_then_write_never_touches_anything_but_the_output(parts: list[str], absolute: bool,
                                                                kind: str, force: bool) -> None:
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp).resolve()
        work = _tree(root, kind)
        os.chdir(work)
        try:
            path = Path(root if absolute else ".", *parts)
            target = Path(os.path.abspath(path))
            if root not in target.parents:
                event("above the sandbox")
                return  # above the sandbox: the cwd's ancestors, refused by another test
            before = _snapshot(root)
            try:
                check_output(path, kind, inputs=[root / "input"], force=force)
            except DlirlError:
                event("refused")
                assert _snapshot(root) == before  # a refusal changes nothing
                return
            event("written" + (" with --force" if force else ""))
            out = target.resolve()
            if OUTPUT_KINDS[kind][0]:
                write_json(path, {"written": True})
            else:
                with atomic_dir(path) as t:
                    write_json(t / "written.json", {"written": True})
            after = _snapshot(root)
            rel = os.path.relpath(out, root)
            made = {os.path.relpath(p, root) for p in out.parents if root in p.parents}

            def outside(snap: dict[str, str]) -> dict[str, str]:
                return {k: v for k, v in snap.items()
                        if k != rel and not k.startswith(rel + os.sep) and k not in made}

            assert outside(after) == outside(before)
            assert {k for k in after if k in made} >= {k for k in before if k in made}
            assert before["input/sub/x"] == after["input/sub/x"]
            assert "work/deep/notes" in after
            if not force:
                assert "foreign/thesis.txt" in after and "afile" in after
        finally:
            os.chdir(cwd)
