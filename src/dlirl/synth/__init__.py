"""Synthetic driving cultures made with SUMO (IDM car following, SL2015 sublane lane changes).

``synthesize(culture, minutes, seed)`` returns a canonical Dataset; ``load_preset`` and
``list_presets`` give the culture presets (TOML files in ``dlirl/synth/presets``).
"""

from dlirl.synth.build import synthesize
from dlirl.synth.preset import CulturePreset, DriverType, list_presets, load_preset

__all__ = ["CulturePreset", "DriverType", "list_presets", "load_preset", "synthesize"]
