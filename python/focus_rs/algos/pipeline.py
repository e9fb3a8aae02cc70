"""The FOCUS / MOPO pipeline: structure -> world model -> MOPO into a run directory (the composition root).

FOCUS = stage 1 `discover_structure` on the dataset (or a given mask) + stage 2 MOPO with the
causal world model. Plain MOPO = the same pipeline with the all-ones mask (same per-output
architecture, so the two differ only by the mask), or the classic shared network with
``world_model_architecture="shared"``.

The parts: `focus_rs.algos.config` (TrainConfig, presets, per-dataset defaults, loading and
checking values), `focus_rs.algos.run_dir` (the run directory's files, lock and TensorBoard; its
docstring lists the layout), `focus_rs.algos.stages` (the three stages). A run killed at any point
continues with ``resume=True`` from the last finished stage / epoch, after checking that the config
and the dataset's content are the ones the run started with.
"""

from __future__ import annotations

import dataclasses
import time
import typing
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from focus_rs.algos.config import (
    ALGOS,
    DATASET_DEFAULTS,
    PRESETS,
    ConfigError,
    StructureSettings,
    TrainConfig,
    build_config,
    config_differences,
    config_from_dict,
    config_json,
    describe_differences,
    merge_dicts,
    preset_values,
    resolve_rollout_settings,
)
from focus_rs.algos.run_dir import CHECKPOINT_FORMAT, CHECKPOINT_KEYS, RunDirectory
from focus_rs.algos.stages import (
    PreparedData,
    discover_mask,
    mask_accuracy,
    prepare,
    reference_returns_for,
    stage_mask,
    stage_policy,
    stage_world_model,
    training_arrays,
    world_model_dir,
)
from focus_rs.utils.curves import plot_learning_curves
from focus_rs.utils.io import discarded_if_nothing_recorded
from focus_rs.utils.logs import RUN_LOG, get_logger, run_log
from focus_rs.utils.scores import normalized_score as normalized
from focus_rs.utils.threads import pinned_torch_threads

__all__ = [
    "ALGOS",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_KEYS",
    "DATASET_DEFAULTS",
    "PRESETS",
    "ConfigError",
    "StructureSettings",
    "TrainConfig",
    "TrainResult",
    "build_config",
    "config_differences",
    "config_from_dict",
    "config_json",
    "discover_mask",
    "mask_accuracy",
    "merge_dicts",
    "normalized",
    "plot_learning_curves",
    "preset_values",
    "resolve_rollout_settings",
    "run_pipeline",
    "train",
    "training_arrays",
    "world_model_dir",
]

_log = get_logger("focus_rs.train")


@dataclass
class TrainResult:
    """What a finished `train` call produced.

    Attributes:
        algo, env_id: what was trained, on which environment.
        run_dir: the run directory (None when ``out`` was None).
        mask: the mask the world model used (n_s + n_a, n_s).
        mask_accuracy: fraction of cells equal to the env's true mask (None if unknown).
        final_return_mean, final_return_std: last evaluation, raw return.
        final_normalized_mean, final_normalized_std: the same, normalised (0 random, 100 expert).
        metrics: one dict per epoch.
        wall_seconds: total time.
        policy: the trained policy (`focus_rs.policies.Policy` where available, else the SAC agent),
            also when ``out`` is None.
    """

    algo: str
    env_id: str
    run_dir: str | None
    mask: np.ndarray
    mask_accuracy: float | None
    final_return_mean: float
    final_return_std: float
    final_normalized_mean: float
    final_normalized_std: float
    metrics: list[dict[str, float]]
    wall_seconds: float
    policy: Any = None


# Kept for callers of the earlier private name (the demo, benches).
_references = reference_returns_for


def train(
    algo: str = "focus",
    dataset: Any = "focus_rs/car-random-v0",
    seed: int = 0,
    *,
    config: TrainConfig | None = None,
    resume: bool = False,
    **overrides: Any,
) -> TrainResult:
    """Train FOCUS or plain MOPO end to end; see `focus_rs.algos.run_dir` for the run directory.

    Args:
        algo: "focus" or "mopo".
        dataset: a dataset id / path, or a TransitionDataset object.
        seed: root seed.
        config: a full TrainConfig (then ``overrides`` must be empty); None = build from the
            preset (``preset="cpu"`` unless given) and ``overrides``.
        resume: continue the run in ``out`` from its last checkpoint; the run's config.json is
            authoritative and must agree with the one given here.
        **overrides: TrainConfig fields; nested sections as dicts, e.g.
            ``mopo={"epochs": 5}``, ``world_model={"max_epochs": 10}``, ``out="runs/x"``.
    """
    if config is not None and overrides:
        raise ValueError(f"pass either config or keyword overrides, not both (got {sorted(overrides)})")
    dataset_obj = None if isinstance(dataset, (str, Path)) else dataset
    if isinstance(dataset, (str, Path)):
        dataset_name = str(dataset)
    else:
        dataset_name = str(dict(getattr(dataset, "metadata", None) or {}).get("id", "in-memory"))
    if config is None:
        preset = overrides.pop("preset", "cpu")
        config = build_config(preset, {"algo": algo, "dataset": dataset_name, "seed": seed, **overrides})
    else:
        config = dataclasses.replace(config, algo=typing.cast(Any, algo), dataset=dataset_name, seed=seed)
    return run_pipeline(config, dataset_obj=dataset_obj, resume=resume)


