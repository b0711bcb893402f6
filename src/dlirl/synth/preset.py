"""Culture presets: TOML files that describe a synthetic driving culture for SUMO.

A preset has the sections ``[road]``, ``[demand]``, ``[sim]``, ``[trucks]`` and one
``[drivers.NAME]`` table per driver type (the paper's conservative / moderate / aggressive
styles) with its share of the traffic. Driver parameters use SUMO's own vType attribute names
(IDM ``accel, decel, tau, minGap, delta``; ``speedFactor, speedDev``; SL2015 ``lcCooperative,
lcSpeedGain, lcAssertive, lcKeepRight, lcImpatience``; ``maxSpeedLat``), so a SUMO user reads
them as they are. Built-in presets live in ``dlirl/synth/presets/``; copy one, change it and
pass its path. Every value is checked (``dlirl.validation``): a missing, unknown, mistyped or
out-of-range key is one ConfigError line naming the file and the key.

A *shift* file names a ``base`` preset and multiplies its drivers' preference parameters by the
factors of its ``[shift]`` table (``shift_preferences``); ``seed_offset`` (in either kind of
file) is added to SUMO's seed, so that the null shift ``germany-null`` is germany drawn anew
with the same ``--seed``. The built-in shifts of germany change one preference each
(docs/cultures.md, "Preference shifts").
"""

from __future__ import annotations

import difflib
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    Field,
    StrictFloat,
    StrictInt,
    StrictStr,
    create_model,
    model_validator,
)

from dlirl.errors import ConfigError
from dlirl.names import check_name
from dlirl.validation import Table, key_error, validate

Bottleneck = Literal["none", "lane_drop", "on_ramp", "slow_zone"]
BOTTLENECKS: tuple[Bottleneck, ...] = ("none", "lane_drop", "on_ramp", "slow_zone")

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
    "road": {"bottleneck_length": 300.0, "ramp_vehicles_per_hour": 0.0, "entry_length": 300.0,
             # None: follows other keys (lanes - 1, lanes, speed_limit)
             "bottleneck_lanes": None, "truck_lanes": None, "bottleneck_speed": None},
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
    seed_offset: int = 0  # added to SUMO's seed: another draw of the same culture
    base: str | None = None  # the preset a shift file shifts (None: a full preset)


def _presets_dir() -> Any:
    return resources.files("dlirl.synth").joinpath("presets")


def list_presets() -> list[str]:
    """Names of the built-in presets (the TOML files shipped in dlirl/synth/presets)."""
    return sorted(p.name.removesuffix(".toml") for p in _presets_dir().iterdir()
                  if p.name.endswith(".toml"))


def load_preset(name_or_path: str | Path) -> CulturePreset:
    """A built-in preset by name (``germany``) or a preset TOML file by path, validated; a
    shift file (one with a ``base`` key) is resolved against its base."""
    data, source, default_name, folder = _read_preset(name_or_path)
    if "base" in data:
        return _parse_shift(data, source=source, default_name=default_name, folder=folder)
    return parse_preset(data, source=source, default_name=default_name)


def _read_preset(name_or_path: str | Path) -> tuple[dict[str, Any], str, str, Path | None]:
    """The parsed TOML of a preset, its source label, its default name and its folder (None
    for a built-in: a built-in shift's base is a built-in)."""
    text_name = str(name_or_path)
    path = Path(name_or_path)
    folder: Path | None = None
    if text_name in list_presets():
        res = _presets_dir().joinpath(f"{text_name}.toml")
        text, source, default_name = res.read_text(encoding="utf-8"), f"{text_name}.toml", text_name
    elif path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ConfigError(f"{path}: no such preset file")
        text, source, default_name = path.read_text(encoding="utf-8"), str(path), path.stem
        folder = path.parent
    else:
        raise ConfigError(f"unknown culture {text_name!r}: not a built-in preset "
                          f"({', '.join(list_presets())}) nor a .toml file")
    try:
        return tomllib.loads(text), source, default_name, folder
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML ({exc})") from None


def _in_range(lo: float, hi: float, lo_inc: bool, hi_inc: bool) -> Callable[[float], float]:
    interval = f"{'[' if lo_inc else '('}{lo:g}, {hi:g}{']' if hi_inc else ')'}"

    def check(value: float) -> float:
        if not ((value >= lo if lo_inc else value > lo) and (value <= hi if hi_inc else value < hi)):
            raise ValueError(f"{value!r} is out of range {interval}")
        return value

    return check


def _section(section: str, keys: dict[str, _Range], base: type[Table] = Table) -> type[Table]:
    """The model of one section: a strict number per key of ``keys``, within its range."""
    defaults = OPTIONAL_DEFAULTS.get(section, {})
    fields: dict[str, Any] = {}
    for key, (lo, hi, lo_inc, hi_inc, integer) in keys.items():
        kind: Any = Annotated[StrictInt if integer else StrictFloat,
                              AfterValidator(_in_range(lo, hi, lo_inc, hi_inc))]
        fields[key] = (kind, defaults[key] if key in defaults else ...)
    return create_model(f"Preset_{section}", __base__=base, **fields)


