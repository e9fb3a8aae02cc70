"""Does the world model's early stop set the scale of MOPO's penalty? Refit a run's model and see.

Refits the world model of a saved run (``focus-rs train --out RUN``: same settings, mask, reward
mask and seed, on the run's dataset) twice with one torch thread: once as the run did (which must
give the saved model's weights bit for bit, or the script says so), and once with the early stop
replaced by a fixed number of gradient steps (``--steps``; e.g. another seed's count). For each
it reports the fit's epochs and steps, the mean elite validation MSE, MOPO's penalty on dataset
states split into state and reward heads, and the reward head's prediction and spread on the
dataset's terminal transitions.

Usage:
    python scripts/diagnostics/early_stop_penalty.py RUNS/focus__car-medium-replay-v0__s101 \
        --steps 4672 --json early_stop.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from focus_rs.algos.diagnostics import penalty_breakdown, selection_start_rows
from focus_rs.data import TransitionDataset, load_dataset
from focus_rs.utils.threads import pinned_torch_threads
from focus_rs.world_models import EnsembleDynamics, WorldModelConfig

DATASET_ROWS = 1000


@torch.inference_mode()
def reward_logvar_at_bound(model: EnsembleDynamics, observations: Any, actions: Any) -> dict[str, float]:
    """How often the elites' reward log-variance sits at its learned upper bound (within 0.05).

    There the soft clamp is flat, so the head no longer moves that row's variance and its std is
    the bound's, ``exp(max_logvar / 2)``, whatever the row.
    """
    model.eval()
    _, logvar = model(
        torch.as_tensor(np.asarray(observations), dtype=torch.float32),
        torch.as_tensor(np.asarray(actions), dtype=torch.float32),
        model.elites,
    )
    bound = float(model.max_logvar[-1])
    reward = logvar[..., -1].numpy()
    return {
        "reward_max_logvar": bound,
        "reward_logvar_median": float(np.median(reward)),
        "reward_logvar_at_bound_fraction": float((reward > bound - 0.05).mean()),
    }


def describe(model: EnsembleDynamics, data: TransitionDataset, fit: dict[str, Any]) -> dict[str, Any]:
    n = len(data.observations)
    actions = np.asarray(data.actions).reshape(n, -1)
    rows = selection_start_rows(n, DATASET_ROWS)
    penalty = penalty_breakdown(model, data.observations[rows], actions[rows]).summary()
    out: dict[str, Any] = {
        "epochs": int(fit["epochs"]),
        "gradient_steps": int(fit["gradient_steps"]),
        "elite_holdout_mse": float(np.mean([fit["holdout_mse"][e] for e in fit["elites"]])),
        "penalty_on_dataset": penalty["penalty_total_mean"],
        "penalty_state_on_dataset": penalty["penalty_state_mean"],
        "penalty_reward_on_dataset": penalty["penalty_reward_mean"],
    }
    out.update(reward_logvar_at_bound(model, data.observations[rows], actions[rows]))
    history = fit["history"]
    best = int(np.argmin([h["holdout_mse"] for h in history]))
    # The fit keeps each member's best-validation weights, so where the minimum lies says which
    # epoch's weights were kept.
    out["holdout_mse_first_best_last"] = [
        history[0]["holdout_mse"],
        history[best]["holdout_mse"],
        history[-1]["holdout_mse"],
    ]
    out["best_holdout_epoch"] = best + 1
    ends = np.flatnonzero(np.asarray(data.terminals, bool))
    if ends.size:
        pred = model.predict(np.asarray(data.observations)[ends], actions[ends])
        out["terminal_reward_mean"] = float(np.asarray(data.rewards)[ends].mean())
        out["terminal_reward_predicted_mean"] = float(pred.reward_mean.mean())
        out["terminal_reward_std_mean"] = float(pred.member_std[:, :, -1].max(axis=0).mean())
    return out


def refit(saved: EnsembleDynamics, config: WorldModelConfig, data: TransitionDataset) -> tuple[EnsembleDynamics, dict]:
    model = EnsembleDynamics(
        saved.obs_dim, saved.act_dim, config, mask=saved.mask, reward_mask=saved.reward_mask, seed=saved.seed
    )
    start = time.process_time()
    fit = model.fit(data.observations, data.actions, data.next_observations, data.rewards)
    report = dataclasses.asdict(fit)
    report["cpu_seconds"] = time.process_time() - start
    return model, report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("run", help="a finished run directory (resolved.json, world_model/)")
    parser.add_argument("--steps", type=int, required=True, help="gradient steps of the fit without the early stop")
    parser.add_argument("--json", default=None, help="also write the report here")
    args = parser.parse_args(argv)
    run = Path(args.run)
    if not (run / "resolved.json").is_file() or not (run / "world_model").is_dir():
        print(f"error: {run} is not a run directory with resolved.json and world_model/", file=sys.stderr)
        return 2
    if args.steps < 1:
        print(f"error: --steps must be >= 1, got {args.steps}", file=sys.stderr)
        return 2
    data = load_dataset(json.loads((run / "resolved.json").read_text())["config"]["dataset"])
    with pinned_torch_threads(1):
        saved = EnsembleDynamics.load(run / "world_model")
        again, again_fit = refit(saved, saved.config, data)
        pairs = zip(saved.state_dict().values(), again.state_dict().values(), strict=True)
        same = all(torch.equal(a, b) for a, b in pairs)
        # Only the gradient-step cap stops this fit: the early stop never fires.
        fixed = dataclasses.replace(saved.config, max_epochs_since_update=10**9, max_gradient_steps=args.steps)
        longer, longer_fit = refit(saved, fixed, data)
        report = {
            "run": str(run),
            "refit_reproduces_saved_model": same,
            "as_run": {**describe(again, data, again_fit), "cpu_seconds": again_fit["cpu_seconds"]},
            "fixed_steps": {**describe(longer, data, longer_fit), "cpu_seconds": longer_fit["cpu_seconds"]},
        }
    text = json.dumps(report, indent=1)
    print(text)
    if args.json is not None:
        Path(args.json).write_text(text + "\n")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
