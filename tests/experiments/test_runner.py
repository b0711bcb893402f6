"""dlirl.experiments.runner's cache keys: a culture is cached by what it is, not by its name."""

from __future__ import annotations

from pathlib import Path

from dlirl.experiments.config import CultureSpec
from dlirl.experiments.runner import culture_key

SHIFT = 'name = "calm"\nbase = "germany"\n\n[shift]\ntau = {tau}\n'


def test_an_edited_preset_file_is_another_culture(tmp_path: Path) -> None:
    preset = tmp_path / "calm.toml"
    preset.write_text(SHIFT.format(tau=1.6))
    spec = CultureSpec.model_validate({"preset": str(preset), "minutes": 1.0})
    first = culture_key(spec)
    preset.write_text(SHIFT.format(tau=1.6) + "# a comment changes nothing\n")
    assert culture_key(spec) == first  # the same preset: the cached dataset serves
    preset.write_text(SHIFT.format(tau=1.2))
    assert culture_key(spec) != first  # another preset under the same path and name
