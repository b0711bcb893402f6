"""Feature matching in closed loop on a target whose right w is known by construction: the
target's drives are the log replay of the archetype with w moved along its strongest search
direction (by TARGET_STEP units), so the fit must move w back along that direction and its
drives toward the target's; and it must change w alone."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dlirl.cli import main
from dlirl.data.dataset import Dataset
from dlirl.errors import ConfigError
from dlirl.features.extract import extract_samples
from dlirl.features.samples import Samples
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.sim import simulate
from dlirl.testing.train import split_by_vehicle, toy_dataset
from dlirl.train import recalibrate, train_archetype
from dlirl.train.commands import changed_parameters
from dlirl.train.feature_matching import (
    recalibrate_closed_loop,
    search_directions,
    w_of,
    with_w,
)

#: Isolated vehicles of toy_dataset(12, ...): one lane, 450 m apart, so a vehicle's drive
#: does not depend on where the others are (the target is then exactly w*'s drives).
TRACKS = (1, 4, 7, 10)
KEYS = [f"r1/{t}" for t in TRACKS]
TARGET_STEP = 10.0


@pytest.fixture(scope="module")
def world() -> tuple[DlirlModel, Dataset, Samples, np.ndarray, Dataset]:
    """A state-mode archetype, the base world, its samples, the search basis at the
    archetype's w, and the target: the base egos driven by w* = w0 + TARGET_STEP·basis[0]."""
    src = extract_samples(toy_dataset(30, 20, seed=5, desired_speed=28.0))
    train, val = split_by_vehicle(src, 0.2, seed=0)
    arch = train_archetype(train, val, cumulants="state", epochs=3, seed=0,
                           config=DlirlConfig(encoder="small"), progress=False)
    base = toy_dataset(12, 24, seed=0, desired_speed=28.0).filter(tracks=list(TRACKS))
    samples = extract_samples(base)
    basis = search_directions(arch, samples, 4)
    w_star = w_of(arch) + TARGET_STEP * basis[0]
    target = simulate(with_w(arch, w_star).policy(), base, progress=False).rollouts
    return arch, base, samples, basis, target


def _mean_vx(model: DlirlModel, ds: Dataset) -> float:
    d = simulate(model.policy(), ds, egos=KEYS, progress=False).rollouts.tracks
    return float(d.loc[d["simulated"], "vx"].mean())


def test_fit_drives_like_the_target_and_finds_the_known_w(world) -> None:  # type: ignore[no-untyped-def]
    arch, _, samples, basis, target = world
    w0 = w_of(arch).copy()
    w_star = w0 + TARGET_STEP * basis[0]
    # the target replays exactly: its own w matches its drives, the archetype's does not
    at_star = recalibrate_closed_loop(arch, target, KEYS, samples=samples,
                                      start=with_w(arch, w_star), budget=1)
    assert at_star.meta["feature_matching"]["mismatch_start"] < 0.01
    fit = recalibrate_closed_loop(arch, target, KEYS, samples=samples, start=arch, budget=32,
                                  sigma=4.0)
    fm = fit.meta["feature_matching"]
    print(f"mismatch {fm['mismatch_start']:.4f} -> {fm['mismatch']:.4f}, step {fm['step']}")
    assert fm["mismatch_start"] > 0.3  # the start drives unlike the target
    assert fm["mismatch"] < 0.5 * fm["mismatch_start"]
    assert fm["simulations"] == 32
    # the strong direction's coordinate of w - w*: -TARGET_STEP at the start, halved at least
    coord = np.linalg.lstsq(basis.T, w_of(fit) - w_star, rcond=None)[0]
    assert abs(coord[0]) < 0.5 * TARGET_STEP
    # driving moved toward the target's mean speed, measured afresh
    v_target = float(target.tracks.loc[target.tracks["simulated"], "vx"].mean())
    v_start, v_fit = _mean_vx(arch, target), _mean_vx(fit, target)
    print(f"mean vx: start {v_start:.2f}, fit {v_fit:.2f}, target {v_target:.2f} m/s")
    assert abs(v_fit - v_target) < 0.5 * abs(v_start - v_target)
    changed = changed_parameters(arch, fit)
    assert set(changed["tensors"]) == {"lon.w", "lat.w"}
    assert 0 < changed["count"] <= 24
    assert np.array_equal(w_of(arch), w0)  # the archetype is not modified


