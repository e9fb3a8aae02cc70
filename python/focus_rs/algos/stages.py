"""The three stages of a FOCUS / MOPO run: the mask, the world model, policy learning (MOPO).

Each stage takes the prepared data and the run directory and either finishes its work or, on a
resume, picks up what the run directory already holds. `focus_rs.algos.pipeline` composes them.
"""

from __future__ import annotations

import inspect
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from focus_rs.algos.config import StructureSettings, TrainConfig, config_json, describe_differences
from focus_rs.algos.mopo import MOPOConfig, MOPOTrainer
from focus_rs.algos.run_dir import RunDirectory
from focus_rs.utils.logs import get_logger, progress_bar
from focus_rs.utils.scores import normalized_score
from focus_rs.world_models.ensemble import EnsembleDynamics

_log = get_logger("focus_rs.train")


@dataclass
class PreparedData:
    """What every stage reads: the dataset's training arrays, its env and the resolved MOPO settings."""

    dataset: Any
    metadata: dict[str, Any]
    arrays: dict[str, np.ndarray]
    env: Any  # focus_rs.envs.ResolvedEnv: how to make the env, and its termination rule
    obs_dim: int
    act_dim: int
    mopo: MOPOConfig
    references: tuple[float, float]
    content_hash: str

    @property
    def env_id(self) -> str:
        return str(self.env.env_id)


def load_dataset_arg(dataset: Any) -> Any:
    """A dataset id / path (loaded through focus_rs.data) or an object with the transition arrays."""
    if isinstance(dataset, (str, Path)):
        from focus_rs.data import load_dataset

        return load_dataset(str(dataset))
    for key in ("observations", "actions", "rewards", "next_observations", "terminals"):
        if not hasattr(dataset, key):
            raise TypeError(f"dataset must be an id, a path or a TransitionDataset; it lacks .{key}")
    return dataset


def training_arrays(ds: Any) -> dict[str, np.ndarray]:
    """The arrays stage 1 and 2 train on: float32, actions 2-D, rows with a non-finite value dropped."""
    arrays = {
        "observations": np.asarray(ds.observations, dtype=np.float32),
        "actions": np.asarray(ds.actions, dtype=np.float32),
        "rewards": np.asarray(ds.rewards, dtype=np.float32).reshape(-1),
        "next_observations": np.asarray(ds.next_observations, dtype=np.float32),
        "terminals": np.asarray(ds.terminals, dtype=np.float32).reshape(-1),
    }
    if arrays["actions"].ndim == 1:
        arrays["actions"] = arrays["actions"][:, None]
    # A transition without a (finite) next state is dropped, never invented: the world model would
    # learn the invented value as the dynamics.
    ok = np.isfinite(arrays["next_observations"]).all(axis=1) & np.isfinite(arrays["observations"]).all(axis=1)
    ok &= np.isfinite(arrays["rewards"]) & np.isfinite(arrays["actions"]).all(axis=1)
    return {k: v[ok] for k, v in arrays.items()}


def reference_returns_for(env_id: str, meta: dict[str, Any]) -> tuple[float, float]:
    """(random, expert) returns: the dataset's own when its metadata has them, else the env's."""
    if meta.get("random_return") is not None and meta.get("expert_return") is not None:
        return float(meta["random_return"]), float(meta["expert_return"])
    from focus_rs.envs import reference_returns

    try:
        low, high = reference_returns(env_id)
    except (KeyError, ValueError):  # an env without reference returns: raw returns only
        return float("nan"), float("nan")
    return float(low), float(high)


def check_env_widths(env: Any, obs_dim: int, act_dim: int, dataset: str) -> None:
    """The dataset's observation / action widths must be the env's, before any model is fitted."""
    if (env.obs_dim, env.act_dim) != (obs_dim, act_dim):
        raise ValueError(
            f"dataset {dataset!r} has observations of width {obs_dim} and actions of width {act_dim}, but env "
            f"{env.env_id} has {env.obs_dim} and {env.act_dim}: the dataset was not recorded in this env"
        )


