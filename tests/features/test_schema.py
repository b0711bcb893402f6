"""Named feature schemas: what each holds, lookup by name, saving and removing columns."""

from __future__ import annotations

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
