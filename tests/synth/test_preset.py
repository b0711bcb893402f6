"""Culture preset files validated as data (no SUMO run): strict types, unknown keys with the
nearest name, ranges, the keys that follow other keys, and names that become paths."""

from __future__ import annotations

import copy
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import pytest

from dlirl.errors import ConfigError
from dlirl.synth.preset import load_preset, parse_preset


def _germany() -> dict[str, Any]:
    text = resources.files("dlirl.synth").joinpath("presets/germany.toml").read_text()
    return tomllib.loads(text)


def _with(path: tuple[str, ...], value: Any = None, *, delete: bool = False) -> dict[str, Any]:
    doc = copy.deepcopy(_germany())
    node = doc
    for key in path[:-1]:
        node = node[key]
    if delete:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return doc


def test_built_in_presets_keep_their_values() -> None:
    germany, china, usa = load_preset("germany"), load_preset("china"), load_preset("usa")
    assert germany.road["lanes"] == 3 and isinstance(germany.road["lanes"], int)
    assert germany.road["truck_lanes"] == 2  # given in the file
    assert china.road["bottleneck"] == "lane_drop" and china.road["bottleneck_lanes"] == 2
    assert china.road["truck_lanes"] == 3  # not given: every lane
    assert china.road["bottleneck_speed"] == 22.2  # not given: the speed limit
    assert usa.road["bottleneck_speed"] == 5.0
    assert china.sim == {"step_length": 0.1, "lateral_resolution": 0.8, "warmup": 180.0}
    moderate = china.drivers[1]
    assert (moderate.name, moderate.share, moderate.params["tau"]) == ("moderate", 0.45, 0.9)
    assert "share" not in moderate.params and len(moderate.params) == 13


def test_left_out_optional_keys_take_their_defaults() -> None:
    doc = _with(("sim",), delete=True)
    del doc["cars"], doc["road"]["truck_lanes"], doc["road"]["entry_length"]
    p = parse_preset(doc)
    assert p.sim == {"step_length": 0.1, "lateral_resolution": 0.8, "warmup": 120.0}
    assert p.cars == {"length": 4.6, "width": 1.8}
    assert p.road["truck_lanes"] == 3 and p.road["entry_length"] == 300.0


@pytest.mark.parametrize(("path", "value", "message"), [
    (("road", "lanes"), 3.0, "road.lanes: must be an integer, got 3.0"),
    (("road", "lanes"), True, "road.lanes: must be an integer, got True"),
    (("demand", "truck_share"), "0.1", "demand.truck_share: must be a number, got '0.1'"),
    (("road", "length"), float("inf"), "road.length: must be a finite number, got inf"),
    (("drivers", "moderate", "tau"), float("nan"),
     "drivers.moderate.tau: must be a finite number, got nan"),
    (("road", "bottleneck"), "wall",
     "road.bottleneck: must be 'none', 'lane_drop', 'on_ramp' or 'slow_zone', got 'wall'"),
    (("description",), 3, "description: must be a string, got 3"),
    (("sim",), "fast", "sim: must be a table, got 'fast'"),
    (("road", "lane_width"), 5.5, "road.lane_width: 5.5 is out of range [2.5, 5]"),
    (("drivers", "moderate", "accel"), 0, "drivers.moderate.accel: 0.0 is out of range (0, 10]"),
    (("road", "laness"), 3, "road.laness: unknown key (did you mean 'lanes'?)"),
    (("trucks", "maxspeed"), 20.0, "trucks.maxspeed: unknown key (did you mean 'maxSpeed'?)"),
    (("demnd",), {}, "demnd: unknown key (did you mean 'demand'?)"),
    (("road", "truck_lanes"), 4, "road.truck_lanes: 4 is more than road.lanes = 3"),
    (("drivers",), {}, "drivers: must not be empty, got {}"),
])
def test_bad_values_are_one_line_naming_file_and_key(path: tuple[str, ...], value: Any,
                                                     message: str) -> None:
    doc = _with(path, value)
    with pytest.raises(ConfigError) as exc:
        parse_preset(doc, source="mine.toml")
    assert str(exc.value) == f"mine.toml: {message}"


def test_lane_drop_needs_fewer_bottleneck_lanes() -> None:
    doc = _with(("road", "bottleneck"), "lane_drop")
    assert parse_preset(doc).road["bottleneck_lanes"] == 2  # 3 lanes narrow to 2: fine
    doc["road"]["bottleneck_lanes"] = 3
    with pytest.raises(ConfigError, match=r"^p: road\.bottleneck_lanes: 3 must be below road\."
                                          r"lanes = 3 for a lane_drop$"):
        parse_preset(doc, source="p")
    doc["road"]["lanes"], doc["road"]["truck_lanes"] = 1, 1
    with pytest.raises(ConfigError, match=r"^p: road\.lanes: 1 is too few for a lane_drop"):
        parse_preset(doc, source="p")


def test_missing_sections_say_what_they_are() -> None:
    with pytest.raises(ConfigError, match=r"^p: road: missing \(a \[road\] table\)$"):
        parse_preset(_with(("road",), delete=True), source="p")
    with pytest.raises(ConfigError, match=r"^p: drivers\.moderate\.tau: missing$"):
        parse_preset(_with(("drivers", "moderate", "tau"), delete=True), source="p")


@pytest.mark.parametrize("name", ["../../ESC", "/abs/dir/X", "..", "a b", ""])
def test_preset_names_become_paths_so_they_must_be_safe(name: str) -> None:
    with pytest.raises(ConfigError, match=r"^p: name: preset name .* is not a safe name"):
        parse_preset(_with(("name",), name), source="p")


def test_a_name_taken_from_the_file_name_is_checked(tmp_path: Path) -> None:
    doc = _with(("name",), delete=True)
    text = resources.files("dlirl.synth").joinpath("presets/germany.toml").read_text()
    ok = tmp_path / "my-culture.toml"
    ok.write_text(text.replace('name = "germany"\n', ""))
    assert load_preset(ok).name == "my-culture"
    bad = tmp_path / "my culture.toml"
    bad.write_text(ok.read_text())
    with pytest.raises(ConfigError, match=r"my culture\.toml: name: the preset name taken from "
                                          r"the file name 'my culture' is not a safe name"):
        load_preset(bad)
    assert parse_preset(doc, default_name="fine").name == "fine"


def test_driver_type_names_must_be_safe() -> None:
    doc = _germany()
    doc["drivers"]["mo derate"] = doc["drivers"].pop("moderate")
    with pytest.raises(ConfigError, match=r"^p: drivers\.'mo derate': driver type 'mo derate' "
                                          r"is not a safe name"):
        parse_preset(doc, source="p")
