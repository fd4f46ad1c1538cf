"""Time UFONet on this CPU: parameters, predict latency (1 and 2 threads), peak memory, training speed.

    .venv/bin/python bench/policy_speed.py            # tiny and paper, 50 predict runs each
    .venv/bin/python bench/policy_speed.py --runs 5 --presets tiny

Baseline in the same process: the same config with the spconv backbone (``backend`` column), so the
ratio holds even when other processes share the CPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import time

import numpy as np
import torch

from policy import PRESETS, Observation, Policy, UFONet, sample_points


def garment(seed: int, points: int = 30000) -> np.ndarray:
    """A wrinkled 0.5 m x 0.6 m sheet on the table, world frame."""
    rng = np.random.default_rng(seed)
    u, v = rng.random(points), rng.random(points)
    z = 0.01 + 0.01 * np.sin(12 * u) * np.cos(9 * v)
    return np.stack([(u - 0.5) * 0.5, (v - 0.5) * 0.6, z], axis=1).astype(np.float32)


def predict_latency(policy: Policy, runs: int) -> tuple[float, float]:
    obs = Observation(garment(0))
    policy.predict(obs, seed=0)  # warm-up: numba and allocator
    times = []
    for i in range(runs):
        t0 = time.perf_counter()
        policy.predict(obs, seed=i)
        times.append(time.perf_counter() - t0)
    return float(np.percentile(times, 50) * 1e3), float(np.percentile(times, 95) * 1e3)


def train_rate(model: UFONet, steps: int, batch: int = 8) -> float:
    """Samples/s of forward + backward on a NOCS + classification loss."""
    from learner.losses import ufonet_losses

    cfg = model.config
    xyz = torch.from_numpy(np.stack([c[sample_points(c, cfg, rng=i)] for i, c in
                                     enumerate(garment(i) for i in range(batch))]))
    targets = {"nocs": torch.rand(batch, cfg.num_points, 3), "action": torch.zeros(batch, dtype=torch.long),
               "smoothed": torch.zeros(batch)}
    model.train()
    ufonet_losses(model({"xyz": xyz}), targets)["total"].backward()
    t0 = time.perf_counter()
    for _ in range(steps):
        model.zero_grad()
        ufonet_losses(model({"xyz": xyz}), targets)["total"].backward()
    model.eval()
    return batch * steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=50, help="predict calls per measurement")
    parser.add_argument("--train-steps", type=int, default=3)
    parser.add_argument("--presets", nargs="+", default=["tiny", "paper"], choices=sorted(PRESETS))
    parser.add_argument("--backends", nargs="+", default=["torch", "spconv"])
    args = parser.parse_args()
    print(f"{'preset':6} {'backend':7} {'params':>9} {'thr':>3} {'p50 ms':>8} {'p95 ms':>8} "
          f"{'train/s':>8} {'peak RSS MB':>11}")
    for name in args.presets:
        p50_by_backend = {}
        for backend in args.backends:
            torch.manual_seed(0)
            model = UFONet(dataclasses.replace(PRESETS[name], backbone=backend))
            params = sum(p.numel() for p in model.parameters())
            policy = Policy(model)
            for threads in (1, 2):
                torch.set_num_threads(threads)
                p50, p95 = predict_latency(policy, args.runs)
                rate = train_rate(model, args.train_steps) if threads == 2 else float("nan")
                peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
                p50_by_backend[(backend, threads)] = p50
                print(f"{name:6} {backend:7} {params:9,d} {threads:3d} {p50:8.1f} {p95:8.1f} "
                      f"{rate:8.2f} {peak:11.0f}", flush=True)
        for threads in (1, 2):
            if ("torch", threads) in p50_by_backend and ("spconv", threads) in p50_by_backend:
                ratio = p50_by_backend[("spconv", threads)] / p50_by_backend[("torch", threads)]
                print(f"{name}: spconv / torch predict p50 at {threads} thread(s) = {ratio:.2f}")


if __name__ == "__main__":
    main()