def resolve_run_env(config: TrainConfig, meta: dict[str, Any]) -> Any:
    """The env of a run: `config.env`, else the dataset's; a clear error when neither names one."""
    from focus_rs.envs import resolve_any_env

    named = meta.get("env_id")
    if config.env is None and named is None:
        raise ValueError(
            f"dataset {config.dataset!r} names no env; say which env to evaluate in with env=... "
            "(--env ID, e.g. --env Pendulum-v1)"
        )
    env = resolve_any_env(config.env if config.env is not None else named)
    if config.env is not None and named is not None and resolve_any_env(named).env_id != env.env_id:
        raise ValueError(
            f"dataset {config.dataset!r} was recorded in {named!r} but env={config.env!r} was given; "
            "leave env unset or pass the dataset's env"
        )
    return env


def prepare(config: TrainConfig, dataset_obj: Any) -> PreparedData:
    """Load the dataset, resolve its env and H / lambda, and check it fits the env, before any stage runs."""
    from focus_rs.algos.config import resolve_rollout_settings

    ds = dataset_obj if dataset_obj is not None else load_dataset_arg(config.dataset)
    meta = dict(getattr(ds, "metadata", None) or {})
    arrays = training_arrays(ds)
    if arrays["observations"].shape[0] < 10:
        raise ValueError(
            f"dataset {config.dataset!r} has {arrays['observations'].shape[0]} usable transitions; need more"
        )
    env = resolve_run_env(config, meta)
    env_id = env.env_id
    obs_dim, act_dim = arrays["observations"].shape[1], arrays["actions"].shape[1]
    check_env_widths(env, obs_dim, act_dim, config.dataset)
    return PreparedData(
        dataset=ds,
        metadata=meta,
        arrays=arrays,
        env=env,
        obs_dim=obs_dim,
        act_dim=act_dim,
        mopo=resolve_rollout_settings(config.mopo, env_id, meta.get("kind")),
        references=reference_returns_for(env_id, meta),
        content_hash=dataset_content_hash_of(ds),
    )


def dataset_content_hash_of(ds: Any) -> str:
    from focus_rs.algos.run_dir import dataset_content_hash

    return dataset_content_hash(ds)


# ---------------------------------------------------------------------------------------------
# stage 1: the mask
def load_given_mask(spec: Any, shape: tuple[int, int]) -> np.ndarray:
    """`structure.mask` as a bool array: a JSON file (a list of lists or {"mask": ...}) or a nested list.

    Strings, numbers other than 0/1, ragged rows and a wrong shape are refused with an error naming
    the file (or `structure.mask`): reading them as True would fit a model on a mask nobody gave.
    """
    from focus_rs.envs.masks import load_mask_file, parse_mask

    if isinstance(spec, (str, Path)):
        return load_mask_file(spec, shape)
    return parse_mask(spec, shape, source="structure.mask")


def mask_accuracy(mask: np.ndarray, truth: np.ndarray) -> float:
    """Fraction of cells of ``mask`` equal to ``truth`` (the structure accuracy of the paper)."""
    from focus_rs.structure import structure_accuracy

    return structure_accuracy(mask, truth)


def true_mask_or_none(env_id: str, kind: str = "exact") -> np.ndarray | None:
    try:
        from focus_rs.envs import true_mask

        return np.asarray(true_mask(env_id, kind), dtype=bool)
    except Exception:  # pendulum masks may be absent in a partial install: accuracy is optional
        return None


def true_mask_accuracies(mask: np.ndarray, env_id: str) -> dict[str, float | None]:
    """The mask's accuracy against each true-mask kind of the env ("exact": every nonzero
    dependence; "effective": the pendulum's graph without its weak couplings; the car's two are
    one table), None where the env has no such mask of the mask's shape."""
    from focus_rs.envs import MASK_KINDS

    out: dict[str, float | None] = {}
    for kind in MASK_KINDS:
        truth = true_mask_or_none(env_id, kind)
        out[kind] = None if truth is None or truth.shape != mask.shape else mask_accuracy(mask, truth)
    return out


def discover_mask(arrays: dict[str, np.ndarray], settings: StructureSettings, seed: int) -> tuple[np.ndarray, Any]:
    """Stage 1: the KCI sweep on a random subset; returns (mask, CausalStructure)."""
    import focus_rs

    discover_structure = focus_rs.discover_structure
    n = arrays["observations"].shape[0]
    rng = np.random.Generator(np.random.PCG64(seed))
    rows = rng.choice(n, size=min(settings.max_samples, n), replace=False)
    kwargs = dict(settings.options)
    parameters = inspect.signature(discover_structure).parameters
    if "seed" in parameters and "seed" not in kwargs:
        kwargs["seed"] = seed
    if "max_samples" in parameters and "max_samples" not in kwargs:
        kwargs["max_samples"] = max(len(rows), 2)
    structure = discover_structure(
        arrays["observations"][rows].astype(np.float64),
        arrays["actions"][rows].astype(np.float64),
        arrays["next_observations"][rows].astype(np.float64),
        **kwargs,
    )
    return np.asarray(structure.mask, dtype=bool), structure


