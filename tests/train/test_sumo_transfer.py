"""End to end on SUMO cultures that differ only in preference (desired speed): w fitted on 2 %
of the target beats direct deployment of the source archetype."""

from __future__ import annotations

import re
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest

from dlirl.features.extract import extract_samples
from dlirl.features.schema import FeatureSchema
from dlirl.features.splits import make_split, select_fraction
from dlirl.models.dlirl import DlirlConfig
from dlirl.synth import synthesize
from dlirl.train import one_step_error, recalibrate, train_archetype


@pytest.mark.slow
def test_recalibrated_w_beats_direct_on_a_slower_sumo_culture(tmp_path: Path) -> None:
    text = files("dlirl.synth").joinpath("presets", "germany.toml").read_text(encoding="utf-8")
    # the target: the same road, demand and drivers, but every car driver wants 25 % less speed
    in_drivers = text.index("[drivers.")
    slow = text[:in_drivers] + re.sub(
        r"^speedFactor = ([0-9.]+)",
        lambda m: f"speedFactor = {float(m.group(1)) * 0.75:.3f}",
        text[in_drivers:], flags=re.M)
    slow = slow.replace('name = "germany"', 'name = "germany-slow"')
    assert slow.count("speedFactor = ") == text.count("speedFactor = ") and slow != text
    (tmp_path / "slow.toml").write_text(slow, encoding="utf-8")
    schema = FeatureSchema.make()
    src = extract_samples(synthesize("germany", 4, seed=1, progress=False), schema)
    tgt = extract_samples(synthesize(tmp_path / "slow.toml", 4, seed=2, progress=False),
                          schema)
    s_split, t_split = make_split(src, seed=0), make_split(tgt, seed=0)
    arch = train_archetype(s_split.samples(src, "train"), s_split.samples(src, "val"),
                           cumulants="learned", epochs=6, config=DlirlConfig(encoder="small"),
                           progress=False)
    t_train = t_split.samples(tgt, "train")
    few = select_fraction(np.unique(t_train.vehicle_keys()), 0.02, seed=0)
    small = t_train.select(np.isin(t_train.vehicle_keys(), few))
    test = t_split.samples(tgt, "test")
    direct = one_step_error(arch, test)["rmse_ax"]
    recal = one_step_error(recalibrate(arch, small, seed=0), test)["rmse_ax"]
    assert recal < direct, (recal, direct, len(small))
