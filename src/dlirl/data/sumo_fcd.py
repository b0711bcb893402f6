"""Kept for imports of ``dlirl.data.sumo_fcd``: the reader lives in
dlirl.data.formats.sumo_fcd."""

from dlirl.data.formats.sumo_fcd import *  # noqa: F403
