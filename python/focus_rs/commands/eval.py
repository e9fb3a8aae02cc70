"""`focus-rs eval RUN_DIR`: evaluate a trained run's final policy in the real environment."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro

from focus_rs.cli import GeneratedCommand


@dataclass
class EvalConfig:
    """Settings of `focus-rs eval`.

    Attributes:
        run_dir: a directory written by `focus-rs train` (needs resolved.json and policy.pt).
        episodes: evaluation episodes.
        seed: seed of the episodes' resets.
        deterministic: use the policy's mean action (True) or sample (False).
    """

    run_dir: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="RUN_DIR")]
    episodes: int = 10
    seed: int = 12345
    deterministic: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.episodes, bool) or not isinstance(self.episodes, int) or self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")


def _policy_act(run_dir: Path, policy_path: Path) -> Any:
    """The run's policy as ``act(obs, deterministic)``: `focus_rs.load_policy` where available, else the SAC agent."""
    load_policy: Callable[..., Any] | None
    try:
        from focus_rs import load_policy
    except ImportError:
        load_policy = None
    if load_policy is not None:
        policy = load_policy(run_dir)
        return lambda obs, deterministic=True: policy.predict(obs, deterministic=deterministic)
    from focus_rs.policies.sac import SACAgent
    from focus_rs.utils.checkpoint import load_checkpoint

    state = load_checkpoint(policy_path, ("actor", "critic", "obs_dim", "act_dim", "config"))
    return SACAgent.from_state_dict(state).act


def evaluate_run(config: EvalConfig) -> dict[str, Any]:
    """Load the run's policy and return raw and normalised returns."""
    import numpy as np

    from focus_rs.algos.stages import reference_returns_for
    from focus_rs.envs import make_env
    from focus_rs.policies.evaluation import evaluate_policy
    from focus_rs.utils.io import read_json
    from focus_rs.utils.scores import normalized_score

    run_dir = Path(config.run_dir)
    resolved_path, policy_path = run_dir / "resolved.json", run_dir / "policy.pt"
    for path in (resolved_path, policy_path):
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: is {run_dir} a finished `focus-rs train` run?")
    resolved = read_json(resolved_path, "the run's")
    env_id = resolved.get("env_id") if isinstance(resolved, dict) else None
    if not isinstance(env_id, str):
        raise ValueError(f"{resolved_path} names no env_id; the file is not a focus-rs train record")
    act = _policy_act(run_dir, policy_path)
    returns = evaluate_policy(
        make_env(env_id), act, config.episodes, seed=config.seed, deterministic=config.deterministic
    )
    references = reference_returns_for(env_id, resolved.get("dataset_metadata") or {})
    norm = normalized_score(returns, references)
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


@dataclass
class EvalCommandConfig(EvalConfig):
    """Evaluate a trained run's policy in the real environment.

    Attributes:
        stochastic: sample actions instead of the deterministic mean.
        json: print the result as JSON.
    """

    deterministic: tyro.conf.Suppress[bool] = True
    stochastic: bool = False
    json: bool = False


def execute(parsed: EvalCommandConfig) -> int:
    config = EvalConfig(
        run_dir=parsed.run_dir, episodes=parsed.episodes, seed=parsed.seed, deterministic=not parsed.stochastic
    )
    out = evaluate_run(config)
    if parsed.json:
        print(json.dumps(out, indent=2))
    else:
        print(
            f"{out['run_dir']} on {out['env_id']}, {out['episodes']} episodes: return "
            f"{out['return_mean']:.1f} +- {out['return_std']:.1f}, normalised {out['normalized_mean']:.1f} "
            f"+- {out['normalized_std']:.1f}"
        )
    return 0


COMMAND = GeneratedCommand(
    name="eval",
    help="evaluate a trained run's policy in the real environment",
    configs=EvalCommandConfig,
    execute=execute,
    description=__doc__,
)
