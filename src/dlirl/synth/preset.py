"""Culture presets: TOML files that describe a synthetic driving culture for SUMO.

A preset has the sections ``[road]``, ``[demand]``, ``[sim]``, ``[trucks]`` and one
``[drivers.NAME]`` table per driver type (the paper's conservative / moderate / aggressive
styles) with its share of the traffic. Driver parameters use SUMO's own vType attribute names
(IDM ``accel, decel, tau, minGap, delta``; ``speedFactor, speedDev``; SL2015 ``lcCooperative,
lcSpeedGain, lcAssertive, lcKeepRight, lcImpatience``; ``maxSpeedLat``), so a SUMO user reads
them as they are. Built-in presets live in ``dlirl/synth/presets/``; copy one, change it and
pass its path. Every value is checked: a missing, unknown or out-of-range key is a ConfigError
naming the file and the key.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from dlirl.errors import ConfigError

BOTTLENECKS = ("none", "lane_drop", "on_ramp", "slow_zone")

#: (key, lower, upper, lower inclusive, upper inclusive, integer) per section.
_Range = tuple[float, float, bool, bool, bool]
ROAD_KEYS: dict[str, _Range] = {
    "lanes": (1, 8, True, True, True),
    "length": (100.0, 10000.0, True, True, False),
    "lane_width": (2.5, 5.0, True, True, False),
    "speed_limit": (5.0, 70.0, True, True, False),
    "entry_length": (50.0, 5000.0, True, True, False),
    "bottleneck_length": (50.0, 2000.0, True, True, False),
    "ramp_vehicles_per_hour": (0.0, 3000.0, True, True, False),
    "bottleneck_lanes": (1, 7, True, True, True),
    "truck_lanes": (1, 8, True, True, True),
    "bottleneck_speed": (1.0, 70.0, True, True, False),
}
DEMAND_KEYS: dict[str, _Range] = {
    "vehicles_per_hour": (1.0, 20000.0, True, True, False),
    "truck_share": (0.0, 1.0, True, True, False),
}
SIM_KEYS: dict[str, _Range] = {
    "step_length": (0.01, 1.0, True, True, False),
    "lateral_resolution": (0.1, 2.0, True, True, False),
    "warmup": (0.0, 3600.0, True, True, False),
}
DRIVER_KEYS: dict[str, _Range] = {
    "share": (0.0, 1.0, True, True, False),
    "accel": (0.0, 10.0, False, True, False),
    "decel": (0.0, 10.0, False, True, False),
    "tau": (0.0, 10.0, False, True, False),
    "minGap": (0.0, 20.0, True, True, False),
    "delta": (0.0, 10.0, False, True, False),
    "speedFactor": (0.0, 3.0, False, True, False),
    "speedDev": (0.0, 1.0, True, True, False),
    "lcCooperative": (0.0, 1.0, True, True, False),
    "lcSpeedGain": (0.0, 100.0, True, True, False),
    "lcAssertive": (0.0, 100.0, False, True, False),
    "lcKeepRight": (0.0, 100.0, True, True, False),
    "lcImpatience": (-1.0, 1.0, True, True, False),
    "maxSpeedLat": (0.0, 5.0, False, True, False),
}
TRUCK_KEYS: dict[str, _Range] = {
    "length": (3.0, 25.0, True, True, False),
    "width": (1.5, 3.0, True, True, False),
    "accel": (0.0, 10.0, False, True, False),
    "decel": (0.0, 10.0, False, True, False),
    "maxSpeed": (5.0, 70.0, True, True, False),
    "speedFactor": (0.0, 3.0, False, True, False),
    "speedDev": (0.0, 1.0, True, True, False),
}
CAR_KEYS: dict[str, _Range] = {
    "length": (2.0, 10.0, True, True, False),
    "width": (1.2, 2.6, True, True, False),
}
#: Keys that may be left out, with their defaults.
OPTIONAL_DEFAULTS: dict[str, dict[str, Any]] = {
    "road": {"bottleneck": "none", "bottleneck_length": 300.0, "ramp_vehicles_per_hour": 0.0,
             "entry_length": 300.0, "bottleneck_lanes": 1, "truck_lanes": 1,
             "bottleneck_speed": 1.0},
    "sim": {"step_length": 0.1, "lateral_resolution": 0.8, "warmup": 120.0},
    "cars": {"length": 4.6, "width": 1.8},
}


@dataclass(frozen=True)
class DriverType:
    """One driver style: its share of the traffic and its SUMO vType parameters."""

    name: str
    share: float
    params: dict[str, float]  # SUMO attribute name -> value (DRIVER_KEYS without share)


@dataclass(frozen=True)
class CulturePreset:
    """A validated culture preset (see the module docstring for the sections)."""

    name: str
    description: str
    road: dict[str, Any]
    demand: dict[str, float]
    sim: dict[str, float]
    cars: dict[str, float]
    trucks: dict[str, float]
    drivers: tuple[DriverType, ...]
    source: str = ""  # file the preset came from
    raw: dict[str, Any] = field(default_factory=dict, repr=False)


def _presets_dir() -> Any:
    return resources.files("dlirl.synth").joinpath("presets")


def list_presets() -> list[str]:
    """Names of the built-in presets (the TOML files shipped in dlirl/synth/presets)."""
    return sorted(p.name.removesuffix(".toml") for p in _presets_dir().iterdir()
                  if p.name.endswith(".toml"))


def load_preset(name_or_path: str | Path) -> CulturePreset:
    """A built-in preset by name (``germany``) or a preset TOML file by path, validated."""
    text_name = str(name_or_path)
    path = Path(name_or_path)
    if text_name in list_presets():
        res = _presets_dir().joinpath(f"{text_name}.toml")
        text, source, default_name = res.read_text(encoding="utf-8"), f"{text_name}.toml", text_name
    elif path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ConfigError(f"{path}: no such preset file")
        text, source, default_name = path.read_text(encoding="utf-8"), str(path), path.stem
    else:
        raise ConfigError(f"unknown culture {text_name!r}: not a built-in preset "
                          f"({', '.join(list_presets())}) nor a .toml file")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML ({exc})") from None
    return parse_preset(data, source=source, default_name=default_name)


def _check_table(table: Any, section: str, keys: dict[str, _Range], source: str,
                 *, extra: tuple[str, ...] = ()) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: missing section [{section}]")
    defaults = OPTIONAL_DEFAULTS.get(section.split(".")[0], {})
    unknown = sorted(set(table) - set(keys) - set(extra))
    if unknown:
        raise ConfigError(f"{source}: unknown key {section}.{unknown[0]} (known: "
                          f"{', '.join(sorted(keys))})")
    out: dict[str, Any] = {}
    for key, (lo, hi, lo_inc, hi_inc, integer) in keys.items():
        if key not in table:
            if key in defaults:
                out[key] = defaults[key]
                continue
            raise ConfigError(f"{source}: missing key {section}.{key}")
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, int | float) or (
                integer and not isinstance(value, int)) or not math.isfinite(value):
            kind = "an integer" if integer else "a number"
            raise ConfigError(f"{source}: {section}.{key} must be {kind}, got {value!r}")
        ok = (value >= lo if lo_inc else value > lo) and (value <= hi if hi_inc else value < hi)
        if not ok:
            interval = f"{'[' if lo_inc else '('}{lo:g}, {hi:g}{']' if hi_inc else ')'}"
            raise ConfigError(f"{source}: {section}.{key} = {value!r} is out of range {interval}")
        out[key] = int(value) if integer else float(value)
    return out


def parse_preset(data: dict[str, Any], *, source: str = "preset",
                 default_name: str = "custom") -> CulturePreset:
    """Validate a parsed preset TOML (a dict) into a CulturePreset; ConfigError names the key."""
    allowed = {"name", "description", "road", "demand", "sim", "cars", "trucks", "drivers"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ConfigError(f"{source}: unknown key {unknown[0]} (sections: road, demand, sim, "
                          "cars, trucks, drivers)")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name or not name.replace("-", "").replace("_", "").isalnum():
        raise ConfigError(f"{source}: name must be a word of letters, digits, - or _, got {name!r}")
    road = _check_table(data.get("road"), "road", ROAD_KEYS, source, extra=("bottleneck",))
    bottleneck = data["road"].get("bottleneck", "none")
    if bottleneck not in BOTTLENECKS:
        raise ConfigError(f"{source}: road.bottleneck must be one of {', '.join(BOTTLENECKS)}, "
                          f"got {bottleneck!r}")
    road["bottleneck"] = bottleneck
    lanes = road["lanes"]
    if bottleneck == "lane_drop" and lanes < 2:
        raise ConfigError(f"{source}: road.lanes must be >= 2 for a lane_drop bottleneck")
    raw_road = data["road"]
    road["bottleneck_lanes"] = raw_road.get("bottleneck_lanes", max(lanes - 1, 1))
    if bottleneck == "lane_drop" and road["bottleneck_lanes"] >= lanes:
        raise ConfigError(f"{source}: road.bottleneck_lanes = {road['bottleneck_lanes']} must be "
                          f"below road.lanes = {lanes} for a lane_drop")
    road["truck_lanes"] = raw_road.get("truck_lanes", lanes)
    road["bottleneck_speed"] = float(raw_road.get("bottleneck_speed", road["speed_limit"]))
    if road["truck_lanes"] > lanes:
        raise ConfigError(f"{source}: road.truck_lanes = {road['truck_lanes']} is more than "
                          f"road.lanes = {lanes}")
    demand = _check_table(data.get("demand"), "demand", DEMAND_KEYS, source)
    sim = _check_table(data.get("sim", {}), "sim", SIM_KEYS, source)
    cars = _check_table(data.get("cars", {}), "cars", CAR_KEYS, source)
    trucks = _check_table(data.get("trucks"), "trucks", TRUCK_KEYS, source)
    drivers_raw = data.get("drivers")
    if not isinstance(drivers_raw, dict) or not drivers_raw:
        raise ConfigError(f"{source}: missing section [drivers.NAME] (at least one driver type)")
    drivers = []
    for dname in drivers_raw:
        params = _check_table(drivers_raw[dname], f"drivers.{dname}", DRIVER_KEYS, source)
        share = params.pop("share")
        drivers.append(DriverType(name=dname, share=share, params=params))
    total = sum(d.share for d in drivers)
    if abs(total - 1.0) > 1e-6:
        raise ConfigError(f"{source}: drivers.*.share must sum to 1, got {total:g}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ConfigError(f"{source}: description must be a string")
    return CulturePreset(name=name, description=description, road=road, demand=demand, sim=sim,
                         cars=cars, trucks=trucks, drivers=tuple(drivers), source=source, raw=data)


#: Driver parameters that are preferences (what a driver wants, not what the vehicle can do):
#: the keys shift_preferences may scale.
PREFERENCE_KEYS = ("accel", "decel", "tau", "minGap", "speedFactor", "lcCooperative",
                   "lcSpeedGain", "lcAssertive", "lcKeepRight")


def shift_preferences(preset: CulturePreset, factors: dict[str, float], name: str) -> CulturePreset:
    """The same road, traffic and vehicles with every driver type's preference parameters
    multiplied by ``factors`` (for example ``{"tau": 1.5}``: longer desired headways), rounded to
    3 decimals and checked like a preset file. Trucks keep their [trucks] overrides.

    Such a pair of cultures differs only in preference: the test case of w-only recalibration.
    """
    unknown = sorted(set(factors) - set(PREFERENCE_KEYS))
    if unknown:
        raise ConfigError(f"{name}: {unknown[0]} is not a preference parameter "
                          f"(known: {', '.join(PREFERENCE_KEYS)})")
    data = dict(preset.raw, name=name)
    data["drivers"] = {d: {k: round(v * factors[k], 3) if k in factors else v
                           for k, v in table.items()}
                       for d, table in preset.raw["drivers"].items()}
    return parse_preset(data, source=f"{preset.source} ({name})", default_name=name)