def test_same_seed_same_w(world) -> None:  # type: ignore[no-untyped-def]
    arch, _, samples, _, target = world
    runs = [w_of(recalibrate_closed_loop(arch, target, KEYS, samples=samples, start=arch,
                                       budget=5, seed=s)) for s in (3, 3, 4)]
    assert np.array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


def test_bad_vehicles_are_one_line_config_errors(world) -> None:  # type: ignore[no-untyped-def]
    arch, _, samples, _, target = world
    for vehicles, words in (([], "no target vehicles"), (["r1/99"], "r1/99 is not in the target"),
                            (["r1"], "'r1' is not 'recording/track'")):
        with pytest.raises(ConfigError, match=words) as err:
            recalibrate_closed_loop(arch, target, vehicles, samples=samples, start=arch)
        assert "\n" not in str(err.value)
    with pytest.raises(ConfigError, match=r"directions must be in 2\.\.24"):
        recalibrate_closed_loop(arch, target, KEYS, samples=samples, start=arch, directions=1)


def test_cli_fit_feature_matching_changes_only_w(world, tmp_path: Path,  # type: ignore[no-untyped-def]
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    arch, _, _, _, target = world
    arch.save(tmp_path / "arch")
    target.write(tmp_path / "tgt")
    assert main(["train", "recalibrate", str(tmp_path / "arch"), str(tmp_path / "tgt"),
                 "--fraction", "1", "--fit", "feature-matching", "--budget", "3",
                 "-o", str(tmp_path / "fm"), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["fit"] == "feature-matching"
    assert set(r["changed_parameters"]["tensors"]) == {"lon.w", "lat.w"}
    assert r["feature_matching"]["simulations"] == 3
    assert r["feature_matching"]["vehicles"] >= 1


def test_cli_feature_matching_needs_the_canonical_dataset(world, tmp_path: Path,  # type: ignore[no-untyped-def]
                                                          capsys: pytest.CaptureFixture[str]
                                                          ) -> None:
    arch, _, _, _, target = world
    arch.save(tmp_path / "arch")
    target.write(tmp_path / "tgt")
    assert main(["features", str(tmp_path / "tgt"), "-o", str(tmp_path / "feats"), "--json"]) == 0
    capsys.readouterr()
    args = ["train", "recalibrate", str(tmp_path / "arch"), str(tmp_path / "feats"),
            "--fraction", "1", "--fit", "feature-matching", "-o", str(tmp_path / "fm")]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "needs the canonical dataset, not a features folder" in err and "\n" not in err
    assert main([*args[:3], str(tmp_path / "tgt"), *args[4:], "--mode", "full"]) == 2
    assert "fits w alone: use --mode w" in capsys.readouterr().err
    assert not (tmp_path / "fm").exists()


def test_default_start_is_the_likelihood_fit_on_the_vehicles_samples(world) -> None:  # type: ignore[no-untyped-def]
    arch, _, _, _, target = world
    fit = recalibrate_closed_loop(arch, target, KEYS[:2], budget=1)  # the start alone
    every = extract_samples(target, arch.schema)
    mine = every.select(np.isin(every.vehicle_keys(), KEYS[:2]))
    assert 0 < len(mine) < len(every)
    assert np.array_equal(w_of(fit), w_of(recalibrate(arch, mine, seed=0)))
    assert set(changed_parameters(arch, fit)["tensors"]) == {"lon.w", "lat.w"}
