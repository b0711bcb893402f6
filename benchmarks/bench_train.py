"""Training throughput, recalibration time and policy inference speed (issue 5).

    .venv/bin/python benchmarks/bench_train.py [--encoder paper|small|both] [--steps 60] [--no-training]

Training: samples/s of archetype training steps (batch 128, both axis networks, all losses,
Adam), learned cumulants. Recalibration: wall time of recalibrate(mode="w") on 2 % of a
100,000-sample culture (2,000 samples of 40 vehicles), Ψ and the cross-validation of the
prior included (prior="auto"). Inference: decisions/s of
DlirlPolicy.act at batch 4096 (both axes, deterministic). torch uses 2 threads.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from dlirl.features.samples import Samples
from dlirl.features.schema import DIRECTIONS, FeatureSchema
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.models.policy import Observation
from dlirl.train.dlirl import dlirl_loss, make_batch, recalibrate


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


def bench_training(encoder: str, steps: int, data: Samples) -> float:
    torch.manual_seed(0)
    model = DlirlModel(data.schema, DlirlConfig(encoder=encoder))
    b = make_batch(model, data)
    params = [p for n, p in model.named_parameters() if not n.endswith(".w")]
    opt = torch.optim.Adam(params, lr=1e-3, fused=True)
    order = torch.from_numpy(np.random.default_rng(0).permutation(len(data)))
    best = 0.0
    for rep in range(3):  # best of 3 runs of ``steps`` steps: the machine is shared
        t0 = time.perf_counter()
        for i in range(steps):
            j = (rep * steps + i) * 128 % (len(data) - 128)
            loss, _ = dlirl_loss(model, b.take(order[j:j + 128]))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        best = max(best, steps * 128 / (time.perf_counter() - t0))
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--encoder", choices=("paper", "small", "both"), default="both")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--no-training", action="store_true", help="skip the training figure")
    args = ap.parse_args()
    torch.set_num_threads(2)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"load average {os.getloadavg()[0]:.2f}")
    data = synthetic_samples(20_000)
    encoders = ("paper", "small") if args.encoder == "both" else (args.encoder,)
    for enc in () if args.no_training else encoders:
        print(f"training  encoder={enc:5s}: {bench_training(enc, args.steps, data):8,.0f} samples/s"
              " (batch 128, both axes, CE + MSE + ITD, Adam)")
    torch.manual_seed(0)
    for enc in encoders:
        model = DlirlModel(data.schema, DlirlConfig(encoder=enc)).eval()
        target = synthetic_samples(100_000, seed=1).select(np.arange(2_000))  # 2 % of 100,000
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            r = recalibrate(model, target, seed=0)
            times.append(time.perf_counter() - t0)
        steps = "+".join(str(h["steps"]) for h in r.meta["history"])
        print(f"recalibrate encoder={enc:5s}: {min(times):6.2f} s wall for 2,000 samples "
              f"(40 vehicles; prior auto: cross-validation + {steps} Adam steps, "
              f"{r.meta['trainable_parameters']} parameters)")
        pol = model.policy()
        s = synthetic_samples(4096, seed=2)
        obs = Observation(s.states, s.gaps, s.closing_speeds)
        pol.act(obs)
        best = 0.0
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(5):
                pol.act(obs)
            best = max(best, 5 * 4096 / (time.perf_counter() - t0))
        print(f"inference encoder={enc:5s}: {best:8,.0f} decisions/s (batch 4096, both axes)")


if __name__ == "__main__":
    main()
