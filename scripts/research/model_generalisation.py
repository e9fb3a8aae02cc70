"""How well saved world models predict other datasets: the paper's generalisation claim, per model.

    # the FOCUS and MOPO models fitted on car medium-replay, scored on their own data and on the
    # car's random and medium datasets (states the medium-replay policy rarely visits)
    python scripts/research/model_generalisation.py runs/car-mr-focus-s0 runs/car-mr-mopo-s0 \\
        --datasets focus_rs/car-medium-replay-v0 focus_rs/car-random-v0 focus_rs/car-medium-v0

For every (model, dataset) it draws `--rows` transitions (seeded, the same rows for every model)
and reports the mean-prediction error of the next state (summed over dimensions) and of the
reward, and the mean MOPO penalty (max over elites of the predicted std norm) on them. A model is
a run directory (its `world_model/`) or a directory saved by `EnsembleDynamics.save`.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from focus_rs.algos import training_arrays, world_model_dir
from focus_rs.data import load_dataset
from focus_rs.world_models import EnsembleDynamics


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", nargs="+", help="run directories or saved world models")
    parser.add_argument("--datasets", nargs="+", required=True, help="dataset ids or files to score on")
    parser.add_argument("--rows", type=int, default=4000, help="transitions drawn per dataset (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the row draw (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default: %(default)s)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    models = {path: EnsembleDynamics.load(world_model_dir(path)) for path in args.models}
    print("| model | architecture | dataset | rows | next-state MSE | reward MSE | mean penalty |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for dataset_id in args.datasets:
        arrays = training_arrays(load_dataset(dataset_id))
        n = arrays["observations"].shape[0]
        rows = np.random.default_rng(args.seed).choice(n, min(args.rows, n), replace=False)
        obs, act, nxt, rew = (arrays[k][rows] for k in ("observations", "actions", "next_observations", "rewards"))
        for path, model in models.items():
            pred = model.predict(obs, act)
            state_mse = float(((np.asarray(pred.next_obs_mean) - nxt) ** 2).mean(axis=0).sum())
            reward_mse = float(((np.asarray(pred.reward_mean) - rew) ** 2).mean())
            print(
                f"| {path} | {model.architecture} | {dataset_id} | {len(rows)} | {state_mse:.4f} | {reward_mse:.3f} "
                f"| {float(np.mean(pred.penalty)):.3f} |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
