"""``dlirl train archetype | recalibrate | localized`` end to end on a small canonical dataset."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dlirl.cli import main
from dlirl.features.commands import write_features
from dlirl.testing.train import toy_dataset
from dlirl.train import PRIOR_GRID


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("train-cli")
    src = toy_dataset(30, 12, seed=0, desired_speed=32.0, culture="src").write(root / "src")
    tgt = toy_dataset(30, 12, seed=1, desired_speed=22.0, culture="tgt").write(root / "tgt")
    short = toy_dataset(30, 6, seed=2, culture="short").write(root / "short")
    return {"root": root, "src": src, "tgt": tgt, "short": short}


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def archetype(data: dict[str, Path]) -> Path:
    out = data["root"] / "arch"
    assert main(["train", "archetype", str(data["src"]), "-o", str(out), "--epochs", "2",
                 "--encoder", "small", "--cumulants", "state", "--json"]) == 0
    return out


def test_archetype_writes_a_model_and_a_checkpoint(archetype: Path) -> None:
    meta = json.loads((archetype / "model.json").read_text())
    assert meta["kind"] == "dlirl" and meta["culture"] == "src"
    assert meta["config"]["cumulants"] == "state" and len(meta["history"]) == 2
    assert (Path(f"{archetype}.ckpt") / "last" / "state.safetensors").is_file()


def test_recalibrate_reports_24_parameters(data: dict[str, Path], archetype: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    out = data["root"] / "recal"
    rc, stdout, _ = _run(["train", "recalibrate", str(archetype), str(data["tgt"]),
                          "--fraction", "0.2", "--seed", "3", "-o", str(out), "--json"], capsys)
    assert rc == 0
    r = json.loads(stdout)
    assert r["trainable_parameters"] == 24 and r["fraction"] == 0.2 and r["mode"] == "w"
    assert r["vehicles"]["train"] == 4  # 20 % of the 21 training vehicles of the 70/10/20 split
    prior = json.loads((out / "model.json").read_text())["prior"]
    assert prior["setting"] == "auto" and {prior["lon"], prior["lat"]} <= set(PRIOR_GRID)
    rc, stdout, _ = _run(["train", "recalibrate", str(archetype), str(data["tgt"]),
                          "--fraction", "0.2", "-o", str(out)], capsys)
    assert rc == 0 and "trainable parameters: 24" in stdout


def test_localized_on_a_features_folder(data: dict[str, Path],
                                        capsys: pytest.CaptureFixture[str]) -> None:
    feats = data["root"] / "feats"
    write_features(data["tgt"], feats, progress=False)
    out = data["root"] / "loc"
    rc, stdout, _ = _run(["train", "localized", str(feats), "--fraction", "1", "--epochs", "1",
                          "-o", str(out), "--json"], capsys)
    assert rc == 0
    r = json.loads(stdout)
    assert r["kind"] == "localized" and r["test_error"]["rmse_ax"] > 0
    assert json.loads((out / "model.json").read_text())["fraction"] == 1.0


@pytest.mark.parametrize("prior", ["-1", "nan", "strong"])
def test_bad_prior_is_one_line(prior: str, data: dict[str, Path], archetype: Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "recalibrate", str(archetype), str(data["tgt"]), "--fraction", "0.5",
                 "--prior", prior, "-o", str(data["root"] / "never")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--prior" in err
    assert not (data["root"] / "never").exists()


@pytest.mark.parametrize("fraction", ["0", "1.5", "-0.1", "half"])
def test_fraction_outside_0_1_is_one_line(fraction: str, data: dict[str, Path],
                                           capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "localized", str(data["tgt"]), "--fraction", fraction, "-o",
                 str(data["root"] / "never")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--fraction" in err
    assert not (data["root"] / "never").exists()


def test_too_few_samples_for_the_fraction(data: dict[str, Path],
                                          capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = _run(["train", "localized", str(data["short"]), "--fraction", "0.01", "-o",
                       str(data["root"] / "never")], capsys)
    assert rc == 2 and err.count("\n") == 1
    # 1 of 21 training vehicles with 6 s at 5 Hz: 30 decision steps give fewer than 30 samples
    assert "of 21 training vehicles" in err and "selects 1 vehicle(s) with" in err
    assert "needs at least 32 samples" in err
    assert not (data["root"] / "never").exists()


def test_corrupt_or_foreign_archetype(data: dict[str, Path], archetype: Path,
                                      capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "model.json").write_text("{}")
    rc, _, err = _run(["train", "recalibrate", str(bad), str(data["tgt"]), "--fraction", "0.5",
                       "-o", str(tmp_path / "out")], capsys)
    assert rc == 2 and err.count("\n") == 1 and "not a dlirl model file" in err
    rc, _, err = _run(["train", "recalibrate", str(data["src"]), str(data["tgt"]), "--fraction",
                       "0.5", "-o", str(tmp_path / "out")], capsys)
    assert rc == 2 and "missing model.json" in err
    assert not (tmp_path / "out").exists()


def test_localized_chooses_its_epoch_by_driving(data: dict[str, Path],
                                                capsys: pytest.CaptureFixture[str]) -> None:
    out = data["root"] / "loc-driven"
    rc, _, _ = _run(["train", "localized", str(data["tgt"]), "--fraction", "1",
                     "--epochs", "2", "--selection", "closed-loop", "-o", str(out),
                     "--json"], capsys)
    assert rc == 0
    hist = json.loads((out / "model.json").read_text())["history"]
    assert len(hist) == 2
    for h in hist:  # 3 validation vehicles of the 70/10/20 split, free road: no collision
        assert h["val_egos"] == 3 and h["val_at_fault"] == 0
        assert h["val_closed_loop"] == h["val_ade_m"] > 0


def test_closed_loop_selection_needs_a_dataset(data: dict[str, Path],
                                               capsys: pytest.CaptureFixture[str]) -> None:
    feats = data["root"] / "feats-sel"
    write_features(data["tgt"], feats, progress=False)
    rc, _, err = _run(["train", "localized", str(feats), "--fraction", "1", "--epochs", "1",
                       "--selection", "closed-loop", "-o", str(data["root"] / "x")], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "canonical dataset, not a features folder" in err
    rc, _, err = _run(["train", "localized", str(data["tgt"]), "--fraction", "1",
                       "--selection", "driving", "-o", str(data["root"] / "x")], capsys)
    assert rc == 2 and "'loss', 'closed-loop'" in err


@pytest.mark.parametrize("mode", ["rollout", "idm"])
def test_computed_archetype_fits_24_numbers_and_needs_the_gaps(
        mode: str, data: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    out = data["root"] / mode
    rc, _, _ = _run(["train", "archetype", str(data["src"]), "-o", str(out), "--schema",
                     "driving", "--cumulants", mode, "--json"], capsys)
    assert rc == 0
    meta = json.loads((out / "model.json").read_text())
    assert meta["config"]["cumulants"] == mode and meta["trainable_parameters"] == 24
    rc, _, err = _run(["train", "archetype", str(data["src"]), "-o", str(data["root"] / "r2"),
                       "--cumulants", mode], capsys)
    assert rc == 2 and "gap_front" in err and len(err.strip().splitlines()) == 1


def test_recovery_settings_reach_the_trainer_only_where_given(
        data: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    base = ["train", "localized", str(data["src"]), "--fraction", "1", "--schema", "driving",
            "--epochs", "1", "--recovery", "perturb+unroll", "--selection", "loss", "--json"]
    metas = {}
    for name, extra in (("given", ["--speed-std", "4", "--unroll-every", "2"]), ("unset", [])):
        out = data["root"] / f"rec-{name}"
        rc, _, _ = _run([*base, "-o", str(out), *extra], capsys)
        assert rc == 0
        metas[name] = json.loads((out / "model.json").read_text())
    assert metas["given"]["recovery"]["options"]["speed_std"] == 4.0
    assert metas["given"]["unroll"]["every"] == 2
    assert metas["unset"]["recovery"]["options"]["speed_std"] == 2.0  # RecoveryOptions' default
    assert metas["unset"]["unroll"]["every"] == 1
    rc, _, err = _run([*base, "-o", str(data["root"] / "rec-bad"), "--speed-std", "0"], capsys)
    assert rc == 2 and "--speed-std" in err
