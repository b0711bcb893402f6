"""Named feature schemas: what each holds, lookup by name, saving and removing columns."""

from __future__ import annotations

import numpy as np
import pytest

from dlirl.errors import SchemaError
from dlirl.features.schema import (
    KNOWN_COLUMNS,
    LANE_STATE,
    PAPER_STATE,
    PREV_ACTION_COLUMNS,
    SCHEMA_NAMES,
    FeatureSchema,
)


def test_paper_is_the_default_and_the_others_are_as_documented() -> None:
    assert FeatureSchema.named("paper") == FeatureSchema()
    assert FeatureSchema().columns == PAPER_STATE + LANE_STATE
    assert FeatureSchema.named("car-following").columns == (
        "vx", "ax_prev", "gap_front", "rel_speed_front", "vx_front", "ax_front",
        "headway_front", "front_valid")
    driving = FeatureSchema.named("driving").columns
    assert driving[:15] == PAPER_STATE + LANE_STATE
    # 6 longitudinal directions x (gap, rel speed, valid) + 3 leaders x (vx, ax, headway)
    assert len(driving) == 15 + 6 * 3 + 3 * 3
    assert "headway_left_front" in driving and "headway_back" not in driving
    assert not any("alongside" in c and not c.startswith("ttc_") for c in driving)
    for name in SCHEMA_NAMES:
        assert set(FeatureSchema.named(name).columns) <= KNOWN_COLUMNS
        assert FeatureSchema.named(name).name == name


def test_unknown_name_is_one_line_naming_the_choices() -> None:
    with pytest.raises(SchemaError, match=r"unknown feature schema 'drving'.*paper, driving, "
                       r"car-following"):
        FeatureSchema.named("drving")


def test_a_named_schema_is_saved_by_its_columns() -> None:
    s = FeatureSchema.named("car-following", decision_rate_hz=10.0)
    back = FeatureSchema.from_json(s.to_json())
    assert back == s and back.name == "car-following" and back.dt == pytest.approx(0.1)


def test_without_removes_the_previous_action_only() -> None:
    s = FeatureSchema.named("car-following").without(*PREV_ACTION_COLUMNS)
    assert s.columns == ("vx", "gap_front", "rel_speed_front", "vx_front", "ax_front",
                         "headway_front", "front_valid")
    assert s.name is None
    with pytest.raises(SchemaError, match="columns"):
        FeatureSchema.named("car-following").check_compatible(s)


def test_features_cli_writes_the_chosen_schema(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    import json

    from dlirl.cli import main
    from dlirl.features.samples import Samples
    from dlirl.testing.features import constant_accel_track, make_dataset

    # two cars in lane 1, the follower 40 m behind (bumper gap 36 m), both at 20 m/s
    tracks = {1: constant_accel_track(60, x0=40.0, v0=20.0, a=0.0, lane=1),
              2: constant_accel_track(60, x0=0.0, v0=20.0, a=0.0, lane=1)}
    ds = str(make_dataset(tracks).write(tmp_path / "ds"))
    out = tmp_path / "feat"
    assert main(["features", ds, "-o", str(out), "--schema", "car-following", "--test", "0",
                 "--val", "0", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["schema"]["name"] == "car-following"
    s = Samples.load(out / "train")
    cf = FeatureSchema.named("car-following")
    assert s.schema == cf
    follower = s.states[s.track_id == 2][:, -1]
    assert np.allclose(follower[:, cf.index("gap_front")], 36.0, atol=0.05)
    assert np.allclose(follower[:, cf.index("headway_front")], 36.0 / 20.0, atol=0.01)
    assert np.all(follower[:, cf.index("front_valid")] == 1.0)
    assert np.all(s.states[s.track_id == 1][:, -1, cf.index("front_valid")] == 0.0)
    assert main(["features", ds, "-o", str(tmp_path / "x"), "--schema", "driving",
                 "--no-lane-state"]) == 2
    assert "--no-lane-state applies to --schema paper only" in capsys.readouterr().err
    assert main(["features", ds, "-o", str(tmp_path / "x"), "--schema", "nope"]) == 2
    assert "invalid choice: 'nope'" in capsys.readouterr().err
