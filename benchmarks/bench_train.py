"""Training throughput, recalibration time and policy inference speed.

    .venv/bin/python benchmarks/bench_train.py [--encoder paper|small|both] [--steps 60]
        [--threads 2] [--serial] [--no-training] [--no-unroll] [--no-recalibration]
        [--json out.json]

Training: samples/s of archetype training steps (batch 128, both axis networks, CE + MSE +
ITD, Adam), learned cumulants, with the per-step losses; then the same with the unrolled
loss (``recovery="unroll"``, dlirl.train.unroll: a toy dataset's vehicles, the driving
schema). Recalibration: time of recalibrate(mode="w") on 2 % of a 100,000-sample culture
(2,000 samples of 40 vehicles), Ψ and the cross-validation of the prior included
(prior="auto"), no bootstrap. Inference: decisions/s of DlirlPolicy.act at batch 4096 (both
axes, deterministic). torch uses ``--threads`` threads, 2 by default (recalibration sets 1
itself); with two or more the two axis networks run side by side on half of them each
(dlirl.models.dlirl.run_axes), ``--serial`` runs them one after the other instead.

Every figure is given as wall-clock (best of 3, what the cores deliver on an idle machine),
the CPU time of that run (every thread), and the CPU time per sample on one thread
(time.process_time with torch.set_num_threads(1)), which a machine shared with other jobs
disturbs far less. Training also gives its critical path on ``--threads`` threads: the calling
thread's CPU time with, for each step, the slower axis network counted (the step's length on
idle cores where the axes run side by side; not given with ``--serial``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

import dlirl.models.dlirl as dlirl_model
import dlirl.train.dlirl as dlirl_train
from dlirl.features.extract import extract_samples
from dlirl.features.samples import Samples
from dlirl.features.schema import DIRECTIONS, FeatureSchema
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.models.policy import Observation
from dlirl.testing.train import toy_dataset
from dlirl.train.dlirl import Batch, dlirl_backward, dlirl_loss, make_batch, recalibrate
from dlirl.train.unroll import UNROLL_HORIZON, UNROLL_WEIGHT, unroll_hooks

BATCH = 128


def synthetic_samples(n: int, seed: int = 0) -> Samples:
    """Random but plausible samples (speeds ~25 m/s, TTCs with absent neighbours)."""
    schema = FeatureSchema.make()
    rng = np.random.default_rng(seed)
    w, f = schema.window, schema.n_features
    s = rng.normal(0, 1, (n, w + 1, f)).astype(np.float32)
    s[..., 0] += 25
    for c in schema.columns:
        if c.startswith("ttc_"):
            s[..., schema.index(c)] = np.where(rng.random((n, w + 1)) < 0.4, -1.0,
                                               rng.uniform(0, 100, (n, w + 1)))
    acts = np.stack([rng.normal(0, 1, n), rng.normal(0, 0.3, n)], axis=1).astype(np.float32)
    nan = np.full((n, len(DIRECTIONS)), np.nan, np.float32)
    return Samples(schema=schema, states=s[:, :w].copy(), actions=acts, next_states=s[:, 1:].copy(),
                   next_actions=np.roll(acts, -1, axis=0), has_next=np.ones(n, bool), gaps=nan,
                   closing_speeds=nan.copy(), recording_id=np.full(n, "bench"),
                   track_id=np.arange(n, dtype=np.int64) // 50, frame=np.arange(n, dtype=np.int64),
                   t=np.arange(n, dtype=np.float64) * 0.2)


def timed(fn: Callable[[], Any], repeats: int, threads: int) -> tuple[float, float, float]:
    """(wall s, CPU s on ``threads`` threads, CPU s on one), each the best of ``repeats`` calls
    of ``fn``: wall and its CPU (process_time, every thread: spinning and oversubscription
    show here) with ``threads`` torch threads, then the CPU with one."""
    before = torch.get_num_threads()
    wall = cpu_n = cpu = float("inf")
    try:
        torch.set_num_threads(threads)
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall, cpu_n = min(wall, time.perf_counter() - t0), min(cpu_n, time.process_time() - c0)
        torch.set_num_threads(1)
        for _ in range(repeats):
            c0 = time.process_time()
            fn()
            cpu = min(cpu, time.process_time() - c0)
    finally:
        torch.set_num_threads(before)
    return wall, cpu_n, cpu


def critical_path(fn: Callable[[], Any], repeats: int, threads: int) -> float:
    """CPU s of the calling thread in ``fn`` on ``threads`` threads with, for each
    run_axes call of dlirl.train.dlirl, the slower of the two axes counted instead of the
    longitudinal one: the step's length on idle cores, which a loaded machine's wall-clock
    does not show (best of ``repeats``)."""
    inner, slack = dlirl_train.run_axes, [0.0]

    def timed_axes(f: Callable[[int], Any]) -> tuple[Any, Any]:
        cpu: dict[int, float] = {}

        def one(col: int) -> Any:
            t0 = time.thread_time()
            out = f(col)
            cpu[col] = time.thread_time() - t0
            return out

        out = inner(one)
        slack[0] += max(cpu[1] - cpu[0], 0.0)
        return out

    before, best = torch.get_num_threads(), float("inf")
    dlirl_train.run_axes = timed_axes  # type: ignore[assignment]
    try:
        torch.set_num_threads(threads)
        for _ in range(repeats):
            slack[0], t0 = 0.0, time.thread_time()
            fn()
            best = min(best, time.thread_time() - t0 + slack[0])
    finally:
        dlirl_train.run_axes = inner  # type: ignore[assignment]
        torch.set_num_threads(before)
    return best


def training_steps(model: DlirlModel, b: Batch, steps: int,
                   extra: Callable[[], tuple[torch.Tensor, dict[str, float]]] | None = None
                   ) -> Callable[[], None]:
    """``steps`` Adam steps of batch 128 as dlirl.train.loop.fit runs them (dlirl_backward;
    dlirl_loss + backward with an extra loss), as a callable."""
    params = [p for n, p in model.named_parameters() if not n.endswith(".w")]
    opt = torch.optim.Adam(params, lr=1e-3, fused=True)
    order = torch.from_numpy(np.random.default_rng(0).permutation(len(b)))
    start = [0]

    def run() -> None:
        with dlirl_model.axes_side_by_side():  # as train_archetype trains on the CPU
            for _ in range(steps):
                j = start[0] * BATCH % (len(b) - BATCH)
                start[0] += 1
                rows = b.take(order[j:j + BATCH])
                opt.zero_grad(set_to_none=True)
                if extra is None:
                    dlirl_backward(model, rows)
                else:
                    loss, _ = dlirl_loss(model, rows)
                    (loss + extra()[0]).backward()
                opt.step()
    return run


def rates(wall: float, cpu_n: float, cpu: float, n: int) -> dict[str, float]:
    return {"samples_per_s": n / wall, "cpu_us_per_sample_at_threads": cpu_n / n * 1e6,
            "cpu_us_per_sample": cpu / n * 1e6}


def bench_training(encoder: str, steps: int, data: Samples, threads: int, serial: bool
                   ) -> dict[str, float]:
    torch.manual_seed(0)
    model = DlirlModel(data.schema, DlirlConfig(encoder=encoder))
    run = training_steps(model, make_batch(model, data), steps)
    out = rates(*timed(run, 3, threads), steps * BATCH)
    if serial:  # one thread's CPU says nothing of intra-op threads' wall time
        return out
    return {**out,
            "critical_path_us_per_sample": critical_path(run, 3, threads) / (steps * BATCH) * 1e6}


def bench_unroll(encoder: str, steps: int, threads: int) -> dict[str, float]:
    """Training steps with the unrolled loss added to every batch (recovery="unroll")."""
    dataset = toy_dataset(30, 60.0, seed=0)
    train = extract_samples(dataset, FeatureSchema.named("driving"))
    torch.manual_seed(0)
    model = DlirlModel(train.schema, DlirlConfig(encoder=encoder))
    extra, start_epoch = unroll_hooks("unroll", dataset, train,
                                      model.expected_ax,
                                      horizon=UNROLL_HORIZON, weight=UNROLL_WEIGHT, seed=0)
    assert extra is not None and start_epoch is not None
    start_epoch(0)
    return {**rates(*timed(training_steps(model, make_batch(model, train), steps, extra), 3,
                           threads), steps * BATCH), "n_train_samples": len(train)}


def bench_recalibration(model: DlirlModel, threads: int) -> dict[str, Any]:
    target = synthetic_samples(100_000, seed=1).select(np.arange(2_000))  # 2 % of 100,000
    out: dict[str, Any] = {}
    wall, _, cpu = timed(lambda: out.update(r=recalibrate(model, target, seed=0)), 3, threads)
    hist = out["r"].meta["history"]
    return {"wall_s": wall, "cpu_s": cpu, "samples": len(target), "vehicles": 40,
            "steps": {h["axis"]: h["steps"] for h in hist},
            "prior": {h["axis"]: h["prior"] for h in hist},
            "parameters": out["r"].meta["trainable_parameters"]}


def bench_inference(model: DlirlModel, threads: int) -> dict[str, float]:
    pol = model.policy()
    s = synthetic_samples(4096, seed=2)
    obs = Observation(s.states, s.gaps, s.closing_speeds)
    pol.act(obs)
    wall, cpu_n, cpu = timed(lambda: [pol.act(obs) for _ in range(5)], 5, threads)
    n = 5 * 4096
    return {"decisions_per_s": n / wall, "cpu_us_per_decision_at_threads": cpu_n / n * 1e6,
            "cpu_us_per_decision": cpu / n * 1e6}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--encoder", choices=("paper", "small", "both"), default="both")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-training", action="store_true", help="skip the training figures")
    ap.add_argument("--no-unroll", action="store_true", help="skip the unrolled-loss figure")
    ap.add_argument("--no-recalibration", action="store_true",
                    help="skip the recalibration and inference figures")
    ap.add_argument("--serial", action="store_true",
                    help="the two axis networks one after the other on all the threads, "
                         "not side by side (dlirl.models.dlirl.run_axes), for comparison")
    ap.add_argument("--json", help="write the figures to this JSON file")
    args = ap.parse_args()
    if args.serial:  # training and DlirlPolicy enter no side-by-side block
        dlirl_model.axes_side_by_side = lambda on=True: contextlib.nullcontext()  # type: ignore
    torch.set_num_threads(args.threads)
    result: dict[str, Any] = {"torch": torch.__version__, "threads": args.threads,
                              "serial": args.serial,
                              "load_average_start": os.getloadavg()[0], "encoders": {}}
    print(f"torch {torch.__version__}, threads {args.threads}"
          f"{', axes serial' if args.serial else ''}, load average "
          f"{os.getloadavg()[0]:.2f}; wall (best of 3) | CPU on 1 thread")
    data = synthetic_samples(20_000)
    encoders = ("paper", "small") if args.encoder == "both" else (args.encoder,)
    for enc in encoders:
        fig: dict[str, Any] = {}
        if not args.no_training:
            fig["training"] = t = bench_training(enc, args.steps, data, args.threads,
                                                   args.serial)
            print(f"training     encoder={enc:5s}: {t['samples_per_s']:8,.0f} samples/s | "
                  f"{t['cpu_us_per_sample']:6.1f} us CPU/sample "
                  f"({t['cpu_us_per_sample_at_threads']:6.1f} on {args.threads}; batch {BATCH}, "
                  "both axes, per-step losses CE + MSE + ITD, Adam)")
            if "critical_path_us_per_sample" in t:
                print(f"  critical path {t['critical_path_us_per_sample']:6.1f} us/sample on "
                      f"{args.threads} threads (idle: about "
                      f"{1e6 / t['critical_path_us_per_sample']:,.0f} samples/s)")
            if not args.no_unroll:
                fig["training_unroll"] = u = bench_unroll(enc, max(args.steps // 3, 5),
                                                          args.threads)
                print(f"  + unroll   encoder={enc:5s}: {u['samples_per_s']:8,.0f} samples/s | "
                      f"{u['cpu_us_per_sample']:6.1f} us CPU/sample "
                      f"({u['cpu_us_per_sample_at_threads']:6.1f} on {args.threads}; "
                      f"recovery='unroll', "
                      f"horizon {UNROLL_HORIZON}, driving schema)")
        result["encoders"][enc] = fig
        if args.no_recalibration:
            continue
        torch.manual_seed(0)
        model = DlirlModel(data.schema, DlirlConfig(encoder=enc)).eval()
        fig["recalibration"] = r = bench_recalibration(model, args.threads)
        print(f"recalibrate  encoder={enc:5s}: {r['wall_s']:6.2f} s wall | {r['cpu_s']:5.2f} s CPU "
              f"for 2,000 samples (40 vehicles; prior auto, no bootstrap; Adam steps "
              f"{r['steps']}, "
              f"{r['parameters']} parameters)")
        fig["inference"] = i = bench_inference(model, args.threads)
        print(f"inference    encoder={enc:5s}: {i['decisions_per_s']:8,.0f} decisions/s | "
              f"{i['cpu_us_per_decision']:5.2f} us CPU/decision "
              f"({i['cpu_us_per_decision_at_threads']:5.2f} on {args.threads}; batch 4096, "
              "both axes)")
    result["load_average_end"] = os.getloadavg()[0]
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
