"""`focus-rs sac`: train SAC online with periodic evaluation, checkpoints and a learning curve."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register the `sac` sub-command.

    Defaults live in `SACTrainConfig` alone; options left out stay None here and take the
    dataclass default in `run`, so building the parser never imports torch.
    """
    p = subparsers.add_parser(
        "sac",
        help="train SAC online (writes checkpoint.pt, learning_curve.csv/png)",
        description="Online SAC with periodic deterministic evaluation. Writes OUT/checkpoint.pt "
        "(atomic, at episode ends), OUT/learning_curve.csv and OUT/learning_curve.png.",
    )
    p.add_argument("--env", default=None, help="car, pendulum, or a registered Gymnasium id (default: SACTrainConfig.env)")
    p.add_argument("--steps", type=int, default=None, help="total environment steps (default: SACTrainConfig.steps)")
    p.add_argument("--seed", type=int, default=None, help="root seed (default: SACTrainConfig.seed)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--eval-every", type=int, default=None, help="steps between evaluations (default: SACTrainConfig.eval_every)")
    p.add_argument("--eval-episodes", type=int, default=None, help="episodes per evaluation (default: SACTrainConfig.eval_episodes)")
    p.add_argument("--start-steps", type=int, default=None, help="uniform random warm-up steps (default: SACTrainConfig.start_steps)")
    p.add_argument("--update-after", type=int, default=None, help="first gradient update once the buffer holds this many transitions (default: SACTrainConfig.update_after)")
    p.add_argument("--checkpoint-every", type=int, default=None, help="steps between checkpoints, 0: final only (default: SACTrainConfig.checkpoint_every)")
    p.add_argument("--stop-return", type=float, default=None, help="stop once a mean eval return reaches this")
    p.add_argument("--stop-score", type=float, default=None, help="stop once a mean normalised eval score reaches this")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: SACTrainConfig.torch_threads)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Build the `SACTrainConfig` from the arguments and train."""
    from focus_rs.policies.training import SACTrainConfig, train_sac

    given = {
        "env": args.env,
        "steps": args.steps,
        "seed": args.seed,
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "start_steps": args.start_steps,
        "update_after": args.update_after,
        "checkpoint_every": args.checkpoint_every,
        "stop_return": args.stop_return,
        "stop_score": args.stop_score,
        "torch_threads": args.threads,
    }
    config = SACTrainConfig(
        **{name: value for name, value in given.items() if value is not None}, progress=not args.no_progress
    )
    result = train_sac(config, args.out, resume=args.resume)
    last = result.curve[-1] if result.curve else None
    summary = {
        "env_id": result.env_id,
        "steps": result.step,
        "stopped_by": result.stopped_by,
        "last_eval": last,
        "out": str(Path(args.out).resolve()),
    }
    print(json.dumps(summary, indent=2))
    return 0
