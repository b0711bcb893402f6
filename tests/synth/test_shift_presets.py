"""The preference-shift presets: germany with one preference changed at a time, and the null
shift (germany with another SUMO seed). Each parses, differs from germany in exactly its
parameter (by exactly its factor) and in nothing else; bad shift files are one line."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from dlirl.errors import ConfigError
from dlirl.synth import list_presets
from dlirl.synth.preset import CulturePreset, load_preset

#: preset -> the factor of each driver parameter it changes (what docs/cultures.md lists)
SHIFTS: dict[str, dict[str, float]] = {
    "germany-speedfactor": {"speedFactor": 0.8},
    "germany-tau": {"tau": 1.6},
    "germany-accel": {"accel": 0.6, "decel": 0.7},
    "germany-lcspeedgain": {"lcSpeedGain": 0.01},
    "germany-null": {},
}


def _differences(a: CulturePreset, b: CulturePreset) -> dict[str, tuple[Any, Any]]:
    """Every (section.key or drivers.TYPE.key) whose value differs between a and b."""
    out: dict[str, tuple[Any, Any]] = {}
    for section in ("road", "demand", "sim", "cars", "trucks"):
        sa, sb = getattr(a, section), getattr(b, section)
        for key in sorted(set(sa) | set(sb)):
            if sa.get(key) != sb.get(key):
                out[f"{section}.{key}"] = (sa.get(key), sb.get(key))
    assert [d.name for d in a.drivers] == [d.name for d in b.drivers]
    for da, db in zip(a.drivers, b.drivers, strict=True):
        if da.share != db.share:
            out[f"drivers.{da.name}.share"] = (da.share, db.share)
        for key in sorted(set(da.params) | set(db.params)):
            if da.params.get(key) != db.params.get(key):
                out[f"drivers.{da.name}.{key}"] = (da.params.get(key), db.params.get(key))
    return out


def test_the_shift_presets_are_built_in() -> None:
    assert set(SHIFTS) <= set(list_presets())


@pytest.mark.parametrize("name", sorted(SHIFTS))
def test_a_shift_differs_from_germany_in_its_parameter_alone(name: str) -> None:
    germany, shifted = load_preset("germany"), load_preset(name)
    assert shifted.name == name and shifted.base == "germany" and shifted.description
    diff = _differences(germany, shifted)
    factors = SHIFTS[name]
    expected = {f"drivers.{d.name}.{key}" for d in germany.drivers for key in factors}
    assert set(diff) == expected
    for where, (before, after) in diff.items():
        assert after == pytest.approx(before * factors[where.rsplit(".", 1)[1]], abs=5e-4)
    assert shifted.seed_offset == (1 if name == "germany-null" else 0)


def test_the_moderate_drivers_values_by_hand() -> None:
    moderate = {p: {d.name: d for d in load_preset(p).drivers}["moderate"].params
                for p in SHIFTS}
    assert moderate["germany-speedfactor"]["speedFactor"] == 0.776  # 0.97 x 0.8
    assert moderate["germany-tau"]["tau"] == 2.4  # 1.5 x 1.6
    assert (moderate["germany-accel"]["accel"], moderate["germany-accel"]["decel"]) == (0.96, 2.1)
    assert moderate["germany-lcspeedgain"]["lcSpeedGain"] == 0.01  # 1.0 x 0.01


def _write(tmp_path: Path, text: str, name: str = "mine.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_a_users_shift_file_runs_like_a_preset(tmp_path: Path) -> None:
    from importlib import resources

    china = resources.files("dlirl.synth").joinpath("presets/china.toml").read_text()
    home = load_preset(_write(tmp_path, china.replace('name = "china"', 'name = "home"'),
                              "home.toml"))
    mine = load_preset(_write(tmp_path, 'base = "home.toml"\n[shift]\ntau = 2.0\n'))
    assert mine.name == "mine" and mine.base == "home"  # its base: a path beside the file
    assert set(_differences(home, mine)) == {f"drivers.{d.name}.tau" for d in home.drivers}
    assert {d.name: d for d in mine.drivers}["moderate"].params["tau"] == 1.8  # 0.9 x 2


@pytest.mark.parametrize(("text", "message"), [
    ('base = "germany"\n[shift]\nspeedfactor = 0.8\n',
     "mine.toml: shift.speedfactor: not a preference parameter (did you mean 'speedFactor'?)"),
    ('base = "germany"\n[shift]\ndelta = 2.0\n',
     "mine.toml: shift.delta: not a preference parameter (known: accel, decel, tau"),
    ('base = "germany"\n[shift]\ntau = -1.0\n', "mine.toml: shift.tau: -1.0 is out of range (0, 10]"),
    ('base = "germany"\n[shift]\ntau = "2"\n', "mine.toml: shift.tau:"),
    ('base = "germany"\nlanes = 4\n', "mine.toml: lanes: unknown key"),
    ('base = "atlantis"\n', "mine.toml: base: unknown culture 'atlantis'"),
    ('base = "germany-tau"\n', "mine.toml: base: 'germany-tau' is itself a shift"),
    ('base = "germany"\nseed_offset = -1\n', "mine.toml: seed_offset:"),
])
def test_bad_shift_files_are_one_line(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_preset(_write(tmp_path, text))
    assert str(err.value).startswith(f"{tmp_path}/{message}"), str(err.value)
    assert "\n" not in str(err.value)


def test_a_shift_file_naming_itself_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="is itself a shift"):
        load_preset(_write(tmp_path, 'base = "mine.toml"\n'))
