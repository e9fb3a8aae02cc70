"""SAC throughput on this machine: gradient updates per second (batch 256, 2 x 256 MLPs) and
action selection per second, for the car (6-d obs, 1-d action) and InvertedPendulum (4-d, 1-d).

Usage: OMP_NUM_THREADS=1 python benches/bench_sac.py [--repeats 5] [--updates 200] [--threads 1]
Prints the median over repeats (after one warm-up repeat).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from focus_rs.policies import ReplayBuffer, SACAgent, SACConfig

SHAPES = {"car": (6, 1, 1.0), "pendulum": (4, 1, 3.0)}


def bench(obs_dim: int, act_dim: int, bound: float, updates: int, repeats: int) -> tuple[float, float]:
    agent = SACAgent(obs_dim, act_dim, -bound, bound, SACConfig(), seed=0)
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(obs_dim, act_dim, 20_000, seed=0)
    n = 20_000
    buffer.add_batch(rng.normal(size=(n, obs_dim)), rng.uniform(-bound, bound, (n, act_dim)), rng.normal(size=n),
                     rng.normal(size=(n, obs_dim)), rng.random(n) < 0.01)
    update_rates, act_rates = [], []
    obs = rng.normal(size=obs_dim)
    for r in range(repeats + 1):
        t = time.perf_counter()
        for _ in range(updates):
            agent.update(buffer.sample(256))
        u = updates / (time.perf_counter() - t)
        t = time.perf_counter()
        for _ in range(1000):
            agent.act(obs)
        a = 1000 / (time.perf_counter() - t)
        if r:  # the first repeat warms up allocators and caches
            update_rates.append(u)
            act_rates.append(a)
    return statistics.median(update_rates), statistics.median(act_rates)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--updates", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), batch 256, hidden (256, 256); median of {args.repeats}")
    for name, (obs_dim, act_dim, bound) in SHAPES.items():
        ups, aps = bench(obs_dim, act_dim, bound, args.updates, args.repeats)
        print(f"{name:9s} updates/s {ups:8.1f}   act() calls/s {aps:8.0f}")


if __name__ == "__main__":
    main()
