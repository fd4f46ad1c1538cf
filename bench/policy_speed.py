"""Time UFONet on this CPU: parameters, predict latency (1 and 2 threads), the pick/place points
head's share of it, peak memory, training speed.

    .venv/bin/python -m bench.policy_speed            # tiny and paper, 50 predict runs each
    .venv/bin/python -m bench.policy_speed --runs 5 --presets tiny

``points ms`` times the attention + offset head of every point action (``UFONet._action_points``
on the model's own dense features) interleaved with the predict calls, so its share of predict
holds even when other processes share the CPU. The load average is printed with the table:
absolute figures on a loaded machine are pessimistic.

OpenMP's threads spin while they wait for work; when other processes hold a core, the spinning thread
starves the working one (measured here: tiny training at 2 threads 0.7 samples/s spinning, 9 passive).
So every bench asks for passive waiting before torch loads OpenMP (``bench/__init__.py``), as
every ``foldloop`` command does.
"""

from __future__ import annotations

import os

import argparse
import resource
import time

import numpy as np
import torch

from policy import PRESETS, Observation, Policy, UFONet, keys, sample_points


def garment(seed: int, points: int = 30000) -> np.ndarray:
    """A wrinkled 0.5 m x 0.6 m sheet on the table, world frame."""
    rng = np.random.default_rng(seed)
    u, v = rng.random(points), rng.random(points)
    z = 0.01 + 0.01 * np.sin(12 * u) * np.cos(9 * v)
    return np.stack([(u - 0.5) * 0.5, (v - 0.5) * 0.6, z], axis=1).astype(np.float32)


def predict_latencies(policy: Policy, runs: int) -> tuple[float, float, float]:
    """p50 and p95 ms of ``predict`` (preprocessing to numpy) and p50 ms of the points head alone."""
    obs = Observation(garment(0))
    policy.predict(obs, seed=0)  # warm-up: allocator
    xyz = torch.from_numpy(obs.xyz[sample_points(obs.xyz, policy.config, rng=0)])[None]
    with torch.inference_mode():
        dense = policy.model({keys.XYZ: xyz})[keys.DENSE]
    predict, head = [], []
    for i in range(runs):
        t0 = time.perf_counter()
        policy.predict(obs, seed=i)
        t1 = time.perf_counter()
        with torch.inference_mode():
            policy.model._action_points(dense, xyz)
        predict.append(t1 - t0)
        head.append(time.perf_counter() - t1)
    return (float(np.percentile(predict, 50) * 1e3), float(np.percentile(predict, 95) * 1e3),
            float(np.percentile(head, 50) * 1e3))


def train_rate(model: UFONet, steps: int, batch: int = 8) -> float:
    """Samples/s of forward + backward on a NOCS + classification loss."""
    from learner.losses import ufonet_losses

    cfg = model.config
    xyz = torch.from_numpy(np.stack([c[sample_points(c, cfg, rng=i)] for i, c in
                                     enumerate(garment(i) for i in range(batch))]))
    targets = {keys.NOCS_TARGET: torch.rand(batch, cfg.num_points, 3),
               keys.ACTION: torch.zeros(batch, dtype=torch.long), keys.SMOOTHED: torch.zeros(batch)}
    model.train()
    ufonet_losses(model({keys.XYZ: xyz}), targets)["total"].backward()
    t0 = time.perf_counter()
    for _ in range(steps):
        model.zero_grad()
        ufonet_losses(model({keys.XYZ: xyz}), targets)["total"].backward()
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
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; "
          f"OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']}")
    print(f"{'preset':6} {'params':>9} {'thr':>3} {'p50 ms':>8} {'p95 ms':>8} {'points ms':>9} "
          f"{'train/s':>8} {'peak RSS MB':>11}")
    for name in args.presets:
        torch.manual_seed(0)
        model = UFONet(PRESETS[name])
        params = sum(p.numel() for p in model.parameters())
        for threads in (1, 2):
            torch.set_num_threads(threads)
            p50, p95, head = predict_latencies(Policy(model), args.runs)
            print(f"{name:6} {params:9,d} {threads:3d} {p50:8.1f} {p95:8.1f} {head:9.2f} {'':>8} "
                  f"{peak_rss_mb():11.0f}", flush=True)
        torch.set_num_threads(args.train_threads)
        rate = train_rate(model, args.train_steps)
        print(f"{name:6} {'':>9} {args.train_threads:3d} {'':>8} {'':>8} {'':>9} {rate:8.2f} "
              f"{peak_rss_mb():11.0f}", flush=True)
    print(f"points ms: p50 of the pick/place points head alone, timed between the predict calls; "
          f"train/s: batch 8 forward + backward; load average now {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
