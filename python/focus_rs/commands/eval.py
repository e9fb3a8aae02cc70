"""`focus-rs eval RUN_DIR`: evaluate a trained run's final policy in the real environment."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any


@dataclass
class EvalConfig:
    """Settings of `focus-rs eval`.

    Attributes:
        run_dir: a directory written by `focus-rs train` (needs resolved.json and policy.pt).
        episodes: evaluation episodes.
        seed: seed of the episodes' resets.
        deterministic: use the policy's mean action (True) or sample (False).
    """

    run_dir: str
    episodes: int = 10
    seed: int = 12345
    deterministic: bool = True

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")


def evaluate_run(config: EvalConfig) -> dict[str, Any]:
    """Load the run's policy and return raw and normalised returns."""
    import numpy as np

    from focus_rs.algos.pipeline import _references, normalized
    from focus_rs.envs import make_env
    from focus_rs.policies.evaluation import evaluate_policy
    from focus_rs.policies.sac import SACAgent
    from focus_rs.utils.checkpoint import load_checkpoint

    run_dir = Path(config.run_dir)
    resolved_path, policy_path = run_dir / "resolved.json", run_dir / "policy.pt"
    for path in (resolved_path, policy_path):
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: is {run_dir} a finished `focus-rs train` run?")
    resolved = json.loads(resolved_path.read_text())
    env_id = resolved["env_id"]
    state = load_checkpoint(policy_path, ("actor", "critic", "obs_dim", "act_dim", "config"))
    agent = SACAgent.from_state_dict(state)
    returns = evaluate_policy(make_env(env_id), agent.act, config.episodes, seed=config.seed, deterministic=config.deterministic)
    references = _references(env_id, resolved.get("dataset_metadata") or {})
    norm = normalized(returns, references)
    return {
        "run_dir": str(run_dir),
        "env_id": env_id,
        "episodes": config.episodes,
        "return_mean": float(np.mean(returns)),
        "return_std": float(np.std(returns)),
        "normalized_mean": float(np.mean(norm)),
        "normalized_std": float(np.std(norm)),
        "returns": [float(r) for r in returns],
        "config": asdict(config),
    }


def run(args: argparse.Namespace) -> int:
    config = EvalConfig(run_dir=args.run_dir, episodes=args.episodes, seed=args.seed, deterministic=not args.stochastic)
    out = evaluate_run(config)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(
            f"{out['run_dir']} on {out['env_id']}, {out['episodes']} episodes: return "
            f"{out['return_mean']:.1f} +- {out['return_std']:.1f}, normalised {out['normalized_mean']:.1f} +- {out['normalized_std']:.1f}"
        )
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("eval", help="evaluate a trained run's policy in the real environment", description=__doc__)
    parser.add_argument("run_dir", help="run directory written by focus-rs train")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes (default 10)")
    parser.add_argument("--seed", type=int, default=12345, help="seed of the episode resets")
    parser.add_argument("--stochastic", action="store_true", help="sample actions instead of the deterministic mean")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.set_defaults(func=run)
