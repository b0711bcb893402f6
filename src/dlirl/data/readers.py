"""Registry of raw-format readers: ``read_raw(format, src)`` turns any supported raw format
into the canonical dataset."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

from dlirl.data.dataset import Dataset, DatasetColumns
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


def read_raw_parts(format: str, src: str | Path, *, culture: str | None = None
                   ) -> tuple[Iterator[Dataset | DatasetColumns], dict[str, Any]]:
    """``read_raw`` one recording file at a time where the format's reader can
    (``iter_<reader>``: highD, AD4CHE, as numpy columns without pandas), so that ``dlirl
    ingest`` holds one in memory; else the whole dataset as one part. Also the meta ``extra``
    of all, complete once exhausted."""
    module, func = READERS.get(format, ("", ""))
    get_reader(format)  # the error for an unknown format
    label = culture if culture is not None else DEFAULT_CULTURE.get(format)
    by_file = getattr(importlib.import_module(module), func.replace("read_", "iter_"), None)
    if by_file is None:
        ds = read_raw(format, src, culture=culture)
        return iter([ds]), ds.meta.extra
    parts, extra = by_file(Path(src))

    def relabelled() -> Iterator[Dataset | DatasetColumns]:
        for ds in parts:
            yield ds if label is None or label == ds.meta.culture else replace(
                ds, meta=replace(ds.meta, culture=label))

    return relabelled(), extra
