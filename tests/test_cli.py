"""The command line never destroys and never crashes: ``-o`` checks, one-line errors for
failed writes and bad numbers, a quiet exit on a closed pipe (docs/safety.md)."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from dlirl.cli import BROKEN_PIPE, build_parser, main

NGSIM_ROWS = Path(__file__).parent / "fixtures" / "ngsim-peachtree-rows" / "peachtree_21col_5000rows.csv"


@pytest.fixture(scope="module")
def ds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A canonical dataset: the 5,000 verbatim NGSIM Peachtree rows, ingested."""
    out = tmp_path_factory.mktemp("cli") / "ds"
    assert main(["ingest", "--format", "ngsim", str(NGSIM_ROWS), "-o", str(out)]) == 0
    return out


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("dlirl: error: "), err
    return err.strip()


def _no_temporaries(folder: Path) -> None:
    assert not [p.name for p in folder.iterdir() if ".tmp-" in p.name or ".old-" in p.name]


# ------------------------------------------------------------------ -o never destroys


def test_features_keeps_an_unrelated_folder_and_replaces_its_own(
        ds: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    thesis = tmp_path / "out" / "p" / "thesis.txt"
    thesis.parent.mkdir(parents=True)
    thesis.write_text("three years of work")
    err = _fails(["features", str(ds), "-o", str(thesis.parent)], capsys)
    assert f"-o {thesis.parent}: a folder that is not a features folder" in err and "--force" in err
    assert thesis.read_text() == "three years of work"
    _no_temporaries(thesis.parent.parent)

    feats = tmp_path / "feats"
    assert main(["features", str(ds), "-o", str(feats), "--seed", "1", "--json"]) == 0
    assert main(["features", str(ds), "-o", str(feats), "--seed", "2", "--json"]) == 0  # its own
    assert json.loads((feats / "manifest.json").read_text())["split"]["seed"] == 2
    assert main(["features", str(ds), "-o", str(thesis.parent), "--force", "--json"]) == 0
    assert (thesis.parent / "manifest.json").is_file() and not thesis.exists()


def test_the_input_its_folders_a_file_and_the_cwd_are_refused(
        ds: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    before = _snapshot(ds)
    assert "is an input of this command" in _fails(["features", str(ds), "-o", str(ds)], capsys)
    assert "holds the input" in _fails(["features", str(ds), "-o", str(ds.parent), "--force"],
                                       capsys)
    assert "lies inside the input" in _fails(["features", str(ds), "-o", str(ds / "f")], capsys)
    assert _snapshot(ds) == before
    note = tmp_path / "note.txt"
    note.write_text("keep")
    err = _fails(["features", str(ds), "-o", str(note)], capsys)
    assert "a file that is not a features folder" in err and note.read_text() == "keep"
    err = _fails(["features", str(ds), "-o", str(note / "out")], capsys)
    assert f"-o {note / 'out'}: {note} is a file, not a folder" in err
    monkeypatch.chdir(tmp_path)
    for cwd in (".", "..", str(tmp_path)):
        assert "current folder" in _fails(["features", str(ds), "-o", cwd, "--force"], capsys)
    _no_temporaries(tmp_path)
    _no_temporaries(tmp_path.parent)


def _thesis(folder: Path) -> Path:
    folder.mkdir()
    (folder / "thesis.txt").write_text("mine")
    return folder


@pytest.mark.parametrize("argv", [
    ["ingest", "--format", "ngsim", str(NGSIM_ROWS), "-o", "{out}"],
    ["synth", "--culture", "germany", "--minutes", "0.1", "-o", "{out}"],
    ["synth", "--culture", "germany", "--format", "highd", "-o", "{out}"],
    ["features", "{ds}", "-o", "{out}"],
    ["profile", "{ds}", "-o", "{out}"],
    ["profile", "{ds}", "-o", "{new}", "--plots", "{out}"],
    ["compare", "{ds}", "{ds}", "-o", "{out}"],
    ["train", "archetype", "{ds}", "-o", "{out}"],
    ["train", "archetype", "{ds}", "-o", "{new}", "--checkpoint-dir", "{out}"],
    ["train", "recalibrate", "{new}", "{ds}", "--fraction", "0.5", "-o", "{out}"],
    ["train", "localized", "{ds}", "--fraction", "0.5", "-o", "{out}"],
    ["simulate", "replay", "{ds}", "-o", "{out}"],
    ["experiment", "{new}.toml", "-o", "{out}"],
    ["demo", "-o", "{out}"],
], ids=lambda a: " ".join(a[:2]) + (" --plots" if "--plots" in a else "")
         + (" --checkpoint-dir" if "--checkpoint-dir" in a else ""))
def test_every_writing_command_refuses_a_foreign_folder_before_any_work(
        argv: list[str], ds: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = _thesis(tmp_path / "mine")
    fill = {"ds": str(ds), "out": str(out), "new": str(tmp_path / "new")}
    argv = [a.format(**fill) for a in argv]
    flag = argv[argv.index(str(out)) - 1]
    err = _fails(argv, capsys)
    assert f"error: {flag} {out}: " in err and ("not a" in err or "is a folder" in err)
    assert _snapshot(out) == {"thesis.txt": b"mine"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]


def test_the_checkpoint_folder_lies_outside_the_model(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    m = tmp_path / "m"
    for ckpt in (m, m / "ckpt"):
        err = _fails(["train", "archetype", str(tmp_path / "ds"), "-o", str(m),
                      "--checkpoint-dir", str(ckpt)], capsys)
        assert f"--checkpoint-dir {ckpt}: must lie outside -o {m}" in err
    assert list(tmp_path.iterdir()) == []


def test_each_kind_replaces_only_its_own(ds: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["profile", str(ds), "-o", str(tmp_path / "p.json")]) == 0
    assert main(["profile", str(ds), "-o", str(tmp_path / "p.json"), "--label", "x"]) == 0
    assert json.loads((tmp_path / "p.json").read_text())["label"] == "x"
    err = _fails(["compare", str(ds), str(tmp_path / "p.json"), "-o", str(tmp_path / "p.json")],
                 capsys)
    assert "is an input of this command" in err
    (tmp_path / "other.json").write_text('{"mine": true}')
    err = _fails(["profile", str(ds), "-o", str(tmp_path / "other.json")], capsys)
    assert "a file that is not a culture profile JSON" in err
    assert (tmp_path / "other.json").read_text() == '{"mine": true}'
    # an ingested dataset is not a rollouts folder: simulate must not replace it
    copy = tmp_path / "copy"
    assert main(["ingest", "--format", "ngsim", str(NGSIM_ROWS), "-o", str(copy)]) == 0
    assert "not a rollouts folder" in _fails(["simulate", "replay", str(ds), "-o", str(copy)],
                                             capsys)
    assert (copy / "tracks.parquet").is_file() and not (copy / "totals.json").exists()


def test_synth_replaces_its_own_highd_folder_not_a_raw_one(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "hd"
    argv = ["synth", "--culture", "germany", "--minutes", "0.1", "--format", "highd",
            "--no-progress", "-o", str(out)]
    assert main([*argv, "--seed", "1"]) == 0
    assert json.loads((out / "synth.json").read_text())["seed"] == 1
    assert main([*argv, "--seed", "2"]) == 0  # its own marker: replaced
    assert json.loads((out / "synth.json").read_text())["seed"] == 2
    (out / "synth.json").unlink()  # now it looks like raw highD data of the user's
    assert "not a synthetic highD folder" in _fails([*argv, "--seed", "3"], capsys)
    assert (out / "01_tracks.csv").is_file()


def test_experiment_resumes_its_own_folder_and_refuses_a_foreign_one(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "bad.toml"  # invalid: stops the command right after the -o check
    cfg.write_text('seeds = []\n[source]\npreset = "germany"\n[[targets]]\npreset = "china"\n')
    own = tmp_path / "exp"
    (own / "cache").mkdir(parents=True)
    (own / "config.json").write_text(json.dumps({"name": "x", "source": {}, "targets": []}))
    assert "seeds" in _fails(["experiment", str(cfg), "-o", str(own)], capsys)
    foreign = _thesis(tmp_path / "mine")
    err = _fails(["experiment", str(cfg), "-o", str(foreign)], capsys)
    assert "a folder that is not a dlirl experiment folder" in err
    assert "seeds" in _fails(["experiment", str(cfg), "-o", str(foreign), "--force"], capsys)
    assert "holds the input" in _fails(["experiment", str(cfg), "-o", str(tmp_path)], capsys)


# ------------------------------------------------------------------ failed writes: one line


def test_a_full_disk_is_one_line_and_leaves_nothing(
        ds: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    real_replace = os.replace

    def full(src: object, dst: object) -> None:
        if ".tmp-" in str(src):
            raise OSError(errno.ENOSPC, "No space left on device", str(src))
        real_replace(src, dst)  # type: ignore[arg-type]

    monkeypatch.setattr(os, "replace", full)
    out = tmp_path / "new" / "deep" / "feats"
    err = _fails(["features", str(ds), "-o", str(out), "--json"], capsys)
    assert err.startswith(f"dlirl: error: {out}") and err.endswith(": No space left on device")
    assert ".tmp-" not in err  # the output's name, not its temporary folder's
    assert list(tmp_path.iterdir()) == []  # no temporary folder, not even new/deep
    err = _fails(["profile", str(ds), "-o", str(tmp_path / "p.json")], capsys)
    assert err == f"dlirl: error: {tmp_path / 'p.json'}: No space left on device"
    assert list(tmp_path.iterdir()) == []


def test_a_safetensors_write_error_is_one_line_naming_the_output(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    from safetensors import SafetensorError

    import dlirl.features.commands as fc

    def fail(*_: object, **__: object) -> None:
        raise SafetensorError("Error while serializing: IoError(Os { code: 28, kind: "
                              "StorageFull,\n message: \"No space left on device\" })")

    monkeypatch.setattr(fc, "write_features", fail)
    err = _fails(["features", str(tmp_path / "ds"), "-o", str(tmp_path / "m")], capsys)
    assert err.startswith(f"dlirl: error: {tmp_path / 'm'}: cannot write (") and "StorageFull" in err


def test_a_closed_stdout_pipe_exits_quietly(ds: Path) -> None:
    read, write = os.pipe()
    os.close(read)  # the reader (``| head``) is gone before dlirl writes
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    try:
        proc = subprocess.run([sys.executable, "-m", "dlirl.cli", "data", "info", str(ds)],
                              stdout=write, stderr=subprocess.PIPE, env=env, timeout=120)
    finally:
        os.close(write)
    assert proc.stderr.decode() == "" and proc.returncode == BROKEN_PIPE


TERM_CHILD = """
import sys, time
from dlirl.cli import main
from dlirl.features import commands

def write_shard(*args, **kwargs):
    print("writing", flush=True)
    time.sleep(60)

commands.write_shard = write_shard
sys.exit(main(["features", sys.argv[1], "-o", sys.argv[2], "--json"]))
"""


def test_sigterm_mid_write_leaves_no_temporary_folder(ds: Path, tmp_path: Path) -> None:
    (tmp_path / "child.py").write_text(TERM_CHILD)
    out = tmp_path / "runs" / "feats"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    child = subprocess.Popen([sys.executable, str(tmp_path / "child.py"), str(ds), str(out)],
                             stdout=subprocess.PIPE, text=True, env=env)
    assert child.stdout is not None and child.stdout.readline() == "writing\n"
    assert [p.name[:8] for p in (tmp_path / "runs").iterdir()] == [".feats.t"]  # mid-write
    child.send_signal(signal.SIGTERM)
    assert child.wait(30) == 128 + signal.SIGTERM
    assert sorted(p.name for p in tmp_path.iterdir()) == ["child.py"]


# ------------------------------------------------------------------ numbers and messages


@pytest.mark.parametrize(("argv", "flag"), [
    (["train", "localized", "{ds}", "--fraction", "0.5", "--lr", "-1"], "--lr"),
    (["train", "localized", "{ds}", "--fraction", "0.5", "--lr", "nan"], "--lr"),
    (["train", "localized", "{ds}", "--fraction", "0.5", "--batch-size", "0"], "--batch-size"),
    (["train", "archetype", "{ds}", "--epochs", "0"], "--epochs"),
    (["train", "archetype", "{ds}", "--patience", "0"], "--patience"),
    (["train", "archetype", "{ds}", "--seed", "-1"], "--seed"),
    (["train", "recalibrate", "{ds}", "{ds}", "--fraction", "0.5", "--split-seed", "1.5"],
     "--split-seed"),
    (["features", "{ds}", "--rate", "0"], "--rate"),
    (["features", "{ds}", "--test", "1"], "--test"),
    (["features", "{ds}", "--min-steps", "0"], "--min-steps"),
    (["profile", "{ds}", "--rate", "-5"], "--rate"),
    (["compare", "{ds}", "{ds}", "--rate", "inf"], "--rate"),
    (["simulate", "replay", "{ds}", "--rollouts", "0"], "--rollouts"),
    (["simulate", "replay", "{ds}", "--world-range", "nan"], "--world-range"),
    (["simulate", "replay", "{ds}", "--seed", "4294967296"], "--seed"),
    (["synth", "--culture", "germany", "--seed", "-3"], "--seed"),
    (["experiment", "x.toml", "--workers", "0"], "--workers"),
])
def test_bad_numbers_are_one_line_naming_the_flag(argv: list[str], flag: str, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    err = _fails([a.format(ds=tmp_path) for a in argv] + ["-o", str(out)], capsys)
    assert f"argument {flag}: expected " in err and repr(argv[-1]) in err
    assert not out.exists()


def test_simulate_with_a_negative_road_length_refuses_before_writing(
        ds: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    neg = tmp_path / "neg"
    shutil.copytree(ds, neg)
    meta = json.loads((neg / "meta.json").read_text())
    for rec in meta["recordings"].values():
        rec["road_length"] = -5.0
    (neg / "meta.json").write_text(json.dumps(meta))
    err = _fails(["simulate", "replay", str(neg), "-o", str(tmp_path / "r"), "--no-progress"],
                 capsys)
    # refused at load, before the simulator starts (docs/data.md, validation at load)
    assert "road_length must be in [0, 1e+06] m, got -5.0" in err
    assert not (tmp_path / "r").exists()
    _no_temporaries(tmp_path)


def test_messages_do_not_leak_python(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lines = NGSIM_ROWS.read_text().splitlines()
    lines[1] = "1.5" + lines[1][lines[1].index(","):]  # Vehicle_ID 1.5
    (tmp_path / "raw.csv").write_text("\n".join(lines) + "\n")
    err = _fails(["ingest", "--format", "ngsim", str(tmp_path / "raw.csv"), "-o",
                  str(tmp_path / "o")], capsys)
    assert "not a whole number: 1.5" in err and "np." not in err
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "meta.json").write_text(
        '{"format_version": 1, "source_format": "ngsim", "culture": "usa"}')
    (tmp_path / "ds" / "tracks.parquet").write_bytes(b"")
    err = _fails(["data", "info", str(tmp_path / "ds")], capsys)
    assert "meta.json: missing key 'recordings'" in err
    assert "1-2 % of the" in build_parser().format_help()
    assert "%%" not in build_parser().format_help()


def _helps(parser: object) -> dict[str, str | None]:
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")  # type: ignore[attr-defined]
    return {c.dest: c.help for c in sub._choices_actions}


def test_help_lists_every_command_with_the_modules_own_help() -> None:
    from dlirl.cli import COMMANDS

    full, listed = _helps(build_parser()), _helps(build_parser([]))
    assert list(full) == list(listed) == list(COMMANDS)  # same commands, same order
    assert listed == full


def test_help_imports_no_heavy_module() -> None:
    """``dlirl --help`` stays fast because it imports none of numpy, pandas, scipy or torch;
    the timing is in BENCHMARKS.md, not here."""
    code = ("import sys, contextlib, io\nfrom dlirl.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n    rc = main(['--help'])\n"
            "print(rc, sorted(m for m in ('numpy', 'pandas', 'scipy', 'torch', 'pyarrow') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert out.stdout.split() == ["0", "[]"]


def test_a_command_still_gets_its_full_parser(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--help"]) == 0
    assert "recalibrate" in capsys.readouterr().out
    assert main(["--version"]) == 0
    assert main(["nonsense"]) == 2
    assert "invalid choice: 'nonsense'" in capsys.readouterr().err


def test_features_without_a_bar_imports_no_tqdm(tmp_path: Path) -> None:
    """``dlirl features --json`` shows no progress bar, so it never imports tqdm (whose
    import costs more than a small dataset's features); a bar imports it when shown."""
    code = ("import sys\nfrom dlirl.cliutil import progress_bar\nimport dlirl.features.commands\n"
            "items = [1, 2]\nshown = progress_bar(items, False, desc='d', unit='u') is items\n"
            "before = 'tqdm' in sys.modules\n"
            "assert list(progress_bar(items, True, desc='d', unit='u')) == items\n"
            "print(shown, before, 'tqdm' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert out.stdout.split() == ["True", "False", "True"]


def test_features_imports_pandas_only_while_it_reads() -> None:
    """``dlirl features`` imports pandas on its own while a second thread reads the dataset
    (the two overlap): importing the command imports none of it."""
    code = "import sys\nimport dlirl.features.commands\nprint('pandas' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert out.stdout.split() == ["False"]
