"""The lane-change starts' weight in the lateral loss of the archetype (docs/models.md,
"Lane-change starts")."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from dlirl.errors import ConfigError
from dlirl.features.samples import Samples
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.train.dlirl import dlirl_loss, lane_change_starts, make_batch


def _with_lateral(s: Samples) -> Samples:
    """Four rows of ``s`` with lateral speed vy (last frame) and logged ay set by hand."""
    s = s.select(np.arange(4))
    states, actions = s.states.copy(), s.actions.copy()
    iv = s.schema.columns.index("vy")
    # start (vy 0, ay 1) | already moving (vy 0.3) | too small (ay 0.2) | start to the right
    states[:, -1, iv] = [0.0, 0.3, 0.0, 0.04]
    actions[:, 1] = [1.0, 1.0, 0.2, -0.6]
    return replace(s, states=states, actions=actions)


def test_starts_are_the_rows_with_no_lateral_speed_and_a_lane_change_sized_ay(
        source_split: tuple[Samples, Samples]) -> None:
    s = _with_lateral(source_split[0])
    assert lane_change_starts(s).tolist() == [True, False, False, True]


def test_weight_w_is_the_lateral_loss_of_the_starts_repeated_w_times(
        source_split: tuple[Samples, Samples]) -> None:
    """Weight 3 on the two starts = the unweighted loss with both starts twice more in the
    batch, on the lateral axis; the longitudinal loss stays that of the unweighted rows."""
    s = _with_lateral(source_split[0])
    torch.manual_seed(0)
    model = DlirlModel(s.schema, DlirlConfig(encoder="small")).eval()
    starts = s.select(np.array([0, 3]))
    with torch.no_grad():
        _, weighted = dlirl_loss(model, make_batch(model, s, lane_change_weight=3.0), itd=False)
        _, plain = dlirl_loss(model, make_batch(model, s), itd=False)
        _, repeated = dlirl_loss(model, make_batch(model, Samples.concat([s, starts, starts])),
                                 itd=False)
    assert weighted["lat_ce"] == pytest.approx(repeated["lat_ce"], rel=1e-5)
    assert weighted["lat_mse"] == pytest.approx(repeated["lat_mse"], rel=1e-5)
    assert weighted["lat_ce"] != pytest.approx(plain["lat_ce"], rel=1e-3)
    assert weighted["lon_ce"] == plain["lon_ce"] and weighted["lon_mse"] == plain["lon_mse"]
    # weight 1 is the plain loss exactly (no weights built)
    assert make_batch(model, s, lane_change_weight=1.0).lat_weight is None


def test_hazard_training_fits_the_scale_whose_expected_starts_are_the_logged_ones(
        source_split: tuple[Samples, Samples]) -> None:
    """lane_changes="hazard": the model's config carries the c under which Σ q' over the
    lane-keeping training samples equals their logged starts (recomputed here by hand from π)."""
    from dlirl.models.lane_hazard import LC_START_VY, start_mass, start_probability
    from dlirl.train import train_archetype

    train, val = source_split
    train = Samples.concat([_with_lateral(train), train])  # two starts, at least
    model = train_archetype(train, val, epochs=1, progress=False, lane_changes="hazard")
    c = model.config.lane_change_scale
    assert c is not None and c > 0
    keep = np.abs(train.states[:, -1, train.schema.columns.index("vy")]) < LC_START_VY
    with torch.no_grad():
        p_lat = model.policy_probs(torch.from_numpy(train.states[keep]))[1].numpy()
    expected = start_probability(start_mass(p_lat, model.lat.grid.numpy()), c).sum()
    assert expected == pytest.approx(lane_change_starts(train)[keep].sum(), rel=1e-6)
    with pytest.raises(ConfigError, match="lane_changes"):
        train_archetype(train, val, epochs=1, progress=False, lane_changes="always")


def test_the_closed_loop_scale_is_the_one_whose_drives_make_the_logged_rate(
        monkeypatch: pytest.MonkeyPatch, source_split: tuple[Samples, Samples]) -> None:
    """A stand-in simulator whose lane changes per km are 0.01 / c, against a log of 0.4 per
    km: c = 0.025, found from the open-loop 0.05 within the bisection's resolution (8 steps
    over 8 octaves: 1/32 octave, 2.2 %); every c driven with the same seed and the model's
    config left as it was."""
    import pandas as pd

    import dlirl.sim as sim
    import dlirl.sim.drives as drives
    import dlirl.sim.probes as probes
    from dlirl.train.dlirl import CLOSED_LOOP_SCALE_STEPS, closed_loop_lane_change_scale

    model = DlirlModel(source_split[0].schema, DlirlConfig(encoder="small"))
    seen: list[tuple[float, int]] = []

    def fake_simulate(policy, dataset, *, seed, **kw):  # type: ignore[no-untyped-def]
        seen.append((policy.lane_change_scale, seed))
        return policy.lane_change_scale

    monkeypatch.setattr(sim, "simulate", fake_simulate)
    monkeypatch.setattr(drives, "reference_drives", lambda ds, egos, schema: ("log", None))
    monkeypatch.setattr(drives, "drives_table", lambda res: res)
    monkeypatch.setattr(probes, "log_statistics", lambda d: {
        "lane_changes_per_km": 0.4 if isinstance(d, str) else 0.01 / d})
    c, info = closed_loop_lane_change_scale(model, pd.DataFrame(), ["r:1", "r:2"], 0.05, seed=3)
    assert abs(c / 0.025 - 1) < 0.022
    assert len(seen) == CLOSED_LOOP_SCALE_STEPS and {s for _, s in seen} == {3}
    assert info["log_lane_changes_per_km"] == 0.4 and info["egos"] == 2
    assert model.config.lane_change_scale is None
