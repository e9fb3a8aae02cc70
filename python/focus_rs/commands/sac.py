"""`focus-rs sac`: train SAC online with periodic evaluation, checkpoints and a learning curve."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register the `sac` sub-command."""
    from focus_rs.policies.training import SACTrainConfig

    d = SACTrainConfig()
    p = subparsers.add_parser(
        "sac",
        help="train SAC online (writes checkpoint.pt, learning_curve.csv/png)",
        description="Online SAC with periodic deterministic evaluation. Writes OUT/checkpoint.pt "
        "(atomic, at episode ends), OUT/learning_curve.csv and OUT/learning_curve.png.",
    )
    p.add_argument("--env", default=d.env, help="car, pendulum, or a registered Gymnasium id (default: %(default)s)")
    p.add_argument("--steps", type=int, default=d.steps, help="total environment steps (default: %(default)s)")
    p.add_argument("--seed", type=int, default=d.seed, help="root seed (default: %(default)s)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--eval-every", type=int, default=d.eval_every, help="steps between evaluations (default: %(default)s)")
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes, help="episodes per evaluation (default: %(default)s)")
    p.add_argument("--start-steps", type=int, default=d.start_steps, help="uniform random warm-up steps (default: %(default)s)")
    p.add_argument("--update-after", type=int, default=d.update_after, help="first gradient update once the buffer holds this many transitions (default: %(default)s)")
    p.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every, help="steps between checkpoints, 0: final only (default: %(default)s)")
    p.add_argument("--stop-return", type=float, default=None, help="stop once a mean eval return reaches this")
    p.add_argument("--stop-score", type=float, default=None, help="stop once a mean normalised eval score reaches this")
    p.add_argument("--threads", type=int, default=d.torch_threads, help="torch threads (default: %(default)s)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Build the `SACTrainConfig` from the arguments and train."""
    from focus_rs.policies.training import SACTrainConfig, train_sac

    config = SACTrainConfig(
        env=args.env,
        steps=args.steps,
        seed=args.seed,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        start_steps=args.start_steps,
        update_after=args.update_after,
        checkpoint_every=args.checkpoint_every,
        stop_return=args.stop_return,
        stop_score=args.stop_score,
        torch_threads=args.threads,
        progress=not args.no_progress,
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