def stage_mask(
    config: TrainConfig, data: PreparedData, run: RunDirectory, resume: bool
) -> tuple[np.ndarray, float | None]:
    """The mask: the run's own on a resume, a given one, all ones (MOPO) or discovered (FOCUS)."""
    from focus_rs.utils.seeding import derive_seed

    shape = (data.obs_dim + data.act_dim, data.obs_dim)
    if resume and run.has("mask.json"):
        mask = load_given_mask(run.file("mask.json"), shape)
        _log.info("stage 1: mask from %s", run.file("mask.json"))
    else:
        structure = None
        if config.structure.mask is not None:
            mask = load_given_mask(config.structure.mask, shape)
        elif config.algo == "mopo":
            mask = np.ones(shape, dtype=bool)
        else:
            _log.info(
                "stage 1: structure discovery on %d transitions",
                min(config.structure.max_samples, len(data.arrays["observations"])),
            )
            mask, structure = discover_mask(data.arrays, config.structure, derive_seed(config.seed, "structure"))
        if run.enabled:
            if structure is not None:
                structure.save(run.file("structure.json"))
                try:
                    structure.plot(run.file("structure.png"))
                except Exception as exc:  # a figure must not lose a finished stage
                    _log.warning("structure plot failed (the structure is saved): %s", exc)
            by_kind = true_mask_accuracies(mask, data.env_id)
            run.write_json(
                "mask.json",
                {
                    "mask": mask.astype(int),
                    "accuracy_vs_true_mask": by_kind["exact"],
                    "accuracy_vs_true_mask_by_kind": by_kind,
                    "algo": config.algo,
                },
            )
    by_kind = true_mask_accuracies(mask, data.env_id)
    accuracy = by_kind["exact"]
    scored = ", ".join(f"{100 * v:.1f}% against the {k} mask" for k, v in by_kind.items() if v is not None)
    _log.info("stage 1: %d of %d edges%s", int(mask.sum()), mask.size, f", accuracy {scored}" if scored else "")
    return mask, accuracy


# ---------------------------------------------------------------------------------------------
# stage 2a: the world model
def world_model_dir(path: str | os.PathLike[str]) -> Path:
    """A saved world model's directory: ``path`` itself, or a run directory's ``world_model/``."""
    source = Path(path)
    if not (source / "model.json").is_file() and (source / "world_model" / "model.json").is_file():
        return source / "world_model"
    return source


def reused_world_model(
    config: TrainConfig, mask: np.ndarray, obs_dim: int, act_dim: int, device: torch.device
) -> tuple[EnsembleDynamics, Path]:
    """Load ``config.world_model_from`` and check that it is the model this run would fit."""
    from focus_rs.utils.seeding import derive_seed

    assert config.world_model_from is not None
    source = world_model_dir(config.world_model_from)
    model = EnsembleDynamics.load(source, device=device)
    where = f"world_model_from {source}"
    if (model.obs_dim, model.act_dim) != (obs_dim, act_dim):
        raise ValueError(
            f"{where} has (obs_dim, act_dim) = ({model.obs_dim}, {model.act_dim}); "
            f"the dataset has ({obs_dim}, {act_dim})"
        )
    if model.architecture != config.world_model_architecture:
        raise ValueError(
            f"{where} is a {model.architecture!r} model; this run's world_model_architecture is "
            f"{config.world_model_architecture!r}"
        )
    saved, wanted = asdict(model.config), asdict(config.world_model)
    differing = sorted(k for k in wanted if json.dumps(saved.get(k), default=str) != json.dumps(wanted[k], default=str))
    if differing:
        raise ValueError(
            f"{where} was trained with other world_model settings: "
            + ", ".join(f"{k} = {saved.get(k)!r} (this run: {wanted[k]!r})" for k in differing)
        )
    if model.mask is not None and not np.array_equal(model.mask, mask):
        cells = int((model.mask != mask).sum())
        raise ValueError(f"{where} was trained with another mask ({cells} of {mask.size} cells differ from this run's)")
    expected_seed = derive_seed(config.seed, "world_model")
    if model.seed != expected_seed:
        raise ValueError(
            f"{where} was trained with model seed {model.seed}; run seed {config.seed} fits with {expected_seed} "
            "(reuse a model of the same run seed)"
        )
    return model, source


