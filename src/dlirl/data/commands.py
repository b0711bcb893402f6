"""``dlirl ingest`` and ``dlirl data info|list``."""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from dlirl.cliutil import add_json_flag, add_output_flags, emit, output
from dlirl.data.dataset import Dataset, DatasetColumns, merge_summaries, write_parts
from dlirl.data.readers import READERS, read_raw_parts
from dlirl.errors import DataFormatError


def open_dataset(ref: str | Path) -> Dataset:
    """A canonical dataset folder, or a built-in dataset ``NAME`` or ``NAME:SERIES``."""
    p = Path(ref)
    if p.exists():
        return Dataset.open(p)
    from dlirl.data.builtin import is_builtin, list_builtin, load_builtin  # pandas, scipy

    name, _, series = str(ref).partition(":")
    if is_builtin(name):
        return load_builtin(name, series) if series else load_builtin(name)
    raise DataFormatError("no such dataset folder and no built-in dataset of that name "
                          f"(built-in: {', '.join(d['name'] for d in list_builtin())})", file=ref)


def _human_summary(s: dict[str, Any]) -> str:
    lines = [
        f"culture {s['culture']} ({s['source_format']}), {s['recordings']} recording(s), "
        f"{s['vehicles']} vehicles, {s['rows']} rows, {s['frames']} frames",
        f"duration {s['duration_s']:.1f} s, {s['km_driven']:.2f} km driven, frame rate(s) "
        f"{', '.join(f'{r:g}' for r in s['frame_rates_hz'])} Hz",
        "lanes: " + ", ".join(f"{k} {v}" for k, v in s["lanes"].items()),
        "classes: " + ", ".join(f"{k} {v}" for k, v in s["vehicle_classes"].items()),
    ]
    if "output" in s:
        lines.insert(0, f"wrote {s['output']}")
    return "\n".join(lines)


def cmd_ingest(args: argparse.Namespace) -> int:
    out = output(args, "dataset", args.src)
    parts, extra = read_raw_parts(args.format, args.src, culture=args.culture)
    summaries = []

    def counted() -> Iterator[Dataset | DatasetColumns]:  # one recording file at a time
        for ds in parts:
            summaries.append(ds.summary())
            yield ds

    # atomic: nothing is left at OUT if anything above or in here fails
    write_parts(out, counted(), validate=False, extra=extra)
    emit({"output": str(out), **merge_summaries(summaries)}, args, _human_summary)
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    emit(open_dataset(args.dataset).summary(), args, _human_summary)
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    from dlirl.data.builtin import list_builtin

    items = list_builtin()
    emit(items, args, lambda r: "\n".join(f"{d['name']}: {d['description']} (culture "
                                          f"{d['culture']}, series {', '.join(d['series'])})"
                                          for d in r))
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``ingest`` and ``data {info,list}``."""
    p = sub.add_parser("ingest", help="convert raw highD/AD4CHE/NGSIM/SUMO FCD data to a "
                       "canonical dataset folder")
    p.add_argument("--format", required=True, choices=list(READERS), help="raw data format")
    p.add_argument("src", metavar="SRC", help="a raw file or a folder of recordings")
    add_output_flags(p, "canonical dataset folder to write (replaced atomically)", metavar="OUT")
    p.add_argument("--culture", default=None, help="culture label (default: highd germany, "
                   "ad4che china, ngsim usa, sumo-fcd unknown)")
    add_json_flag(p)
    p.set_defaults(func=cmd_ingest)

    d = sub.add_parser("data", help="inspect canonical and built-in datasets")
    dsub = d.add_subparsers(dest="data_command", metavar="SUBCOMMAND", required=True)
    pi = dsub.add_parser("info", help="recordings, vehicles, frames, duration, km, lanes, culture")
    pi.add_argument("dataset", metavar="DATASET", help="a canonical dataset folder or a built-in "
                    "dataset NAME[:SERIES]")
    add_json_flag(pi)
    pi.set_defaults(func=cmd_info)
    pl = dsub.add_parser("list", help="the built-in datasets")
    add_json_flag(pl)
    pl.set_defaults(func=cmd_list)
