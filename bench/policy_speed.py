"""Time UFONet on this CPU: parameters, predict latency (1 and 2 threads), peak memory, training speed.

    .venv/bin/python -m bench.policy_speed            # tiny and paper, 50 predict runs each
    .venv/bin/python -m bench.policy_speed --runs 5 --presets tiny

Baseline in the same process: each preset is timed with both convolution backends (``backend``
column), interleaved run by run, so their ratio holds even when other processes share the CPU.
The load average is printed with the table: absolute figures on a loaded machine are pessimistic.

OpenMP's threads spin while they wait for work; when other processes hold a core, the spinning thread
starves the working one (measured here: tiny training at 2 threads 0.7 samples/s spinning, 9 passive).
So this script asks for passive waiting before torch loads OpenMP; the worker and learner should run
with ``OMP_WAIT_POLICY=PASSIVE`` in their environment too.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # must precede the torch import below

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


def predict_latencies(policies: dict[str, Policy], runs: int) -> dict[str, tuple[float, float]]:
    """p50 and p95 ms of ``predict`` (preprocessing to numpy) per policy, calls interleaved."""
    obs = Observation(garment(0))
    for policy in policies.values():
        policy.predict(obs, seed=0)  # warm-up: numba and allocator
    times: dict[str, list[float]] = {name: [] for name in policies}
    for i in range(runs):
        for name, policy in policies.items():
            t0 = time.perf_counter()
            policy.predict(obs, seed=i)
            times[name].append(time.perf_counter() - t0)
    return {name: (float(np.percentile(t, 50) * 1e3), float(np.percentile(t, 95) * 1e3))
            for name, t in times.items()}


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


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=50, help="predict calls per measurement")
    parser.add_argument("--train-steps", type=int, default=3)
    parser.add_argument("--train-threads", type=int, default=2)
    parser.add_argument("--presets", nargs="+", default=["tiny", "paper"], choices=sorted(PRESETS))
    parser.add_argument("--backends", nargs="+", default=["spconv", "torch"], choices=["spconv", "torch"])
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; "
          f"OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']}")
    print(f"{'preset':6} {'backend':7} {'params':>9} {'thr':>3} {'p50 ms':>8} {'p95 ms':>8} "
          f"{'ratio':>5} {'train/s':>8} {'peak RSS MB':>11}")
    for name in args.presets:
        models = {}
        for backend in args.backends:
            torch.manual_seed(0)
            models[backend] = UFONet(dataclasses.replace(PRESETS[name], backbone=backend))
        policies = {backend: Policy(model) for backend, model in models.items()}
        base = args.backends[0]
        for threads in (1, 2):
            torch.set_num_threads(threads)
            latency = predict_latencies(policies, args.runs)
            for backend, model in models.items():
                p50, p95 = latency[backend]
                params = sum(p.numel() for p in model.parameters())
                print(f"{name:6} {backend:7} {params:9,d} {threads:3d} {p50:8.1f} {p95:8.1f} "
                      f"{p50 / latency[base][0]:5.2f} {'':>8} {peak_rss_mb():11.0f}", flush=True)
        torch.set_num_threads(args.train_threads)
        for backend, model in models.items():
            rate = train_rate(model, args.train_steps)
            print(f"{name:6} {backend:7} {'':>9} {args.train_threads:3d} {'':>8} {'':>8} {'':>5} "
                  f"{rate:8.2f} {peak_rss_mb():11.0f}", flush=True)
    print(f"ratio: predict p50 / the {args.backends[0]} backend's, same preset and threads, same process; "
          f"train/s: batch 8 forward + backward; load average now {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