def stage_world_model(
    config: TrainConfig, data: PreparedData, mask: np.ndarray, run: RunDirectory, resume: bool, device: torch.device
) -> EnsembleDynamics:
    """The ensemble: the run's own on a resume, a reused one (`world_model_from`), or fitted."""
    from focus_rs.utils.seeding import derive_seed

    # fit_report.json is written after the model: a run killed between the two refits (the fit is
    # deterministic), so the resumed run has the report too.
    if resume and run.has("world_model/model.json") and run.has("fit_report.json"):
        model = EnsembleDynamics.load(run.file("world_model"), device=device)
        if model.mask is not None and not np.array_equal(model.mask, mask):
            raise ValueError(
                f"{run.file('world_model')} was trained with another mask than {run.file('mask.json')}; "
                "the run is inconsistent"
            )
        _log.info("stage 2a: world model from %s", run.file("world_model"))
        return model
    if config.world_model_from is not None:
        model, source = reused_world_model(config, mask, data.obs_dim, data.act_dim, device)
        _log.info("stage 2a: world model reused from %s", source)
        if run.enabled:
            model.save(run.file("world_model"))
            # The fit report lives beside world_model/ in a run directory; a bare saved model has none.
            report_path = source.parent / "fit_report.json"
            report = (
                json.loads(report_path.read_text()) if source.name == "world_model" and report_path.is_file() else {}
            )
            run.write_json("fit_report.json", {**report, "reused_from": str(source)})
        return model
    use_mask = None if config.world_model_architecture == "shared" else mask
    model = EnsembleDynamics(
        data.obs_dim,
        data.act_dim,
        config.world_model,
        mask=use_mask,
        seed=derive_seed(config.seed, "world_model"),
        device=device,
    )
    _log.info("stage 2a: fitting the world model (%s)", config.world_model_architecture)
    arrays = data.arrays
    # Checkpointed every epoch, so a killed fit resumes where it was instead of starting over.
    fit_checkpoint = run.file("checkpoints/world_model_fit.pt") if run.enabled else None
    fit = model.fit(
        arrays["observations"],
        arrays["actions"],
        arrays["next_observations"],
        arrays["rewards"],
        progress=config.progress,
        checkpoint=fit_checkpoint,
        resume=resume,
        terminals=arrays["terminals"],
    )
    if fit_checkpoint is not None:
        model.save(run.file("world_model"))
        run.write_json("fit_report.json", asdict(fit))
        fit_checkpoint.unlink(missing_ok=True)  # the saved model supersedes it
    return model


# ---------------------------------------------------------------------------------------------
# stage 2b: MOPO
@dataclass
class PolicyStageResult:
    agent: Any
    metrics: list[dict[str, float]]
    wall_seconds: float


