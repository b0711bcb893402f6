"""Kept for imports of ``dlirl.data.ngsim``: the reader lives in dlirl.data.formats.ngsim."""

from dlirl.data.formats.ngsim import *  # noqa: F403