def run_pipeline(config: TrainConfig, dataset_obj: Any = None, resume: bool = False) -> TrainResult:
    """Run (or resume) the stages for a resolved TrainConfig, with torch pinned to `torch_threads`."""
    run = RunDirectory(config.out)
    if resume and not run.enabled:
        raise ValueError("resume needs out (the run directory to continue)")
    with (
        discarded_if_nothing_recorded(config.out, keep=(RUN_LOG,)),
        pinned_torch_threads(config.torch_threads),
        run.locked(),
        run_log(config.out),
    ):
        return _run_stages(config, dataset_obj, resume, run)


def _check_run_directory(config: TrainConfig, run: RunDirectory, resume: bool) -> None:
    """A resume needs the run's config.json and must agree with it; a fresh run must not overwrite one."""
    if not run.enabled:
        return
    if resume:
        if not run.has("config.json"):
            raise FileNotFoundError(
                f"cannot resume: {run.file('config.json')} not found (was {run.path} started by focus-rs train?)"
            )
        differences = describe_differences(run.read_json("config.json"), config_json(config))
        if differences:
            raise ConfigError(
                f"cannot resume {run.path}: its config.json differs from the requested config: {differences}; "
                "resume with the same options (or none besides --out)"
            )
    elif run.has_checkpoint() or run.has("config.json"):
        raise FileExistsError(
            f"{run.path} already holds a run; pass resume=True (--resume) to continue it, or choose another out"
        )


def _record_start(config: TrainConfig, data: PreparedData, run: RunDirectory, resume: bool) -> None:
    """config.json and resolved.json at the start of a run; on a resume, check the dataset is the same."""
    if not run.enabled:
        return
    if resume and run.has("resolved.json"):
        recorded = run.read_json("resolved.json").get("dataset_sha256")
        if recorded is None:
            _log.warning("%s records no dataset hash (an older run): the dataset cannot be checked", run.path)
        elif recorded != data.content_hash:
            raise ValueError(
                f"cannot resume {run.path}: dataset {config.dataset!r} has changed since the run started "
                f"(content sha256 {recorded[:12]}... then, {data.content_hash[:12]}... now); resume with the data "
                "the run started with, or start a new run with another out"
            )
        return
    if not resume:
        run.write_json("config.json", config_json(config))
    resolved = config.to_dict()
    resolved["mopo"] = asdict(data.mopo)
    run.write_json(
        "resolved.json",
        {
            "config": resolved,
            "env_id": data.env_id,
            "dataset_metadata": data.metadata,
            "dataset_sha256": data.content_hash,
        },
    )


def _trained_policy(agent: Any) -> Any:
    try:
        from focus_rs.policies import Policy
    except ImportError:
        return agent
    return Policy.from_agent(agent)


def _save_policy(policy: Any, agent: Any, path: Path) -> None:
    if policy is not agent and hasattr(policy, "save"):
        policy.save(path)
        return
    from focus_rs.utils.checkpoint import atomic_save

    atomic_save(agent.state_dict(), path)


def _run_stages(config: TrainConfig, dataset_obj: Any, resume: bool, run: RunDirectory) -> TrainResult:
    start = time.perf_counter()
    _check_run_directory(config, run, resume)
    data = prepare(config, dataset_obj)
    _record_start(config, data, run, resume)
    _log.info(
        "%s on %s (env %s, seed %d, %d transitions)",
        config.algo,
        config.dataset,
        data.env_id,
        config.seed,
        len(data.arrays["observations"]),
    )
    device = torch.device(config.device)
    mask, accuracy = stage_mask(config, data, run, resume)
    model = stage_world_model(config, data, mask, run, resume, device)
    trained = stage_policy(config, data, model, run, resume, device, start)
    last = trained.metrics[-1] if trained.metrics else {}
    policy = _trained_policy(trained.agent)
    result = TrainResult(
        algo=config.algo,
        env_id=data.env_id,
        run_dir=None if run.path is None else str(run.path),
        mask=mask,
        mask_accuracy=accuracy,
        final_return_mean=float(last.get("eval_return_mean", np.nan)),
        final_return_std=float(last.get("eval_return_std", np.nan)),
        final_normalized_mean=float(last.get("eval_normalized_mean", np.nan)),
        final_normalized_std=float(last.get("eval_normalized_std", np.nan)),
        metrics=trained.metrics,
        wall_seconds=trained.wall_seconds,
        policy=policy,
    )
    if run.enabled:
        _save_policy(policy, trained.agent, run.file("policy.pt"))
        plot_learning_curves(
            {config.algo.upper(): trained.metrics},
            run.file("learning_curve.png"),
            f"{config.algo.upper()} on {config.dataset}",
            data.references,
            eval_episodes=data.mopo.eval_episodes,
        )
        summary = {
            f.name: getattr(result, f.name)
            for f in dataclasses.fields(result)
            if f.name not in ("metrics", "mask", "policy")
        }
        summary.update(
            {"random_return": data.references[0], "expert_return": data.references[1], "mask": mask.astype(int)}
        )
        run.write_json("result.json", summary)
    _log.info(
        "%s: final return %.1f +- %.1f (normalised %.1f) in %.0f s",
        config.algo,
        result.final_return_mean,
        result.final_return_std,
        result.final_normalized_mean,
        result.wall_seconds,
    )
    return result
