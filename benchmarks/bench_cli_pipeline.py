"""End to end: ``dlirl ingest`` then ``dlirl features`` on a generated highD recording, each
command a fresh process (interpreter start-up and imports included), best of ``--repeat``.

    .venv/bin/python benchmarks/bench_cli_pipeline.py [--rows 1000000] [--repeat 3] [--json]
        [--other-src OTHER/src [--other-python OTHER/.venv/bin/python]]

Generates the ``bench_ingest.py`` recording once (``generate(rows)`` written with
``write_highd(..., decimals=2)``), then runs, per round, ``dlirl ingest --format highd RAW -o
CANON --force --json`` and ``dlirl features CANON -o FEATS --force --json``, as the console
script does (``from dlirl.cli import main``), and reports wall, user and sys CPU and peak RSS
of each (``os.wait4``), the best round by wall and the load average. With ``--other-src`` the
rounds alternate between this tree and that one (its ``src`` folder on PYTHONPATH), and the
outputs of both are compared: the canonical Parquet's contents and meta.json, and every file
of the features folder (the manifest and summary apart from the dataset path) must be equal.
Target (docs: BENCHMARKS.md, "Full size"): both commands together under 3 s wall on 1,000,000
rows, best of 3.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
SRC = HERE.parent / "src"
MAIN = "import sys; from dlirl.cli import main; sys.exit(main())"


def make_recording(python: str, raw: Path, rows: int) -> int:
    """The bench_ingest.py recording in highD files under ``raw``; its CSV bytes. Written by
    a child process: a command's peak RSS (``ru_maxrss``) counts the memory of the process it
    was forked from, which must stay small."""
    code = (f"import sys; sys.path.insert(0, {str(HERE)!r}); from bench_ingest import generate; "
            "from dlirl.data.formats.highd import write_highd; "
            f"write_highd(generate({rows}), {str(raw)!r}, decimals=2)")  # like real highD files
    subprocess.run([python, "-c", code], check=True, env={**os.environ, "PYTHONPATH": str(SRC)})
    return sum(p.stat().st_size for p in raw.iterdir())


def run(python: str, src: Path, argv: list[str]) -> dict[str, float]:
    """One command in a fresh process: wall, user, sys (s) and peak RSS (MB)."""
    env = {**os.environ, "PYTHONPATH": str(src)}
    t0 = time.perf_counter()
    proc = subprocess.Popen([python, "-c", MAIN, *argv], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode() if proc.stderr else ""
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv[:2])} failed ({proc.returncode}): {err.strip()}")
    return {"wall": wall, "user": usage.ru_utime, "sys": usage.ru_stime,
            "rss_mb": usage.ru_maxrss / 1024}


def same_outputs(a_canon: Path, b_canon: Path, a_feats: Path, b_feats: Path) -> list[str]:
    """What differs between two trees' outputs (empty: the same data)."""
    import pyarrow.parquet as pq

    diffs = []
    ta, tb = pq.read_table(a_canon / "tracks.parquet"), pq.read_table(b_canon / "tracks.parquet")
    if ta.schema.remove_metadata() != tb.schema.remove_metadata() or not ta.equals(tb):
        diffs.append("canonical tracks.parquet contents")
    if (a_canon / "meta.json").read_bytes() != (b_canon / "meta.json").read_bytes():
        diffs.append("canonical meta.json")
    fa = sorted(p.relative_to(a_feats) for p in a_feats.rglob("*") if p.is_file())
    fb = sorted(p.relative_to(b_feats) for p in b_feats.rglob("*") if p.is_file())
    if fa != fb:
        diffs.append(f"features files {sorted(map(str, set(fa) ^ set(fb)))}")
    for p in sorted(set(fa) & set(fb)):
        if filecmp.cmp(a_feats / p, b_feats / p, shallow=False):
            continue
        if p.suffix == ".json":  # the manifest and summary name the dataset folder
            ja, jb = (json.loads((d / p).read_text()) for d in (a_feats, b_feats))
            if {**ja, "dataset": None} == {**jb, "dataset": None}:
                continue
        diffs.append(f"features {p}")
    return diffs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--python", default=sys.executable, help="interpreter of this tree")
    ap.add_argument("--other-src", type=Path, help="the src folder of another tree to compare")
    ap.add_argument("--other-python", default=None,
                    help="its interpreter (default: --python)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    trees: dict[str, tuple[str, Path]] = {"this": (args.python, SRC)}
    if args.other_src is not None:
        trees["other"] = (args.other_python or args.python, args.other_src.resolve())
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        csv_bytes = make_recording(args.python, tmp / "raw", args.rows)
        load_before = os.getloadavg()
        rounds: dict[str, list[dict[str, Any]]] = {name: [] for name in trees}
        for _ in range(args.repeat):
            for name, (python, src) in trees.items():  # interleaved: the same load for both
                canon, feats = tmp / f"canon-{name}", tmp / f"feats-{name}"
                ingest = run(python, src, ["ingest", "--format", "highd", str(tmp / "raw"),
                                           "-o", str(canon), "--force", "--json"])
                features = run(python, src, ["features", str(canon), "-o", str(feats),
                                             "--force", "--json"])
                rounds[name].append({"ingest": ingest, "features": features,
                                     "pair_wall": ingest["wall"] + features["wall"]})
        diffs = (same_outputs(tmp / "canon-this", tmp / "canon-other", tmp / "feats-this",
                              tmp / "feats-other") if "other" in trees else None)
    result: dict[str, Any] = {
        "rows": args.rows, "csv_mb": round(csv_bytes / 1e6, 1), "repeat": args.repeat,
        "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in os.getloadavg()], "cpus": os.cpu_count(),
        "target_pair_wall_s": 3.0,
    }
    for name, rs in rounds.items():
        best = {cmd: min((r[cmd] for r in rs), key=lambda m: m["wall"])
                for cmd in ("ingest", "features")}
        result[name] = {
            "src": str(trees[name][1]),
            "best": {cmd: {k: round(v, 3) for k, v in m.items()} for cmd, m in best.items()},
            "best_pair_wall": round(min(r["pair_wall"] for r in rs), 3),
            "rounds": [{cmd: {k: round(v, 3) for k, v in r[cmd].items()}
                        for cmd in ("ingest", "features")} for r in rs],
        }
    if diffs is not None:
        result["outputs_identical"] = not diffs
        result["differences"] = diffs
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        print()
    else:
        print(f"{args.rows:,} rows ({result['csv_mb']} MB CSV), best of {args.repeat} by wall, "
              f"load {result['load_average_before'][0]:.1f} -> "
              f"{result['load_average_after'][0]:.1f}")
        for name in rounds:
            r = result[name]
            for cmd, m in r["best"].items():
                print(f"  {name:5s} {cmd:8s} wall {m['wall']:.2f} s  user {m['user']:.2f} s  "
                      f"sys {m['sys']:.2f} s  peak RSS {m['rss_mb']:.0f} MB")
            print(f"  {name:5s} ingest + features: best {r['best_pair_wall']:.2f} s wall "
                  f"(target 3 s)")
        if diffs is not None:
            print("outputs identical" if not diffs else f"OUTPUTS DIFFER: {', '.join(diffs)}")
    return 0 if not diffs else 1


if __name__ == "__main__":
    sys.exit(main())
