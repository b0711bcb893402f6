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
    model_validator,
)

from dlirl.errors import ConfigError
from dlirl.names import check_name
from dlirl.validation import Table, key_error, validate

Bottleneck = Literal["none", "lane_drop", "on_ramp", "slow_zone"]
BOTTLENECKS: tuple[Bottleneck, ...] = ("none", "lane_drop", "on_ramp", "slow_zone")


@dataclass(frozen=True)
class DriverType:
    """One driver style: its share of the traffic and its SUMO vType parameters."""

    name: str
    share: float
    params: dict[str, float]  # SUMO attribute name -> value (Driver's keys without share)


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


def _in(lo: float, hi: float, *, open_lo: bool = False, open_hi: bool = False) -> Any:
    """The check of a number in [lo, hi] (``open_lo``/``open_hi``: that end excluded), as
    ``Annotated`` metadata; its error is ``1.5 is out of range (0, 10]``."""
    interval = f"{'(' if open_lo else '['}{lo:g}, {hi:g}{')' if open_hi else ']'}"

    def check(value: float) -> float:
        if not ((value > lo if open_lo else value >= lo) and (value < hi if open_hi else value <= hi)):
            raise ValueError(f"{value!r} is out of range {interval}")
        return value

    return AfterValidator(check)


# One model per section, its keys SUMO's attribute names where SUMO has them; the field order
# is the order of the attributes written. Lane counts are integers, every other key a number
# (an integer stands for one: dlirl.validation).
_Num = StrictFloat
_Accel = Annotated[_Num, _in(0.0, 10.0, open_lo=True)]  # m/s², also tau (s) and delta
_SpeedFactor = Annotated[_Num, _in(0.0, 3.0, open_lo=True)]
_Share = Annotated[_Num, _in(0.0, 1.0)]  # also speedDev, lcCooperative


class Road(Table):
    """[road]: the straight highway, its bottleneck and the keys that follow other keys."""

    bottleneck: Bottleneck = "none"
    lanes: Annotated[StrictInt, _in(1, 8)]
    length: Annotated[_Num, _in(100.0, 10000.0)]
    lane_width: Annotated[_Num, _in(2.5, 5.0)]
    speed_limit: Annotated[_Num, _in(5.0, 70.0)]
    entry_length: Annotated[_Num, _in(50.0, 5000.0)] = 300.0
    bottleneck_length: Annotated[_Num, _in(50.0, 2000.0)] = 300.0
    ramp_vehicles_per_hour: Annotated[_Num, _in(0.0, 3000.0)] = 0.0
    # None: follow other keys (lanes - 1, lanes, speed_limit; _follow)
    bottleneck_lanes: Annotated[StrictInt, _in(1, 7)] | None = None
    truck_lanes: Annotated[StrictInt, _in(1, 8)] | None = None
    bottleneck_speed: Annotated[_Num, _in(1.0, 70.0)] | None = None

    @model_validator(mode="after")
    def _follow(self) -> Road:
        lanes = self.lanes
        fill = {k: v for k, v in {"bottleneck_lanes": max(lanes - 1, 1), "truck_lanes": lanes,
                                  "bottleneck_speed": self.speed_limit}.items()
                if k not in self.model_fields_set}
        r = {**self.model_dump(), **fill}
        if r["bottleneck"] == "lane_drop" and lanes < 2:
            raise key_error("lanes", f"{lanes} is too few for a lane_drop bottleneck (at least 2)")
        if r["bottleneck"] == "lane_drop" and r["bottleneck_lanes"] >= lanes:
            raise key_error("bottleneck_lanes", f"{r['bottleneck_lanes']} must be below road.lanes "
                                                f"= {lanes} for a lane_drop")
        if r["truck_lanes"] > lanes:
            raise key_error("truck_lanes", f"{r['truck_lanes']} is more than road.lanes = {lanes}")
        return self.model_copy(update=fill)


class Demand(Table):
    """[demand]: the traffic entering the road."""

    vehicles_per_hour: Annotated[_Num, _in(1.0, 20000.0)]
    truck_share: _Share


class Sim(Table):
    """[sim]: SUMO's step, lateral resolution and the warm-up left out of the data (s)."""

    step_length: Annotated[_Num, _in(0.01, 1.0)] = 0.1
    lateral_resolution: Annotated[_Num, _in(0.1, 2.0)] = 0.8
    warmup: Annotated[_Num, _in(0.0, 3600.0)] = 120.0


class Cars(Table):
    """[cars]: the size of every car (m)."""

    length: Annotated[_Num, _in(2.0, 10.0)] = 4.6
    width: Annotated[_Num, _in(1.2, 2.6)] = 1.8


class Trucks(Table):
    """[trucks]: the trucks' size and the vType attributes they override."""

    length: Annotated[_Num, _in(3.0, 25.0)]
    width: Annotated[_Num, _in(1.5, 3.0)]
    accel: _Accel
    decel: _Accel
    maxSpeed: Annotated[_Num, _in(5.0, 70.0)]
    speedFactor: _SpeedFactor
    speedDev: _Share


class Driver(Table):
    """[drivers.NAME]: a driver type's share of the traffic and its SUMO vType attributes."""

    share: _Share
    accel: _Accel
    decel: _Accel
    tau: _Accel
    minGap: Annotated[_Num, _in(0.0, 20.0)]
    delta: _Accel
    speedFactor: _SpeedFactor
    speedDev: _Share
    lcCooperative: _Share
    lcSpeedGain: Annotated[_Num, _in(0.0, 100.0)]
    lcAssertive: Annotated[_Num, _in(0.0, 100.0, open_lo=True)]
    lcKeepRight: Annotated[_Num, _in(0.0, 100.0)]
    lcImpatience: Annotated[_Num, _in(-1.0, 1.0)]
    maxSpeedLat: Annotated[_Num, _in(0.0, 5.0, open_lo=True)]


def _driver_name(name: str) -> str:
    return check_name(name, "driver type", ValueError)  # becomes a SUMO vType id


_SeedOffset = Annotated[StrictInt, Field(ge=0, lt=2**31)]


class PresetFile(Table):
    """A preset file (the module docstring has its sections)."""

    name: StrictStr | None = None
    description: StrictStr = ""
    seed_offset: _SeedOffset = 0
    road: Road = Field(description="a [road] table")
    demand: Demand = Field(description="a [demand] table")
    sim: Sim = Sim()
    cars: Cars = Cars()
    trucks: Trucks = Field(description="a [trucks] table")
    drivers: dict[Annotated[StrictStr, AfterValidator(_driver_name)], Driver] = Field(
        min_length=1, description="[drivers.NAME] tables, at least one driver type")

    @model_validator(mode="after")
    def _shares(self) -> PresetFile:
        total = sum(d.share for d in self.drivers.values())
        if abs(total - 1.0) > 1e-6:
            raise key_error("drivers.*.share", f"must sum to 1, got {total:g}")
        return self


def parse_preset(data: dict[str, Any], *, source: str = "preset",
                 default_name: str = "custom") -> CulturePreset:
    """Validate a parsed preset TOML (a dict) into a CulturePreset; ConfigError names the file
    and the key. The name (the ``name`` key, else ``default_name``: the file's) becomes the
    culture label and the recording id, so it must be a safe name (``dlirl.names``)."""
    d = validate(PresetFile, data, where=source).model_dump()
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


_Factor = Annotated[StrictFloat, _in(0.0, 10.0, open_lo=True)]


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
