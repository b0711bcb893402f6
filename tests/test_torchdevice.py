"""``--device cpu|cuda|auto``: resolved once, a missing GPU is one line before anything is read
or written, and ``auto`` on a machine without a GPU trains exactly what ``cpu`` trains."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from dlirl.cli import main
from dlirl.errors import ConfigError
from dlirl.experiments.config import parse_config
from dlirl.experiments.runner import run_experiment
from dlirl.torchdevice import resolve_device

sys.path.insert(0, str(Path(__file__).parent / "train"))
from trainkit import idm_samples, split_by_vehicle


@pytest.fixture
def no_gpu(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def test_resolve(no_gpu: None) -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(ConfigError, match=r"^--device cuda: torch .* sees no CUDA GPU"):
        resolve_device("cuda")
    with pytest.raises(ConfigError, match="unknown device 'gpu'"):
        resolve_device("gpu")


@pytest.mark.parametrize("argv", [
    ["train", "archetype", "DATA", "-o", "OUT"],
    ["train", "recalibrate", "ARCH", "DATA", "--fraction", "0.5", "-o", "OUT"],
    ["train", "localized", "DATA", "--fraction", "0.5", "-o", "OUT"],
    ["simulate", "constant-velocity", "DATA", "-o", "OUT"],
])
def test_cuda_without_a_gpu_is_one_line_and_writes_nothing(
        argv: list[str], no_gpu: None, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    argv = [str(out) if a == "OUT" else str(tmp_path / a) if a.isupper() else a for a in argv]
    assert main([*argv, "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--device cuda" in err[0] and "sees no CUDA GPU" in err[0]
    assert not out.exists()


def test_experiment_device_is_checked_before_out_is_made(no_gpu: None, tmp_path: Path) -> None:
    cfg = parse_config({"source": {"preset": "germany"}, "targets": [{"preset": "china"}],
                        "train": {"device": "cuda"}})
    with pytest.raises(ConfigError, match=r"^train\.device cuda: .* sees no CUDA GPU"):
        run_experiment(cfg, tmp_path / "exp", progress=False)
    assert not (tmp_path / "exp").exists()
    with pytest.raises(ConfigError, match=r"train\.device"):
        parse_config({"source": {"preset": "germany"}, "targets": [{"preset": "china"}],
                      "train": {"device": "gpu"}})


def test_auto_trains_what_cpu_trains_here(no_gpu: None) -> None:
    from dlirl.train import train_localized
    from dlirl.train.dlirl import recalibrate, train_archetype

    train, val = split_by_vehicle(idm_samples(30.0, 12, 30, seed=3, recording="d"), 0.25, seed=0)
    models = {}
    for dev in ("cpu", "auto"):
        arch = train_archetype(train, val, epochs=1, seed=0, progress=False, device=dev)
        full = recalibrate(arch, train, mode="full", epochs=1, seed=0, device=dev)
        loc = train_localized(train, val, epochs=1, seed=0, progress=False, device=dev)
        models[dev] = (arch, full, loc)
    for a, b in zip(models["cpu"], models["auto"], strict=True):
        sa, sb = a.state_dict(), b.state_dict()
        assert all(v.device.type == "cpu" for v in sb.values())
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
