"""Kept for imports of ``dlirl.data.highd``: the readers live in dlirl.data.formats (highd,
ad4che; their shared layout in levelx)."""

from dlirl.data.formats.ad4che import AD4CHE, read_ad4che
from dlirl.data.formats.highd import *  # noqa: F403
from dlirl.data.formats.highd import __all__ as _highd_all

__all__ = ["AD4CHE", "read_ad4che", *_highd_all]
