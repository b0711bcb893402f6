"""Seed ensembles end to end (dlirl.train.ensemble, ``dlirl train ... --ensemble K``): K members
of seeds S..S+K-1, ``--ensemble 1`` as today, resuming after an interruption, recalibrating
every member's w and nothing else."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from dlirl.cli import main
from dlirl.errors import ConfigError
from dlirl.models.checkpoint import load_model, load_policy
from dlirl.models.policy import EnsemblePolicy, Observation
from dlirl.testing.train import toy_dataset
from dlirl.train import dlirl as train_dlirl
from dlirl.train.ensemble import member_seeds, train_ensemble

ARCHETYPE = ["--epochs", "1", "--encoder", "small", "--cumulants", "state", "--json"]


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("ensemble-cli")
    src = toy_dataset(30, 12, seed=0, desired_speed=32.0, culture="src").write(root / "src")
    tgt = toy_dataset(30, 12, seed=1, desired_speed=22.0, culture="tgt").write(root / "tgt")
    return {"root": root, "src": src, "tgt": tgt}


@pytest.fixture(scope="module")
def ensemble(data: dict[str, Path]) -> Path:
    out = data["root"] / "ens"
    assert main(["train", "archetype", str(data["src"]), "-o", str(out), "--seed", "3",
                 "--ensemble", "2", *ARCHETYPE]) == 0
    return out


def _weights(folder: Path) -> dict[str, torch.Tensor]:
    return load_file(str(folder / "model.safetensors"))


def test_two_members_of_seeds_s_and_s_plus_1_that_differ(
        ensemble: Path, data: dict[str, Path]) -> None:
    ens = load_model(ensemble)
    assert ens.kind == "ensemble" and ens.member_kind == "dlirl" and ens.seeds == (3, 4)
    assert [m.meta["seed"] for m in ens.members] == [3, 4]
    a, b = (_weights(ensemble / "members" / k) for k in ("0", "1"))
    assert a.keys() == b.keys() and not torch.equal(a["lon.w"], b["lon.w"])
    assert not Path(f"{ensemble}.partial").exists()  # finished: the partial folder is gone
    # member 1 is the single model of --seed 4, bit for bit
    single = data["root"] / "single4"
    assert main(["train", "archetype", str(data["src"]), "-o", str(single), "--seed", "4",
                 *ARCHETYPE]) == 0
    w = _weights(single)
    assert w.keys() == b.keys() and all(torch.equal(w[k], b[k]) for k in w)
    # the loaded ensemble drives as EnsemblePolicy of its loaded members
    states = np.zeros((2, 4, ens.schema.n_features), np.float32)
    states[..., ens.schema.index("vx")] = [[20.0], [30.0]]
    obs = Observation(states=states, gaps=np.full((2, 8), np.nan, np.float32),
                      closing_speeds=np.full((2, 8), np.nan, np.float32))
    want = EnsemblePolicy([load_policy(ensemble / "members" / k) for k in ("0", "1")]).act(obs)
    assert np.array_equal(load_policy(ensemble).act(obs), want)


def test_ensemble_1_writes_the_model_of_today(data: dict[str, Path]) -> None:
    today, one = data["root"] / "today", data["root"] / "one"
    assert main(["train", "archetype", str(data["src"]), "-o", str(today), *ARCHETYPE]) == 0
    assert main(["train", "archetype", str(data["src"]), "-o", str(one), "--ensemble", "1",
                 *ARCHETYPE]) == 0
    assert (today / "model.safetensors").read_bytes() == (one / "model.safetensors").read_bytes()
    assert (json.loads((today / "model.json").read_text())
            == json.loads((one / "model.json").read_text()))
    assert json.loads((one / "model.json").read_text())["kind"] == "dlirl"


def test_an_interrupted_run_resumes_training_only_the_missing_members(
        data: dict[str, Path], ensemble: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = data["root"] / "resumed"
    real = train_dlirl.train_archetype
    seeds: list[int] = []

    def interrupted(*args: Any, **kw: Any) -> Any:
        seeds.append(kw["seed"])
        if kw["seed"] == 4:
            raise KeyboardInterrupt  # Ctrl-C while member 2 trains
        return real(*args, **kw)

    monkeypatch.setattr(train_dlirl, "train_archetype", interrupted)
    argv = ["train", "archetype", str(data["src"]), "-o", str(out), "--seed", "3",
            "--ensemble", "2", *ARCHETYPE]
    assert main(argv) == 130 and seeds == [3, 4]
    partial = Path(f"{out}.partial")
    assert not out.exists() and (partial / "seed-3" / "model.json").is_file()
    assert not (partial / "seed-4").exists()
    # another setting: refused in one line, the finished member kept
    capsys.readouterr()
    assert main([*argv, "--lr", "0.002"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "lr: 0.001 there, 0.002 now" in err and "--force" in err
    assert (partial / "seed-3" / "model.json").is_file()
    # the same arguments: only seed 4 is trained, and the ensemble is the uninterrupted one's
    seeds.clear()
    monkeypatch.setattr(train_dlirl, "train_archetype",
                        lambda *a, **kw: seeds.append(kw["seed"]) or real(*a, **kw))
    assert main(argv) == 0 and seeds == [4]
    r = json.loads(capsys.readouterr().out)
    assert [m["reused"] for m in r["members"]] == [True, False] and r["seeds"] == [3, 4]
    assert not partial.exists()
    for k in ("0", "1"):
        a, b = _weights(out / "members" / k), _weights(ensemble / "members" / k)
        assert a.keys() == b.keys() and all(torch.equal(a[n], b[n]) for n in a)
        assert ((out / "members" / k / "model.json").read_text()
                == (ensemble / "members" / k / "model.json").read_text())


def test_a_foreign_folder_where_the_partial_one_goes_is_never_deleted(
        data: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    out = data["root"] / "foreign"
    mine = Path(f"{out}.partial")
    mine.mkdir()
    (mine / "notes.txt").write_text("the user's")
    capsys.readouterr()
    for force in ([], ["--force"]):  # --force replaces the named output, not this folder
        assert main(["train", "archetype", str(data["src"]), "-o", str(out), "--ensemble", "2",
                     *ARCHETYPE, *force]) == 2
        assert "partial" in capsys.readouterr().err
        assert (mine / "notes.txt").read_text() == "the user's" and not out.exists()


def test_recalibrating_an_ensemble_changes_only_the_members_w(
        data: dict[str, Path], ensemble: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = data["root"] / "recal"
    capsys.readouterr()
    assert main(["train", "recalibrate", str(ensemble), str(data["tgt"]), "--fraction", "0.2",
                 "--seed", "1", "-o", str(out), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["kind"] == "ensemble" and r["changed_parameters"]["count"] == 2 * 24
    assert r["trainable_parameters"] == 2 * 24 and r["seeds"] == [3, 4]
    assert set(r["changed_parameters"]["tensors"]) == {
        f"members/{k}/{axis}.w" for k in (0, 1) for axis in ("lon", "lat")}
    recal = load_model(out)
    assert recal.kind == "ensemble" and recal.meta["role"] == "recalibrated"
    for k in ("0", "1"):
        before, after = _weights(ensemble / "members" / k), _weights(out / "members" / k)
        assert before.keys() == after.keys()
        changed = {n for n in before if not torch.equal(before[n], after[n])}
        assert changed == {"lon.w", "lat.w"}


def test_a_localized_ensemble_shares_the_fraction_and_cannot_be_recalibrated(
        data: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    out = data["root"] / "loc"
    assert main(["train", "localized", str(data["tgt"]), "--fraction", "0.5", "--epochs", "1",
                 "--ensemble", "2", "-o", str(out), "--json"]) == 0
    ens = load_model(out)
    assert ens.member_kind == "localized" and ens.seeds == (0, 1)
    hashes = {m.meta["samples_sha256"] for m in ens.members}
    assert len(hashes) == 1  # both members saw the same 50 % of the vehicles
    capsys.readouterr()
    assert main(["train", "recalibrate", str(out), str(data["tgt"]), "--fraction", "0.2",
                 "-o", str(data["root"] / "never")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "an ensemble of 'localized' models" in err


def test_train_ensemble_in_python_trains_each_seed_once() -> None:
    calls: list[int] = []

    class Member:
        kind = "localized"

        def __init__(self, seed: int) -> None:
            from dlirl.features.schema import FeatureSchema

            self.schema, self.meta = FeatureSchema.named("car-following"), {"seed": seed}

    ens = train_ensemble(lambda s: calls.append(s) or Member(s), 3, seed=7)
    assert calls == [7, 8, 9] and ens.seeds == (7, 8, 9) and len(ens) == 3
    assert member_seeds(2, 2**32 - 2) == [2**32 - 2, 2**32 - 1]
    with pytest.raises(ConfigError, match="a seed must be in"):
        member_seeds(3, 2**32 - 2)
    with pytest.raises(ConfigError, match="1 to 1024 members"):
        member_seeds(0, 0)


def test_recalibrate_ensemble_in_python_is_recalibrate_of_each_member(
        data: dict[str, Path], ensemble: Path) -> None:
    from dlirl.train.data import load_split_samples
    from dlirl.train.dlirl import recalibrate
    from dlirl.train.ensemble import recalibrate_ensemble

    ens = load_model(ensemble)
    target = load_split_samples(data["tgt"], schema=ens.schema, progress=False).train
    got = recalibrate_ensemble(ens, target, seed=2, prior=0.0)
    assert got.seeds == ens.seeds and got.meta["role"] == "recalibrated"
    for before, after in zip(ens.members, got.members, strict=True):
        want = recalibrate(before, target, seed=2, prior=0.0)
        assert all(torch.equal(v, want.state_dict()[k]) for k, v in after.state_dict().items())
        changed = {k for k, v in before.state_dict().items()
                   if not torch.equal(v, after.state_dict()[k])}
        assert changed == {"lon.w", "lat.w"}


def test_resume_continues_the_member_in_progress_from_its_checkpoint(
        data: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    out, single = data["root"] / "ckpt-resumed", data["root"] / "single4-2epochs"
    two = [a if a != "1" else "2" for a in ARCHETYPE]  # --epochs 2
    assert main(["train", "archetype", str(data["src"]), "-o", str(single), "--seed", "4",
                 *two]) == 0
    real = train_dlirl.train_archetype
    resumed: dict[int, bool] = {}

    def cut_after_one_epoch(*args: Any, **kw: Any) -> Any:
        if kw["seed"] == 4:  # its epoch 1 checkpointed, then Ctrl-C
            real(*args, **{**kw, "epochs": 1})
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(train_dlirl, "train_archetype", cut_after_one_epoch)
    argv = ["train", "archetype", str(data["src"]), "-o", str(out), "--seed", "3",
            "--ensemble", "2", *two]
    assert main(argv) == 130

    def record(*args: Any, **kw: Any) -> Any:
        resumed[kw["seed"]] = kw["resume"]
        return real(*args, **kw)

    monkeypatch.setattr(train_dlirl, "train_archetype", record)
    assert main([*argv, "--resume"]) == 0
    assert resumed == {4: True}  # seed 3 reused, seed 4 continued from epoch 1
    a, b = _weights(out / "members" / "1"), _weights(single)
    assert a.keys() == b.keys() and all(torch.equal(a[n], b[n]) for n in a)
    hist = json.loads((out / "members" / "1" / "model.json").read_text())["history"]
    assert [h["epoch"] for h in hist] == [1, 2]
