"""Where a run's MOPO penalty comes from, and its model's error along the policy's own rollouts.

For one saved run directory (``focus-rs train --out RUN``): rolls the run's final policy out in
the run's world model from dataset states (the run's horizon H), and reports the penalty split
into state heads and reward head, the termination rate per step, and the model's error against
the environment's noise-free dynamics on the visited states, and (``--episodes``) the critic's Q
on real-environment states against the discounted return the policy collects from them. With ``--compare OTHER_RUN`` the
other run's world model is evaluated on the SAME rollout states and actions (e.g. FOCUS's model
against MOPO's), so the two penalties are compared on equal ground, and the other run's policy is
rolled out in its own model as well.

Usage:
    python scripts/diagnostics/penalty_sources.py runs/focus-car-mr-0 --compare runs/mopo-car-mr-0 \
        --starts 5000 --seed 0 --json penalty_sources.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from focus_rs.algos.diagnostics import (
    compare_penalties,
    load_run,
    model_error_along_rollouts,
    policy_rollouts,
    value_overestimation,
)
from focus_rs.data import load_dataset
from focus_rs.envs import make_env, termination_fn


def _start_states(dataset: str, count: int, seed: int) -> np.ndarray:
    ds = load_dataset(dataset)
    obs = np.asarray(ds.observations, dtype=np.float32)
    obs = obs[np.isfinite(obs).all(axis=1)]
    rng = np.random.default_rng(seed)
    return obs[rng.integers(0, len(obs), size=min(count, len(obs)))]


def _run_report(run, starts: np.ndarray, seed: int, episodes: int) -> tuple[dict, object]:
    trace = policy_rollouts(run.agent, run.model, starts, run.rollout_horizon, termination_fn(run.env_id), seed=seed)
    report = {
        "env_id": run.env_id,
        "dataset": run.dataset,
        "rollout_horizon": run.rollout_horizon,
        "penalty_coef": run.penalty_coef,
        "rollouts": trace.summary(),
        "model_error_along_rollouts": model_error_along_rollouts(run.model, trace, run.env_id),
    }
    if episodes:
        env = make_env(run.env_id)
        try:
            report["value_overestimation"] = value_overestimation(run.agent, env, episodes=episodes, seed=seed)
        finally:
            env.close()
    return report, trace


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", help="run directory (world_model/, policy.pt, resolved.json)")
    parser.add_argument("--compare", default=None, help="a second run directory, evaluated on the first run's rollouts")
    parser.add_argument("--starts", type=int, default=5000, help="dataset start states (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=5, help="real-env episodes for Q against returns (0: skip)")
    parser.add_argument("--json", default=None, help="also write the report here")
    args = parser.parse_args(argv)

    run = load_run(args.run)
    starts = _start_states(run.dataset, args.starts, args.seed)
    report, trace = _run_report(run, starts, args.seed, args.episodes)
    out = {"run": str(args.run), **report}
    if args.compare is not None:
        other = load_run(args.compare)
        if (other.model.obs_dim, other.model.act_dim) != (run.model.obs_dim, run.model.act_dim):
            print(f"error: {args.compare} has another env's shapes than {args.run}", file=sys.stderr)
            return 2
        # The same visited states and actions through both models: each penalty on equal ground.
        same = compare_penalties({"run": run.model, "compare": other.model}, trace.observations, trace.actions)
        other_report, _ = _run_report(other, starts, args.seed, args.episodes)
        out["compare"] = {
            "run": str(args.compare),
            "penalty_on_run_rollouts": {name: b.summary() for name, b in same.items()},
            "penalty_ratio_compare_over_run": float(
                same["compare"].total.mean() / max(same["run"].total.mean(), 1e-12)
            ),
            "model_error_on_run_rollouts": model_error_along_rollouts(other.model, trace, run.env_id),
            "own_rollouts": other_report,
        }
    text = json.dumps(out, indent=1)
    print(text)
    if args.json is not None:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
