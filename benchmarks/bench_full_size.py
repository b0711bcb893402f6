"""highD-size data end to end with bounded memory: generate, ingest, features, one epoch of
archetype training and one closed-loop run, each stage's wall time, rate and peak memory.

    .venv/bin/python benchmarks/bench_full_size.py [--rows 20000000] [--work DIR] [--km 5000]
                                                   [--json OUT.json] [--keep]

Generates ``--rows`` rows in the highD layout (``write_highd``, 2 decimals as real files;
recordings of ``--rows-per-recording`` rows, two carriageways each, 500-frame vehicles at
20-40 m/s), then runs, each as its own process (so that each peak RSS is that stage's alone,
from ``os.wait4``): ``dlirl ingest --format highd``, ``dlirl features`` (the paper state,
samples in shard folders), one epoch of ``train_archetype`` as ``dlirl train archetype
FEATURES --epochs 1`` runs it (every other setting the default: the paper state trains without
recovery, the default for a state without gaps) on the whole memory-mapped training shard
(validation loss over the whole validation shard), or on its first ``--train-samples``
samples (a view of the file; the validation shard likewise cut to a seventh of that), and
``dlirl simulate MODEL DATASET --egos K`` with K seeded egos of about ``--km`` km of logs
in all (the trained archetype drives them in their logged traffic; the command chooses the
egos and reads their recordings a run at a time, at the decision rate). Each stage's result is
printed and written to ``--json`` as soon as it finishes. Target (docs/features.md): every
stage under 8 GiB at >= 20 M rows.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
GIB = 2**30


def generate(raw: Path, rows: int, per_recording: int) -> None:
    """``rows`` rows in recordings of ``per_recording`` rows, one folder each (highD layout)."""
    sys.path.insert(0, str(HERE))
    import numpy as np

    from bench_ingest import generate as one_recording
    from dlirl.data.dataset import Dataset
    from dlirl.data.formats.highd import write_highd

    n_rec = max(1, math.ceil(rows / per_recording))
    for k in range(1, n_rec + 1):
        ds = one_recording(min(per_recording, rows - (k - 1) * per_recording), seed=k)
        tracks = ds.tracks.assign(recording_id=np.where(
            ds.tracks["recording_id"].to_numpy() == "01-upper", f"{k:02d}-upper",
            f"{k:02d}-lower").astype(object))
        recs = {f"{k:02d}-{side}": ds.meta.recordings[f"01-{side}"] for side in ("lower", "upper")}
        write_highd(Dataset(tracks, ds.meta.__class__(ds.meta.source_format, ds.meta.culture,
                                                      recs)),
                    raw / f"rec{k:02d}", recording_number=k, decimals=2)
        print(f"generate: recording {k}/{n_rec} written ({len(tracks):,} rows)", file=sys.stderr,
              flush=True)


def train(work: Path, n: int) -> None:
    """One epoch of ``train_archetype`` with its defaults on the first ``n`` samples of the
    memory-mapped training shard (a view of the file, no copy), as ``dlirl train archetype``
    on a features folder (no recovery, selection by the validation loss)."""
    from dlirl.features.samples import Samples
    from dlirl.train.data import load_split_samples
    from dlirl.train.dlirl import train_archetype

    data = load_split_samples(work / "feats")
    tr, va = data.train, data.val
    if n < len(tr):  # and a validation set of the same proportion (a tenth against 0.7)
        tr = Samples(schema=tr.schema, **{k: getattr(tr, k)[:n] for k in Samples._ARRAYS})
        m = max(1, n // 7)
        va = Samples(schema=va.schema, **{k: getattr(va, k)[:m] for k in Samples._ARRAYS})
    model = train_archetype(tr, va, epochs=1, culture=data.culture, progress=True)
    model.save(work / "model")


def run_stage(name: str, cmd: list[str]) -> tuple[dict[str, Any], Any]:
    """Run one stage as a child process; its wall time, CPU time, peak RSS and JSON output."""
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=None, text=True)
    assert proc.stdout is not None
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)  # this child's own rusage, not the sum of all
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"stage {name} failed (exit {proc.returncode}): {' '.join(cmd)}")
    row = {"stage": name, "wall_s": round(wall, 2),
           "cpu_s": round(usage.ru_utime + usage.ru_stime, 2),
           "peak_rss_gib": round(usage.ru_maxrss * 1024 / GIB, 3),  # ru_maxrss is in KiB
           "load_1min_before": round(load, 1), "load_1min_after": round(os.getloadavg()[0], 1)}
    try:
        parsed = json.loads(out) if out.strip() else None
    except json.JSONDecodeError:
        parsed = None
    return row, parsed


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=20_000_000)
    ap.add_argument("--rows-per-recording", type=int, default=2_000_000)
    ap.add_argument("--km", type=float, default=5000.0, help="km of logs the egos drive")
    ap.add_argument("--work", type=Path, default=None, help="folder for the data (default: temp)")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    ap.add_argument("--json", type=Path, default=None, help="write the results here as they come")
    ap.add_argument("--train-samples", type=int, default=0,
                    help="train on the first N training samples (default all)")
    ap.add_argument("--generate-only", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--train-only", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.generate_only:
        assert a.work is not None
        generate(a.work / "raw", a.rows, a.rows_per_recording)
        return 0
    if a.train_only:
        assert a.work is not None
        train(a.work, a.train_samples)
        return 0
    work = a.work or Path(tempfile.mkdtemp(prefix="dlirl-full-size-"))
    work.mkdir(parents=True, exist_ok=True)
    dlirl = [sys.executable, "-m", "dlirl.cli"]
    result: dict[str, Any] = {
        "rows_asked": a.rows, "km_asked": a.km, "cpus": os.cpu_count(),
        "started_utc": datetime.now(UTC).strftime("%Y-%m-%d %H:%M"), "stages": []}

    def record(row: dict[str, Any]) -> None:
        result["stages"].append(row)
        print(json.dumps(row), flush=True)
        if a.json is not None:
            from dlirl.io import write_json

            write_json(a.json, result)

    try:
        row, _ = run_stage("generate", [sys.executable, __file__, "--generate-only", "--rows",
                                        str(a.rows), "--rows-per-recording",
                                        str(a.rows_per_recording), "--work", str(work)])
        row["rows_per_s"] = round(a.rows / row["wall_s"])
        row["csv_gb"] = round(sum(p.stat().st_size for p in (work / "raw").rglob("*.csv")) / 1e9, 2)
        record(row)

        row, ing = run_stage("ingest", [*dlirl, "ingest", "--format", "highd", str(work / "raw"),
                                        "-o", str(work / "canon"), "--force", "--json"])
        rows = int(ing["rows"])
        row.update(rows=rows, rows_per_s=round(rows / row["wall_s"]))
        record(row)

        row, feat = run_stage("features", [*dlirl, "features", str(work / "canon"), "-o",
                                           str(work / "feats"), "--force", "--json"])
        row.update(rows=rows, rows_per_s=round(rows / row["wall_s"]), samples=feat["samples"],
                   samples_per_split=feat["samples_per_split"])
        record(row)

        n_train = int(feat["samples_per_split"]["train"])
        n_val = int(feat["samples_per_split"]["val"])
        if a.train_samples and a.train_samples < n_train:
            n_train, n_val = a.train_samples, min(n_val, max(1, a.train_samples // 7))
        row, _ = run_stage("train archetype (1 epoch)", [
            sys.executable, __file__, "--train-only", "--work", str(work), "--train-samples",
            str(n_train)])
        rec = json.loads((work / "model" / "model.json").read_text()).get("recovery")
        row.update(train_samples=n_train, val_samples=n_val,
                   samples_per_s=round(n_train / row["wall_s"]),
                   samples_per_cpu_s=round(n_train / row["cpu_s"]),
                   recovery=rec.get("method", rec) if isinstance(rec, dict) else rec)
        record(row)

        egos = max(1, math.ceil(a.km * 1.05 / (ing["km_driven"] / ing["vehicles"])))
        row, sim = run_stage("simulate", [
            *dlirl, "simulate", str(work / "model"), str(work / "canon"), "--egos", str(egos),
            "-o", str(work / "rollouts"), "--force", "--no-progress", "--json"])
        km = float(sim["totals"]["ego_km"])
        row.update(egos=egos, km=round(km, 1), km_per_s=round(km / row["wall_s"], 2),
                   ego_steps_per_s=round(sim["totals"]["ego_steps"] / row["wall_s"]))
        record(row)
    finally:
        if not a.keep and a.work is None:
            shutil.rmtree(work, ignore_errors=True)
    peak = max(r["peak_rss_gib"] for r in result["stages"])
    result["peak_rss_gib"] = peak
    result["under_8_gib"] = peak < 8.0
    if a.json is not None:
        from dlirl.io import write_json

        write_json(a.json, result)
    print(f"peak RSS of any stage: {peak:.2f} GiB (target < 8 GiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
