"""Kept for tests that import ``rawkit``: the builders live in dlirl.testing.raw (import that)."""

from dlirl.testing.raw import (
    DTG_HEADER,
    LOWER_MARKINGS,
    UPPER_MARKINGS,
    default_ngsim_rows,
    highd_track_rows,
    ngsim_rows,
    write_highd_recording,
    write_ngsim_dtg,
    write_ngsim_original,
)

__all__ = ["DTG_HEADER", "LOWER_MARKINGS", "UPPER_MARKINGS", "default_ngsim_rows", "highd_track_rows", "ngsim_rows", "write_highd_recording", "write_ngsim_dtg", "write_ngsim_original"]
