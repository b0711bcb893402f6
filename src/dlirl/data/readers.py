"""Registry of raw-format readers: ``read_raw(format, src)`` turns any supported raw format
into the canonical dataset."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from dlirl.data.dataset import Dataset
from dlirl.errors import ConfigError

#: format name -> (module, function). Imported lazily so that a reader's dependencies (and a
#: reader written later, like SUMO FCD) cost nothing until used.
READERS: dict[str, tuple[str, str]] = {
    "highd": ("dlirl.data.formats.highd", "read_highd"),
    "ad4che": ("dlirl.data.formats.ad4che", "read_ad4che"),
    "ngsim": ("dlirl.data.formats.ngsim", "read_ngsim"),
    "sumo-fcd": ("dlirl.data.formats.sumo_fcd", "read_sumo_fcd"),
}

#: The culture label each format gets unless the user names one.
DEFAULT_CULTURE: dict[str, str] = {
    "highd": "germany",
    "ad4che": "china",
    "ngsim": "usa",
    "sumo-fcd": "unknown",
}


def get_reader(format: str) -> Callable[..., Dataset]:
    """The reader function of ``format``; ConfigError listing the known formats otherwise."""
    if format not in READERS:
        raise ConfigError(f"unknown format {format!r}; known formats: {', '.join(READERS)}")
    module, func = READERS[format]
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:  # e.g. a reader whose module is not installed in this build
        raise ConfigError(f"the {format!r} reader is not available ({exc})") from None
    return getattr(mod, func)  # type: ignore[no-any-return]


def read_raw(format: str, src: str | Path, *, culture: str | None = None) -> Dataset:
    """Read ``src`` (a file or a folder of recordings) in raw ``format`` into a canonical
    Dataset, labelled ``culture`` (default: the format's usual culture, see DEFAULT_CULTURE)."""
    ds = get_reader(format)(Path(src))
    label = culture if culture is not None else DEFAULT_CULTURE.get(format, ds.meta.culture)
    if label != ds.meta.culture:
        ds = Dataset(tracks=ds.tracks, meta=replace(ds.meta, culture=label))
    return ds
