"""Recalibration on a hand-built target whose right w is known: actions drawn from the softmax
policy of a fixed Ψ with a chosen w*. The likelihood's optimum is w* (up to sampling), so the
fit must find it; and a w-only fit must leave every other tensor bit for bit as it was."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from trainkit import idm_samples, toy_dataset

from dlirl.cli import main
from dlirl.features.samples import Samples
from dlirl.models.checkpoint import load_model
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.models.transform import input_statistics
from dlirl.train.commands import changed_parameters
from dlirl.train.dlirl import recalibrate


def whitened_archetype(s: Samples, seed: int = 0) -> DlirlModel:
    """A model whose Ψ head is set by hand so that, over the samples' states and the action
    grid, the action-dependent part of Ψ has 12 uncorrelated unit-variance components: every
    direction of w changes the policy, so w is identifiable from the actions."""
    torch.manual_seed(seed)
    mean, std = input_statistics(s.states, s.schema)
    model = DlirlModel(s.schema, DlirlConfig(), input_mean=mean, input_std=std).eval()
    x = model.transform(torch.from_numpy(s.states))
    with torch.no_grad():
        for net in model.axes():
            h = net.hidden(net.encoder(x))  # [N, A, M]
            centred = (h - h.mean(1, keepdim=True)).reshape(-1, h.shape[-1])
            _, sv, vt = torch.linalg.svd(centred, full_matrices=False)
            scale = sv[:12] / np.sqrt(centred.shape[0])
            net.psi_head.weight.copy_(vt[:12] / scale[:, None])
    return model


def random_w(seed: int) -> list[torch.Tensor]:
    """A w* [12] per axis, every entry drawn from N(0, 1) (float32)."""
    rng = np.random.default_rng(seed)
    return [torch.from_numpy(rng.normal(0.0, 1.0, 12).astype(np.float32)) for _ in range(2)]


def softmax_target(model: DlirlModel, s: Samples, w_star: list[torch.Tensor],
                   seed: int) -> Samples:
    """``s`` with each axis' action drawn from π(a|s) ∝ exp(Ψ(s, a)·w*) on the model's grid."""
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        psi = model.psi_grids(torch.from_numpy(s.states))
    actions = np.zeros((len(s), 2), np.float32)
    for k, net in enumerate(model.axes()):
        p = torch.softmax(torch.einsum("nak,k->na", psi[k], w_star[k]), -1).double().numpy()
        idx = (p.cumsum(1) < rng.random(len(s))[:, None]).sum(1).clip(0, p.shape[1] - 1)
        actions[:, k] = net.grid.numpy()[idx]
    return replace(s, actions=actions)


def test_recalibration_recovers_a_known_w() -> None:
    states = idm_samples(30.0, 120, 40, seed=3)
    archetype = whitened_archetype(states)
    w_star = random_w(0)
    target = softmax_target(archetype, states, w_star, seed=1)
    # the plain likelihood fit, run to convergence: with the default tol (1e-5) Adam stops
    # while the norm of w (the softmax temperature, a flat direction) is still 10-22 % short
    model = recalibrate(archetype, target, prior=0.0, tol=1e-9, max_steps=20000)
    for net, arch, ws in zip(model.axes(), archetype.axes(), w_star, strict=True):
        w, w0 = net.w.detach()[0], arch.w.detach()[0]
        print(f"|w|/|w*| {float(w.norm() / ws.norm()):.3f}, cosine "
              f"{float(w @ ws / (w.norm() * ws.norm())):.4f}, |w - w*|/|w*| "
              f"{float((w - ws).norm() / ws.norm()):.3f}")
        assert float((w0 - ws).norm() / ws.norm()) > 1.0  # the archetype's w is far from it
        assert float(w.norm() / ws.norm()) == pytest.approx(1.0, abs=0.1)
        assert float(w @ ws / (w.norm() * ws.norm())) > 0.99  # within 10 % in direction
        assert float((w - ws).norm() / ws.norm()) < 0.1


def test_w_only_recalibration_changes_w_and_nothing_else() -> None:
    states = idm_samples(25.0, 20, 20, seed=5)
    archetype = whitened_archetype(states)
    w_star = [torch.full((12,), 0.5), torch.linspace(-1.0, 1.0, 12)]
    model = recalibrate(archetype, softmax_target(archetype, states, w_star, seed=2))
    before, after = archetype.state_dict(), model.state_dict()
    assert before.keys() == after.keys()
    for name, tensor in after.items():
        if name in ("lon.w", "lat.w"):
            assert not torch.equal(tensor, before[name])
        else:
            assert torch.equal(tensor, before[name]), name
    changed = changed_parameters(archetype, model)
    assert changed["count"] == 24 and set(changed["tensors"]) == {"lon.w", "lat.w"}
    assert changed["of"] == sum(t.numel() for t in after.values())


def test_recalibrate_prints_the_changed_count_and_the_probes(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]
                                                             ) -> None:
    src = toy_dataset(20, 12, seed=0, desired_speed=32.0, culture="src").write(tmp_path / "src")
    tgt = toy_dataset(20, 12, seed=1, desired_speed=22.0, culture="tgt").write(tmp_path / "tgt")
    arch = tmp_path / "arch"
    assert main(["train", "archetype", str(src), "-o", str(arch), "--epochs", "1", "--json"]) == 0
    capsys.readouterr()
    assert main(["train", "recalibrate", str(arch), str(tgt), "--fraction", "0.5",
                 "-o", str(tmp_path / "r"), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["changed_parameters"]["count"] == 24
    assert set(r["changed_parameters"]["tensors"]) == {"lon.w", "lat.w"}
    for who in ("archetype", "recalibrated"):
        assert [x["start_speed"] for x in r["probes"][who]["free_road"]] == [15.0, 27.0, 40.0]
    assert isinstance(r["probes"]["change"], str) and r["probes"]["change"]
    posterior = r["w_posterior"]  # per axis and term: w and its 95 % Laplace interval
    assert [(x["axis"], x["term"]) for x in posterior] == [
        (ax, f"learned_{i}") for ax in ("lon", "lat") for i in range(12)]
    model_w = json.loads((tmp_path / "r" / "model.json").read_text())["w_posterior"]
    assert model_w == posterior
    loaded = load_model(arch, kind="dlirl")
    w_arch = [*loaded.lon.w.mean(0).tolist(), *loaded.lat.w.mean(0).tolist()]
    for x, w0 in zip(posterior, w_arch, strict=True):
        assert x["archetype"] == pytest.approx(w0)
        if x["sd"] is not None:
            assert x["low"] < x["w"] < x["high"]
    assert main(["train", "recalibrate", str(arch), str(tgt), "--fraction", "0.5",
                 "-o", str(tmp_path / "r"), "--force"]) == 0
    out = capsys.readouterr().out
    assert "changed parameters: 24 of " in out and "(lat.w, lon.w)" in out
    assert "archetype: free-road speed" in out and "recalibrated: free-road speed" in out
    assert f"the recalibrated driver {r['probes']['change']}" in out
    assert "culture vector w (95 % Laplace interval at the fitted w):" in out
    for ax in ("lon", "lat"):
        assert sum(ln.startswith(f"  {ax}  learned_") for ln in out.splitlines()) == 12
    first = next(x for x in posterior if x["axis"] == "lon")
    row = next(ln.split() for ln in out.splitlines() if ln.startswith("  lon  learned_0 "))
    assert float(row[2]) == pytest.approx(first["archetype"], abs=1e-4)
    assert float(row[3]) == pytest.approx(first["w"], abs=1e-4)
