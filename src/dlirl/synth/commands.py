"""``dlirl synth``: make a synthetic driving culture with SUMO."""

from __future__ import annotations

import argparse
import dataclasses
import time
from typing import Any

from dlirl.cliutil import SEED, add_json_flag, add_output_flags, emit, output
from dlirl.errors import ConfigError
from dlirl.experiments.config import default


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``dlirl synth``."""
    p = sub.add_parser(
        "synth", help="make a synthetic driving culture with SUMO",
        description="Simulate a culture preset (built-in name or TOML file) on a straight "
        "highway with SUMO (IDM + SL2015 sublane) and write a canonical dataset or a "
        "highD-layout recording. Same preset and seed, same dataset.")
    p.add_argument("--culture", help="built-in preset name (see --list) or a preset .toml file")
    # the defaults of a synthetic culture of an experiment config (dlirl.experiments.config)
    minutes, seed = default("targets.minutes"), default("targets.seed")
    p.add_argument("--minutes", type=float, default=minutes,
                   help=f"observed minutes after the warm-up (default {minutes:g})")
    p.add_argument("--seed", type=SEED, default=seed, help=f"SUMO random seed (default {seed})")
    add_output_flags(p, "output folder (replaced atomically)", required=False)
    # not a culture's format key (a raw reader): the layout written
    p.add_argument("--format", choices=("canonical", "highd"), default="canonical",
                   help="canonical dataset (default) or a highD-layout recording at 25 Hz")
    p.add_argument("--list", action="store_true", help="list the built-in presets and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_json_flag(p)
    p.set_defaults(func=run_synth)


def _human(r: dict[str, Any]) -> str:
    if "presets" in r:
        width = max((len(p["name"]) for p in r["presets"]), default=0)
        return "\n".join(f"{p['name']:{width}s} {p['description']}" for p in r["presets"])
    return (f"wrote {r['output']} ({r['format']}): culture {r['culture']}, seed {r['seed']}, "
            f"{r['minutes']:g} min, {r['vehicles']} vehicles, {r['rows']} rows, "
            f"{r['km_driven']:.1f} km in {r['wall_s']:.1f} s")


def run_synth(args: argparse.Namespace) -> int:
    from dlirl.synth.build import HIGHD_STEP, synthesize
    from dlirl.synth.preset import list_presets, load_preset

    if args.list:
        presets = [load_preset(n) for n in list_presets()]
        emit({"presets": [{"name": p.name, "description": p.description} for p in presets]},
             args, _human)
        return 0
    if not args.culture:
        raise ConfigError("--culture is required (a built-in preset or a .toml file)")
    if not args.output:
        raise ConfigError("-o/--output is required")
    toml = None if args.culture in list_presets() else args.culture  # a preset file: an input
    out = output(args, "highd" if args.format == "highd" else "dataset", toml)
    preset = load_preset(args.culture)
    started = time.perf_counter()
    step = HIGHD_STEP if args.format == "highd" else None
    ds = synthesize(preset, args.minutes, args.seed, progress=not args.no_progress,
                    step_length=step)
    if args.format == "highd":
        from dlirl.data.formats.highd import write_highd
        from dlirl.io import SYNTH_MARKER, atomic_dir, write_json

        # highD frames count from 1 with t = (frame - 1) / frame rate
        tracks = ds.tracks.copy()
        tracks["frame"] = tracks["frame"].to_numpy() + 1
        with atomic_dir(out) as tmp:  # the marker tells a later -o that this folder is ours
            write_highd(dataclasses.replace(ds, tracks=tracks), tmp)
            write_json(tmp / SYNTH_MARKER, {"format": "dlirl-synth-highd", "culture": preset.name,
                                            "seed": args.seed, "minutes": args.minutes})
    else:
        ds.write(out)
    s = ds.summary()
    emit({"output": str(out), "format": args.format, "culture": preset.name,
          "seed": args.seed, "minutes": args.minutes, "vehicles": s["vehicles"],
          "rows": s["rows"], "km_driven": s["km_driven"],
          "frame_rate_hz": s["frame_rates_hz"][0], "wall_s": time.perf_counter() - started},
         args, _human)
    return 0