def stage_policy(
    config: TrainConfig,
    data: PreparedData,
    model: EnsembleDynamics,
    run: RunDirectory,
    resume: bool,
    device: torch.device,
    start: float,
) -> PolicyStageResult:
    """SAC on real + model rollouts, one evaluation, metrics row and checkpoint per epoch."""
    from focus_rs.algos.diagnostics import model_based_return, selection_start_rows
    from focus_rs.policies.evaluation import evaluate_policy
    from focus_rs.policies.replay_buffer import ReplayBuffer
    from focus_rs.policies.sac import SACAgent, SACConfig
    from focus_rs.utils.checkpoint import CheckpointError
    from focus_rs.utils.seeding import derive_seed

    arrays, mopo_cfg = data.arrays, data.mopo
    obs_dim, act_dim = data.obs_dim, data.act_dim
    env = data.env.make()
    agent = SACAgent(
        obs_dim,
        act_dim,
        env.action_space.low,
        env.action_space.high,
        SACConfig(**config.sac),
        seed=derive_seed(config.seed, "sac"),
        device=device,
    )
    real = ReplayBuffer(obs_dim, act_dim, arrays["observations"].shape[0], seed=derive_seed(config.seed, "real_buffer"))
    real.add_batch(
        arrays["observations"], arrays["actions"], arrays["rewards"], arrays["next_observations"], arrays["terminals"]
    )
    trainer = MOPOTrainer(agent, model, real, data.env.termination_fn, mopo_cfg, seed=derive_seed(config.seed, "mopo"))
    metrics: list[dict[str, float]] = []
    first_epoch, prior_wall = 0, 0.0
    if resume and run.has_checkpoint():
        state = run.load_checkpoint()
        differences = describe_differences(state["config"], config_json(config))
        if differences:
            raise CheckpointError(
                f"checkpoint {run.checkpoint_path} was written by a run with another config: {differences}"
            )
        try:
            agent.load_state_dict(state["agent"])
            trainer.load_state_dict(state["trainer"])
        except (KeyError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"checkpoint {run.checkpoint_path} does not match this run: {exc}") from exc
        first_epoch, metrics, prior_wall = int(state["epoch"]), list(state["metrics"]), float(state["wall_seconds"])
        _log.info("stage 2b: resuming after epoch %d of %d", first_epoch, mopo_cfg.epochs)
    scalar_logs = run.scalar_logs(config.logging, config_json(config))
    bar = progress_bar(
        mopo_cfg.epochs * mopo_cfg.steps_per_epoch,
        f"{config.algo} SAC steps",
        enabled=config.progress,
        initial=first_epoch * mopo_cfg.steps_per_epoch,
    )
    eval_env = data.env.make()
    selection_starts = arrays["observations"][selection_start_rows(len(arrays["observations"]))]
    try:
        for epoch in range(first_epoch, mopo_cfg.epochs):
            info = trainer.train_steps(mopo_cfg.steps_per_epoch, on_step=bar.update if config.progress else None)
            returns = evaluate_policy(
                eval_env,
                agent.act,
                mopo_cfg.eval_episodes,
                seed=derive_seed(config.seed, "eval", epoch),
                deterministic=True,
            )
            norm = normalized_score(returns, data.references)
            # A selection criterion without real-environment returns (draws no random numbers).
            selection = model_based_return(
                lambda obs: agent.act(obs, deterministic=True),
                model,
                selection_starts,
                data.env.termination_fn,
                trainer.penalty_coef,
                mopo_cfg.penalty_source,
                penalty_kind=mopo_cfg.penalty_kind,
            )
            row = {
                "epoch": epoch + 1,
                "steps": trainer.num_steps,
                "wall_s": prior_wall + time.perf_counter() - start,
                "eval_return_mean": float(returns.mean()),
                "eval_return_std": float(returns.std()),
                "eval_normalized_mean": float(norm.mean()),
                "eval_normalized_std": float(norm.std()),
                **{k: float(v) for k, v in info.items()},
                **selection,
            }
            metrics.append(row)
            scalar_logs.log(row)
            bar.set_postfix(ret=f"{row['eval_return_mean']:.1f}")
            _log.info(
                "epoch %d/%d: eval return %.1f +- %.1f (normalised %.1f)",
                epoch + 1,
                mopo_cfg.epochs,
                row["eval_return_mean"],
                row["eval_return_std"],
                row["eval_normalized_mean"],
            )
            if run.enabled:
                run.write_metrics(metrics)
                run.save_checkpoint(
                    {
                        "config": config_json(config),
                        "epoch": epoch + 1,
                        "agent": agent.state_dict(),
                        "trainer": trainer.state_dict(),
                        "metrics": metrics,
                        "wall_seconds": row["wall_s"],
                    }
                )
    finally:
        bar.close()
        scalar_logs.close()
        env.close()
        eval_env.close()
    return PolicyStageResult(agent, metrics, prior_wall + time.perf_counter() - start)


__all__ = [
    "PreparedData",
    "PolicyStageResult",
    "discover_mask",
    "load_dataset_arg",
    "load_given_mask",
    "mask_accuracy",
    "prepare",
    "reference_returns_for",
    "reused_world_model",
    "stage_mask",
    "stage_policy",
    "stage_world_model",
    "training_arrays",
    "true_mask_accuracies",
    "true_mask_or_none",
    "world_model_dir",
]
