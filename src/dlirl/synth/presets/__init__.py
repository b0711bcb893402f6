"""The built-in culture presets (TOML files in this folder); see dlirl.synth.preset."""

from dlirl.synth.preset import list_presets, load_preset

__all__ = ["list_presets", "load_preset"]
