"""Environment steps per second: Toy Car Driving and InvertedPendulum-v5 (median of repeats).

Usage: ``OMP_NUM_THREADS=1 python benches/bench_envs.py [--steps 5000] [--repeats 5]``.
Each repeat steps the env ``--steps`` times with uniform random actions drawn beforehand
(seeded), resetting at episode ends; resets are part of the timed loop as in data collection.
Also times the vectorised termination rules on a batch of 100,000 next states.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time

import numpy as np


@dataclasses.dataclass
class BenchEnvsConfig:
    """Options of this benchmark."""

    steps: int = 5000  #: env steps per repeat
    repeats: int = 5  #: timed repeats; the median is reported
    seed: int = 0  #: seed of the actions and of the first reset
    batch: int = 100_000  #: batch size for the termination-rule timing


def _steps_per_second(env, steps: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    actions = rng.uniform(low, high, size=(steps, *env.action_space.shape)).astype(env.action_space.dtype)
    env.reset(seed=seed)
    start = time.perf_counter()
    for k in range(steps):
        _, _, terminated, truncated, _ = env.step(actions[k])
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def run(config: BenchEnvsConfig) -> dict[str, float]:
    """Median steps/s per env (wrapped by gymnasium.make and unwrapped) and termination rows/s."""
    from focus_rs.envs import make_env, termination_fn

    results: dict[str, float] = {}
    for name in ("car", "pendulum"):
        for label, unwrap in (("make", False), ("unwrapped", True)):
            env = make_env(name)
            target = env.unwrapped if unwrap else env
            _steps_per_second(target, min(500, config.steps), config.seed)  # warm-up
            rates = [_steps_per_second(target, config.steps, config.seed + r) for r in range(config.repeats)]
            results[f"{name}_{label}_steps_per_s"] = float(np.median(rates))
            env.close()
    rng = np.random.default_rng(config.seed)
    for name, dim in (("car", 6), ("pendulum", 4)):
        fn = termination_fn(name)
        nxt = rng.normal(size=(config.batch, dim))
        times = []
        for _ in range(config.repeats):
            start = time.perf_counter()
            fn(None, None, nxt)
            times.append(time.perf_counter() - start)
        results[f"{name}_termination_rows_per_s"] = float(config.batch / np.median(times))
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    defaults = BenchEnvsConfig()
    parser.add_argument("--steps", type=int, default=defaults.steps)
    parser.add_argument("--repeats", type=int, default=defaults.repeats)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    args = parser.parse_args()
    config = BenchEnvsConfig(steps=args.steps, repeats=args.repeats, seed=args.seed)
    if config.steps < 1 or config.repeats < 1:
        raise ValueError(f"--steps and --repeats must be >= 1, got {config.steps} and {config.repeats}")
    results = run(config)
    print(json.dumps({"config": dataclasses.asdict(config), "machine": platform.processor() or platform.machine(), "results": results}, indent=1))


if __name__ == "__main__":
    main()
