"""`focus-rs demo`: the whole FOCUS story on the toy car, on embedded defaults, in minutes.

1. make a small random dataset of the car on the spot;
2. discover the causal structure with the KCI sweep and print it beside the true mask;
3. train FOCUS (learned mask) and plain MOPO (all-ones mask) on a small budget;
4. evaluate both and the uniform random policy in the real car; write plots to ./focus-demo/.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from focus_rs.cli import GeneratedCommand


@dataclass
class DemoConfig:
    """Settings of `focus-rs demo` (the defaults finish in under 10 minutes on 2 CPU cores).

    Attributes:
        out: folder for the plots, the two run directories and summary.json.
        seed: root seed (dataset, structure, models, SAC, evaluation).
        dataset_size: transitions of the random car dataset made on the spot.
        structure_samples: transitions the KCI sweep runs on (2000, as the train presets: with the
            calibrated test the car's mask is more accurate at 2000 than at 1000 rows).
        per_output_hidden_dim: hidden width of each per-output network of the world models.
        model_max_epochs: cap on world-model training epochs.
        model_max_seconds: optional cap on world-model training time (None: epochs only, so the
            result does not depend on machine load).
        epochs: MOPO epochs (one evaluation each).
        steps_per_epoch: SAC gradient steps per epoch.
        rollout_batch_size: model rollout starts per round.
        eval_episodes: evaluation episodes (deterministic actions).
        progress: show progress bars.
        extra: further TrainConfig overrides for both runs (nested dicts), e.g. for tests.
    """

    out: str = "focus-demo"
    seed: int = 0
    dataset_size: int = 20_000
    structure_samples: int = 2000
    per_output_hidden_dim: int = 48
    model_max_epochs: int = 30
    model_max_seconds: float | None = None
    epochs: int = 5
    steps_per_epoch: int = 1000
    rollout_batch_size: int = 2000
    eval_episodes: int = 10
    progress: bool = True
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in (
            "dataset_size",
            "structure_samples",
            "epochs",
            "steps_per_epoch",
            "rollout_batch_size",
            "eval_episodes",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"demo {name} must be >= 1, got {getattr(self, name)}")


# The car's state (d, v, v_x, v_y, p_x, p_y) and action, as in spec car-v0.
CAR_VARIABLES = ("d", "v", "v_x", "v_y", "p_x", "p_y", "a")


def format_masks(learned: np.ndarray, truth: np.ndarray, input_names: list[str], output_names: list[str]) -> str:
    """Learned and true masks side by side; '!' marks a cell where they differ."""
    width = max(len(n) for n in output_names) + 2
    head = " " * 6 + "".join(n.rjust(width) for n in output_names)
    lines = [f"{'learned':<{6 + width * len(output_names)}}   true", head + "   " + head.strip()]
    for i, name in enumerate(input_names):
        left = "".join(("1" if learned[i, j] else ".").rjust(width) for j in range(len(output_names)))
        right = " ".join(
            ("1" if truth[i, j] else ".") + ("!" if learned[i, j] != truth[i, j] else " ")
            for j in range(len(output_names))
        )
        lines.append(f"{name:<6}{left}   {right}")
    return "\n".join(lines)


def random_policy_returns(env_id: str, episodes: int, seed: int) -> np.ndarray:
    """Returns of the uniform random policy (seeded action draws)."""
    from focus_rs.envs import make_env
    from focus_rs.policies.evaluation import evaluate_policy
    from focus_rs.utils.seeding import numpy_generator

    env = make_env(env_id)
    rng = numpy_generator(seed, "demo", "random_policy")
    low, high = env.action_space.low, env.action_space.high
    return evaluate_policy(env, lambda obs: rng.uniform(low, high), episodes, seed=seed, deterministic=True)


def run_demo(config: DemoConfig) -> dict[str, Any]:
    """Run the demo; returns the summary written to ``out/summary.json``."""
    import focus_rs
    from focus_rs.algos.pipeline import build_config, mask_accuracy, run_pipeline
    from focus_rs.algos.stages import reference_returns_for
    from focus_rs.data import make_dataset
    from focus_rs.envs import resolve_env_id, true_mask
    from focus_rs.utils.curves import plot_learning_curves
    from focus_rs.utils.io import atomic_write_json
    from focus_rs.utils.scores import normalized_score
    from focus_rs.utils.seeding import derive_seed

    start = time.perf_counter()
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    env_id = resolve_env_id("car")
    print(f"[1/4] making a random car dataset ({config.dataset_size} transitions, seed {config.seed})")
    ds = make_dataset("car", "random", size=config.dataset_size, seed=config.seed)

    print(f"[2/4] discovering the causal structure (KCI, {config.structure_samples} transitions)")
    t0 = time.perf_counter()
    rng = np.random.default_rng(derive_seed(config.seed, "demo", "structure_rows"))
    rows = rng.choice(len(ds), size=min(config.structure_samples, len(ds)), replace=False)
    structure = focus_rs.discover_structure(
        np.asarray(ds.observations)[rows],
        np.asarray(ds.actions)[rows],
        np.asarray(ds.next_observations)[rows],
        seed=derive_seed(config.seed, "structure"),
        progress=config.progress,
        names=CAR_VARIABLES,
    )
    structure_seconds = time.perf_counter() - t0
    learned = np.asarray(structure.mask, dtype=bool)
    truth = np.asarray(true_mask(env_id), dtype=bool)
    accuracy = mask_accuracy(learned, truth)
    structure.save(out / "structure.json")
    structure.plot(out / "structure.png")
    names_in = list(getattr(structure, "input_names", [f"x{i}" for i in range(learned.shape[0])]))
    names_out = list(getattr(structure, "target_names", [f"y{j}" for j in range(learned.shape[1])]))
    print(format_masks(learned, truth, names_in, names_out))
    print(
        f"structure accuracy {100 * accuracy:.1f}% ({int(learned.sum())} edges learned, {int(truth.sum())} true) "
        f"in {structure_seconds:.0f} s"
    )

    overrides = {
        "seed": config.seed,
        "dataset": "car-random (demo, in memory)",
        "progress": config.progress,
        "world_model": {
            "per_output_hidden_dim": config.per_output_hidden_dim,
            "max_epochs": config.model_max_epochs,
            "max_train_seconds": config.model_max_seconds,
        },
        "mopo": {
            "epochs": config.epochs,
            "steps_per_epoch": config.steps_per_epoch,
            "rollout_batch_size": config.rollout_batch_size,
            "eval_episodes": config.eval_episodes,
        },
        **config.extra,
    }
    results = {}
    for step, algo in ((3, "focus"), (4, "mopo")):
        print(f"[{step}/4] training {algo.upper()} ({config.epochs} x {config.steps_per_epoch} SAC steps)")
        algo_overrides = dict(overrides, algo=algo, out=str(out / algo))
        if algo == "focus":
            algo_overrides["structure"] = {"mask": learned.astype(int).tolist()}
        run_config = build_config("cpu", algo_overrides)
        # The demo owns its run folders: a previous demo's runs are replaced, not resumed.
        shutil.rmtree(out / algo, ignore_errors=True)
        results[algo] = run_pipeline(run_config, dataset_obj=ds)
        r = results[algo]
        print(
            f"      {algo.upper()}: final return {r.final_return_mean:.1f} +- {r.final_return_std:.1f} "
            f"(normalised {r.final_normalized_mean:.1f})"
        )

    random_returns = random_policy_returns(
        env_id, config.eval_episodes, derive_seed(config.seed, "demo", "random_eval")
    )
    references = reference_returns_for(env_id, dict(getattr(ds, "metadata", {}) or {}))
    plot_learning_curves(
        {"FOCUS": results["focus"].metrics, "MOPO": results["mopo"].metrics},
        out / "learning_curves.png",
        "FOCUS vs MOPO on car-random (demo budget)",
        references,
        eval_episodes=config.eval_episodes,
    )
    summary = {
        "structure_accuracy": accuracy,
        "structure_seconds": structure_seconds,
        "learned_mask": learned.astype(int).tolist(),
        "random_policy_return_mean": float(random_returns.mean()),
        "random_policy_return_std": float(random_returns.std()),
        **{
            f"{algo}_final_return_{stat}": getattr(results[algo], f"final_return_{stat}")
            for algo in results
            for stat in ("mean", "std")
        },
        **{f"{algo}_final_normalized_mean": results[algo].final_normalized_mean for algo in results},
        "wall_seconds": time.perf_counter() - start,
        "config": asdict(config),
    }
    atomic_write_json(summary, out / "summary.json")
    print()
    print(f"{'policy':<8}{f'return ({config.eval_episodes} episodes)':>24}{'normalised':>12}")
    for name, mean, std, norm in (
        (
            "random",
            random_returns.mean(),
            random_returns.std(),
            float(np.mean(normalized_score(random_returns, references))),
        ),
        (
            "FOCUS",
            results["focus"].final_return_mean,
            results["focus"].final_return_std,
            results["focus"].final_normalized_mean,
        ),
        (
            "MOPO",
            results["mopo"].final_return_mean,
            results["mopo"].final_return_std,
            results["mopo"].final_normalized_mean,
        ),
    ):
        print(f"{name:<8}{f'{mean:.1f} +- {std:.1f}':>24}{norm:>12.1f}")
    print(
        f"\nplots: {out / 'structure.png'}, {out / 'learning_curves.png'}; runs: {out / 'focus'}, {out / 'mopo'} "
        f"({summary['wall_seconds']:.0f} s)"
    )
    print(
        "next: focus-rs train --algo focus --dataset focus_rs/car-random-v0 --seed 0 --out runs/car-focus-s0\n"
        "      focus-rs train --algo mopo  --dataset focus_rs/car-random-v0 --seed 0 --out runs/car-mopo-s0\n"
        "      focus-rs eval runs/car-focus-s0 --episodes 10"
    )
    return summary


def execute(config: DemoConfig) -> int:
    run_demo(config)
    return 0


COMMAND = GeneratedCommand(
    name="demo",
    help="the FOCUS demo on the toy car (under 10 minutes on 2 cores)",
    configs=DemoConfig,
    execute=execute,
    description=__doc__,
)