class _RoadChecks(Table):
    """The checks of [road] that tie keys together, and the defaults that follow other keys."""

    bottleneck: Bottleneck = "none"

    @model_validator(mode="after")
    def _lanes(self) -> _RoadChecks:
        r = self.model_dump()
        lanes = r["lanes"]
        fill = {k: v for k, v in {"bottleneck_lanes": max(lanes - 1, 1), "truck_lanes": lanes,
                                  "bottleneck_speed": r["speed_limit"]}.items()
                if k not in self.model_fields_set}
        r.update(fill)
        if r["bottleneck"] == "lane_drop" and lanes < 2:
            raise key_error("lanes", f"{lanes} is too few for a lane_drop bottleneck (at least 2)")
        if r["bottleneck"] == "lane_drop" and r["bottleneck_lanes"] >= lanes:
            raise key_error("bottleneck_lanes", f"{r['bottleneck_lanes']} must be below road.lanes "
                                                f"= {lanes} for a lane_drop")
        if r["truck_lanes"] > lanes:
            raise key_error("truck_lanes", f"{r['truck_lanes']} is more than road.lanes = {lanes}")
        return self.model_copy(update=fill)


def _driver_name(name: str) -> str:
    return check_name(name, "driver type", ValueError)  # becomes a SUMO vType id


class _SharesSumToOne(Table):
    @model_validator(mode="after")
    def _shares(self) -> _SharesSumToOne:
        total = sum(d.share for d in getattr(self, "drivers").values())  # noqa: B009
        if abs(total - 1.0) > 1e-6:
            raise key_error("drivers.*.share", f"must sum to 1, got {total:g}")
        return self


_Sim = _section("sim", SIM_KEYS)
_Cars = _section("cars", CAR_KEYS)
_Driver = _section("drivers", DRIVER_KEYS)
_DriverName = Annotated[StrictStr, AfterValidator(_driver_name)]
#: A preset file: the sections and their keys come from the range tables above.
_SeedOffset = Annotated[StrictInt, Field(ge=0, lt=2**31)]
_PresetFile = create_model(
    "PresetFile", __base__=_SharesSumToOne,
    name=(StrictStr | None, None),
    description=(StrictStr, ""),
    seed_offset=(_SeedOffset, 0),
    road=(_section("road", ROAD_KEYS, _RoadChecks), Field(description="a [road] table")),
    demand=(_section("demand", DEMAND_KEYS), Field(description="a [demand] table")),
    sim=(_Sim, _Sim.model_validate({})),
    cars=(_Cars, _Cars.model_validate({})),
    trucks=(_section("trucks", TRUCK_KEYS), Field(description="a [trucks] table")),
    drivers=(dict[_DriverName, _Driver],  # type: ignore[valid-type]  # a model made at run time
             Field(min_length=1, description="[drivers.NAME] tables, at least one driver type")),
)


def parse_preset(data: dict[str, Any], *, source: str = "preset",
                 default_name: str = "custom") -> CulturePreset:
    """Validate a parsed preset TOML (a dict) into a CulturePreset; ConfigError names the file
    and the key. The name (the ``name`` key, else ``default_name``: the file's) becomes the
    culture label and the recording id, so it must be a safe name (``dlirl.names``)."""
    d = validate(_PresetFile, data, where=source).model_dump()
    name = check_name(d["name"] if d["name"] is not None else default_name,
                      f"{source}: name: preset name" if d["name"] is not None
                      else f"{source}: name: the preset name taken from the file name")
    drivers = tuple(DriverType(name=k, share=v.pop("share"), params=v)
                    for k, v in d["drivers"].items())
    return CulturePreset(name=name, description=d["description"], road=d["road"],
                         demand=d["demand"], sim=d["sim"], cars=d["cars"], trucks=d["trucks"],
                         drivers=drivers, source=source, raw=data, seed_offset=d["seed_offset"])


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


_Factor = Annotated[StrictFloat, AfterValidator(_in_range(0.0, 10.0, False, True))]


class _ShiftFile(Table):
    """A shift file: a base preset and the factors of its drivers' preference parameters."""

    name: StrictStr | None = None
    description: StrictStr = ""
    base: StrictStr = Field(description="the preset this file shifts: a built-in name or a "
                                        "path relative to this file")
    shift: dict[StrictStr, _Factor] = Field(default_factory=dict)
    seed_offset: _SeedOffset = 0

    @model_validator(mode="after")
    def _preferences(self) -> _ShiftFile:
        for key in self.shift:
            if key not in PREFERENCE_KEYS:
                close = difflib.get_close_matches(key, PREFERENCE_KEYS, n=1, cutoff=0.8)
                hint = f"did you mean {close[0]!r}?" if close else f"known: {', '.join(PREFERENCE_KEYS)}"
                raise key_error(f"shift.{key}", f"not a preference parameter ({hint})")
        return self


def _parse_shift(data: dict[str, Any], *, source: str, default_name: str,
                 folder: Path | None) -> CulturePreset:
    """A shift file's preset: its base with the [shift] factors applied (shift_preferences);
    ``base`` is the base preset's name."""
    d = validate(_ShiftFile, data, where=source)
    name = check_name(d.name if d.name is not None else default_name, f"{source}: name: preset name")
    base_ref = d.base
    if base_ref not in list_presets() and folder is not None and (folder / base_ref).exists():
        base_ref = str(folder / base_ref)
    try:
        base_data, base_source, base_name, _ = _read_preset(base_ref)
    except ConfigError as exc:
        raise ConfigError(f"{source}: base: {exc}") from None
    if "base" in base_data:  # one level only: no chains, no cycles
        raise ConfigError(f"{source}: base: {d.base!r} is itself a shift; name a full preset")
    base = parse_preset(base_data, source=base_source, default_name=base_name)
    shifted = shift_preferences(base, d.shift, name)
    raw = dict(shifted.raw, description=d.description, seed_offset=d.seed_offset)
    return replace(shifted, description=d.description, source=source, raw=raw,
                   seed_offset=d.seed_offset, base=base.name)
