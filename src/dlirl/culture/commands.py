"""``dlirl profile DATASET -o PROFILE.json [--plots DIR]`` and ``dlirl compare A B -o CMP.json``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from dlirl.cliutil import POSITIVE, add_json_flag, add_output_flags, emit, fmt, output
from dlirl.errors import DataFormatError


def load_profile(path: str | Path, *, rate_hz: float | None = None) -> Any:
    """A CultureProfile from a profile JSON file or a canonical dataset folder."""
    from dlirl.culture.profile import CultureProfile, profile
    from dlirl.data.dataset import Dataset

    p = Path(path)
    if p.is_dir():
        return profile(Dataset.open(p), rate_hz=rate_hz)
    if p.is_file():
        return CultureProfile.load(p)
    raise DataFormatError("no such dataset folder or profile file", file=p)


def _summary(prof: Any) -> dict[str, Any]:
    c = prof.styles["centroids"]
    return {
        "label": prof.label, "rows": prof.n_rows, "vehicles": prof.n_vehicles,
        "lane_change_frequency": prof.lane_change_frequency,
        "mean": {q: prof.densities[q]["mean"] for q in ("ax", "ay", "vx", "vy")},
        "style_centroids": {s: [c[s]["v"], c[s]["a"]] for s in c},
        "ttc_avg_mean": prof.ttc_avg["mean"], "time_headway_mean": prof.time_headway["mean"],
        "ttc_source": prof.ttc_source,
    }


def _human_profile(r: dict[str, Any]) -> str:
    m = r["mean"]
    styles = ", ".join(f"{s} ({fmt(v[0])} m/s, {fmt(v[1])} m/s²)"
                       for s, v in r["style_centroids"].items())
    return (f"{r['label']}: {r['vehicles']:,} vehicles, {r['rows']:,} rows -> {r['output']}\n"
            f"mean vx {fmt(m['vx'])} m/s, vy {fmt(m['vy'])} m/s, ax {fmt(m['ax'])} m/s², "
            f"ay {fmt(m['ay'])} m/s²\n"
            f"lane-change frequency {fmt(r['lane_change_frequency'])}\n"
            f"styles: {styles}\n"
            f"mean TTC over present directions {fmt(r['ttc_avg_mean'])} s, "
            f"mean time headway {fmt(r['time_headway_mean'])} s"
            + (f"\nplots: {', '.join(r['plots'])}" if r.get("plots") else ""))


def _run_profile(args: argparse.Namespace) -> int:
    from dlirl.culture.plots import write_plots
    from dlirl.culture.profile import profile
    from dlirl.data.dataset import Dataset
    from dlirl.io import atomic_dir, check_output, write_json

    output(args, "profile", args.dataset)
    if args.plots:
        check_output(args.plots, "plots", inputs=(args.dataset,), force=args.force,
                     flag="--plots")
    prof = profile(Dataset.open(args.dataset), rate_hz=args.rate, label=args.label)
    result = _summary(prof)
    if args.plots:
        with atomic_dir(args.plots) as tmp:
            write_plots(prof, tmp)
        result["plots"] = [str(Path(args.plots) / f"{n}.png")
                           for n in ("densities", "styles", "ttc")]
    write_json(args.output, prof.to_json())
    result["output"] = str(args.output)
    emit(result, args, _human_profile)
    return 0


def _human_compare(r: dict[str, Any]) -> str:
    d, w = r["density_mse"], r["wasserstein"]
    st = r["styles"]["rmse"]
    return (f"{r['a']} vs {r['b']} -> {r['output']}\n"
            "density MSE: " + ", ".join(f"{q} {fmt(d[q])}" for q in d) + "\n"
            "Wasserstein: " + ", ".join(f"{q} {fmt(w[q])}" for q in w) + "\n"
            f"lane-change frequency |diff| {fmt(r['lane_change']['abs_diff'])}\n"
            f"style centroid RMSE: v {fmt(st['v'])} m/s, a {fmt(st['a'])} m/s²\n"
            f"TTC density RMSE {fmt(r['ttc']['rmse'])}")


def _run_compare(args: argparse.Namespace) -> int:
    from dlirl.culture.compare import compare
    from dlirl.io import write_json

    output(args, "comparison", args.a, args.b)
    a = load_profile(args.a, rate_hz=args.rate)
    b = load_profile(args.b, rate_hz=args.rate)
    result = compare(a, b)
    write_json(args.output, result)
    emit({**result, "output": str(args.output)}, args, _human_compare)
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``dlirl profile`` and ``dlirl compare``."""
    p = sub.add_parser("profile", help="culture profile of a canonical dataset (logs or rollouts)",
                       description="Densities of ax, ay, vx, vy; lane-change frequency; driving "
                       "styles; TTC per direction and averaged; time headway; lane shares "
                       "(docs/profile.md).")
    p.add_argument("dataset", help="canonical dataset folder")
    add_output_flags(p, "profile JSON to write")
    p.add_argument("--plots", default=None, metavar="DIR",
                   help="also write densities.png, styles.png, ttc.png into DIR")
    p.add_argument("--rate", type=POSITIVE, default=None, metavar="HZ",
                   help="resample to this decision rate first (default: native frames)")
    p.add_argument("--label", default=None, help="label of the profile (default: the culture)")
    add_json_flag(p)
    p.set_defaults(func=_run_profile)

    c = sub.add_parser("compare", help="compare two culture profiles (or datasets)",
                       description="Density MSE, Wasserstein distances, lane-change frequency, "
                       "style centroids, TTC and headway between A and B (docs/profile.md); "
                       "0 everywhere for identical profiles.")
    c.add_argument("a", help="profile JSON or canonical dataset folder (e.g. the logs)")
    c.add_argument("b", help="profile JSON or canonical dataset folder (e.g. rollouts)")
    add_output_flags(c, "comparison JSON to write")
    c.add_argument("--rate", type=POSITIVE, default=None, metavar="HZ",
                   help="resample datasets to this rate before profiling (default: native)")
    add_json_flag(c)
    c.set_defaults(func=_run_compare)
