"""The end-to-end FOCUS / MOPO pipeline: structure -> world model -> MOPO, with a run directory.

FOCUS = stage 1 `discover_structure` on the dataset (or a given mask) + stage 2 MOPO with the
causal world model. Plain MOPO = the same pipeline with the all-ones mask (same per-output
architecture, so the two differ only by the mask), or the classic shared network with
``world_model_architecture="shared"``.

Run directory (``out``)::

    config.json            the resolved TrainConfig
    mask.json              the mask used (+ accuracy against the env's true mask when known)
    structure.json / .png  the learned CausalStructure (FOCUS only)
    world_model/           weights.pt + model.json (EnsembleDynamics.save)
    fit_report.json        world-model training summary
    metrics.csv            one row per epoch (+ TensorBoard events when tensorboard is installed)
    checkpoints/last.pt    atomic, every epoch: agent, MOPO loop state, metrics so far
    policy.pt              the final SAC agent state
    learning_curve.png     evaluation return against gradient steps
    result.json            final evaluation (raw and normalised return)

A run killed at any point continues with ``resume=True`` from the last finished stage / epoch.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import inspect
import io
import json
import os
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from focus_rs.algos.mopo import MOPOConfig, MOPOTrainer
from focus_rs.utils.threads import pinned_torch_threads
from focus_rs.world_models.ensemble import EnsembleDynamics, WorldModelConfig

ALGOS = ("focus", "mopo")
PRESETS = ("cpu", "paper")
CHECKPOINT_FORMAT = 1
CHECKPOINT_KEYS = ("format", "config", "epoch", "agent", "trainer", "metrics", "wall_seconds")

# Rollout horizon H and penalty lambda per (env, dataset kind); the env entry is the fallback for
# the env's other kinds (the mixed-X datasets), _FALLBACK_DEFAULTS (MOPO's common H = 5,
# lambda = 1) for other envs. Measured with the `cpu` preset, 3 seeds x FOCUS and MOPO per cell,
# chosen on the mean normalised return of the last 5 evaluations (`benches/rollout_settings.py`;
# README "Rollout horizon and penalty"):
# - car random over H = 1 / 5 x lambda = 0.5 / 1 / 2.5 -> H = 5, lambda = 1;
# - pendulum random over those and lambda = 5 -> H = 5, lambda = 5 (the grid's edge);
# - car medium, one cell (H = 5, lambda = 1: 97.0, both algorithms at the expert's level);
# - car medium-replay, one cell (H = 5, lambda = 1: MOPO at the expert's level in every seed);
# - pendulum medium over lambda = 1 (seed 0 only) / 5 -> lambda = 5;
# - pendulum medium-replay over lambda = 5 / 1 -> lambda = 1 (at lambda = 5 the penalty, about
#   0.4 x 5 a step, outweighs the reward of 1 for staying up: the policy learns to fall at once).
DATASET_DEFAULTS: dict[tuple[str, str | None], dict[str, float]] = {
    ("focus_rs/CarDriving-v0", "random"): {"rollout_horizon": 5, "penalty_coef": 1.0},
    ("focus_rs/CarDriving-v0", "medium"): {"rollout_horizon": 5, "penalty_coef": 1.0},
    ("focus_rs/CarDriving-v0", "medium-replay"): {"rollout_horizon": 5, "penalty_coef": 1.0},
    ("focus_rs/CarDriving-v0", None): {"rollout_horizon": 5, "penalty_coef": 1.0},
    ("InvertedPendulum-v5", "random"): {"rollout_horizon": 5, "penalty_coef": 5.0},
    ("InvertedPendulum-v5", "medium"): {"rollout_horizon": 5, "penalty_coef": 5.0},
    ("InvertedPendulum-v5", "medium-replay"): {"rollout_horizon": 5, "penalty_coef": 1.0},
    ("InvertedPendulum-v5", None): {"rollout_horizon": 5, "penalty_coef": 5.0},
}
_FALLBACK_DEFAULTS = {"rollout_horizon": 5, "penalty_coef": 1.0}


@dataclass
class StructureSettings:
    """Stage 1 settings.

    Attributes:
        mask: a given mask instead of discovery: a path to a JSON file (a list of lists, or an
            object with a "mask" key) or a nested list, shape (n_s + n_a, n_s); None = discover.
        max_samples: transitions (random subset) the KCI sweep runs on; KCI costs O(N^3).
        options: keyword arguments passed to `focus_rs.discover_structure` (rule, threshold, ...).
    """

    mask: Any = None
    max_samples: int = 2000
    options: dict[str, Any] = field(default_factory=dict)


@dataclass
class TrainConfig:
    """Everything `focus-rs train` / `focus_rs.train` needs (one dataclass for the command).

    Attributes:
        algo: "focus" (learned mask) or "mopo" (all-ones mask).
        dataset: a dataset id (e.g. "focus_rs/car-random-v0") or a path (see focus_rs.data).
        seed: root seed of every random stream of the run.
        out: run directory (None = no files, for quick experiments and tests).
        preset: "cpu" (a 2-core machine, well under an hour) or "paper" (full budget, GPU).
        device: torch device for the world model and SAC.
        torch_threads: `torch.set_num_threads` during the run (restored afterwards). Pinned, not
            "all cores", so that a seed gives the same run on any machine (torch's CPU kernels sum
            in a thread-dependent order) and 2-core machines are not oversubscribed.
        world_model_architecture: "per_output" (the causal architecture; MOPO uses the
            all-ones mask) or "shared" (the classic single network; MOPO only).
        world_model_from: a trained world model to use instead of fitting one: a run directory
            (its ``world_model/``) or a directory saved by `EnsembleDynamics.save`. Its settings
            must equal ``world_model``, its mask this run's mask, and it must have been trained
            with this run's seed, so the run is the one that fitting afresh would give (the fit is
            deterministic); a sweep over MOPO settings (H, lambda) then shares one model per seed.
            None = fit the model (stage 2a).
        progress: show progress bars.
        structure: stage 1 settings.
        world_model: the ensemble's settings.
        mopo: the policy-learning settings.
        sac: the SAC agent's settings (focus_rs.policies.SACConfig fields).
    """

    algo: Literal["focus", "mopo"] = "focus"
    dataset: str = "focus_rs/car-random-v0"
    seed: int = 0
    out: str | None = None
    preset: Literal["cpu", "paper"] = "cpu"
    device: str = "cpu"
    torch_threads: int = 1
    world_model_architecture: Literal["per_output", "shared"] = "per_output"
    world_model_from: str | None = None
    progress: bool = True
    structure: StructureSettings = field(default_factory=StructureSettings)
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    mopo: MOPOConfig = field(default_factory=MOPOConfig)
    sac: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {PRESETS}, got {self.preset!r}")
        if self.world_model_architecture not in ("per_output", "shared"):
            raise ValueError(f"world_model_architecture must be 'per_output' or 'shared', got {self.world_model_architecture!r}")
        if self.algo == "focus" and self.world_model_architecture == "shared":
            raise ValueError("algo 'focus' needs world_model_architecture 'per_output' (a shared network cannot apply a mask)")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {self.seed!r}")
        if isinstance(self.torch_threads, bool) or not isinstance(self.torch_threads, int) or self.torch_threads < 1:
            raise ValueError(f"torch_threads must be a positive int, got {self.torch_threads!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def preset_values(preset: str) -> dict[str, Any]:
    """The nested overrides a preset applies on top of the dataclass defaults."""
    if preset == "paper":
        # The defaults are the paper / MOPO budget: 7x200x4 ensembles, 1000 epochs x 1000 steps.
        # Structure: 2000 rows for both presets. Measured on car random with the calibrated (gp)
        # test: accuracy 0.981 at 1000 rows, 0.995 at 2000 (5 seeds); the 2000-row car sweep takes
        # about 12 s on 2 cores (the demo's structure step).
        return {"preset": "paper", "structure": {"max_samples": 2000}}
    if preset == "cpu":
        return {
            "preset": "cpu",
            "structure": {"max_samples": 2000},
            # Bounded in optimiser steps, never in time (a wall-clock cap would make the model depend
            # on machine load) nor in epochs (30 epochs, the first cap, were 480 steps on car
            # medium-replay's 5000 transitions and left it far from converged). 11,600 steps stop a
            # 100k dataset (99,000 training rows, 387 steps an epoch) after epoch 30, as before.
            "world_model": {"per_output_hidden_dim": 48, "max_gradient_steps": 11_600},
            "mopo": {"epochs": 30, "steps_per_epoch": 1000, "rollout_batch_size": 5000},
        }
    raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict) and key not in ("sac",):
            out[key] = _merge(out[key], value)
        elif isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = {**out[key], **value}
        else:
            out[key] = value
    return out


_SECTIONS = {"structure": StructureSettings, "world_model": WorldModelConfig, "mopo": MOPOConfig}


def config_from_dict(values: dict[str, Any]) -> TrainConfig:
    """Build a TrainConfig from a nested dict (JSON / TOML / kwargs), naming unknown keys."""
    known = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown train option(s) {unknown}; expected some of {sorted(known)}")
    kwargs = dict(values)
    for section, cls in _SECTIONS.items():
        if section in kwargs and not dataclasses.is_dataclass(kwargs[section]):
            sub = kwargs[section]
            if not isinstance(sub, dict):
                raise TypeError(f"{section} must be a table/dict, got {type(sub).__name__}")
            names = {f.name for f in fields(cls)}
            bad = sorted(set(sub) - names)
            if bad:
                raise ValueError(f"unknown {section} option(s) {bad}; expected some of {sorted(names)}")
            kwargs[section] = cls(**sub)
    if "sac" in kwargs:
        from focus_rs.policies.sac import SACConfig

        sac = kwargs["sac"]
        if dataclasses.is_dataclass(sac):
            sac = asdict(sac)
        names = {f.name for f in fields(SACConfig)}
        bad = sorted(set(sac) - names)
        if bad:
            raise ValueError(f"unknown sac option(s) {bad}; expected some of {sorted(names)}")
        kwargs["sac"] = dict(sac)
    return TrainConfig(**kwargs)


def build_config(preset: str = "cpu", overrides: dict[str, Any] | None = None) -> TrainConfig:
    """Preset values, then nested ``overrides`` (a TOML file's tables, CLI flags) on top."""
    return config_from_dict(_merge(preset_values(preset), overrides or {}))


def resolve_rollout_settings(mopo: MOPOConfig, env_id: str, kind: str | None) -> MOPOConfig:
    """Fill H and lambda left as None from DATASET_DEFAULTS for (env, kind)."""
    defaults = DATASET_DEFAULTS.get((env_id, kind)) or DATASET_DEFAULTS.get((env_id, None)) or _FALLBACK_DEFAULTS
    resolved = copy.deepcopy(mopo)
    if resolved.rollout_horizon is None:
        resolved.rollout_horizon = int(defaults["rollout_horizon"])
    if resolved.penalty_coef is None:
        resolved.penalty_coef = float(defaults["penalty_coef"])
    return resolved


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


# ---------------------------------------------------------------------------------------------
# helpers
def _load_dataset(dataset: Any) -> Any:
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
    # A transition without a (finite) next state is dropped, never invented (spec/focus.md).
    ok = np.isfinite(arrays["next_observations"]).all(axis=1) & np.isfinite(arrays["observations"]).all(axis=1)
    ok &= np.isfinite(arrays["rewards"]) & np.isfinite(arrays["actions"]).all(axis=1)
    return {k: v[ok] for k, v in arrays.items()}


def _metadata(ds: Any) -> dict[str, Any]:
    meta = getattr(ds, "metadata", None) or {}
    return dict(meta)


def _load_given_mask(spec: Any, shape: tuple[int, int]) -> np.ndarray:
    if isinstance(spec, (str, Path)):
        path = Path(spec)
        if not path.is_file():
            raise FileNotFoundError(f"structure.mask file {path} not found")
        content = json.loads(path.read_text())
        spec = content["mask"] if isinstance(content, dict) else content
    mask = np.asarray(spec)
    if mask.shape != shape:
        raise ValueError(f"structure.mask must have shape {shape} (n_s + n_a inputs, n_s outputs), got {mask.shape}")
    return mask.astype(bool)


def mask_accuracy(mask: np.ndarray, truth: np.ndarray) -> float:
    """Fraction of cells of ``mask`` equal to ``truth`` (spec/focus.md's structure accuracy)."""
    from focus_rs.structure import structure_accuracy

    return structure_accuracy(mask, truth)


def _true_mask_or_none(env_id: str) -> np.ndarray | None:
    try:
        from focus_rs.envs import true_mask

        return np.asarray(true_mask(env_id), dtype=bool)
    except Exception:  # pendulum masks may be absent in a partial install: accuracy is optional
        return None


def discover_mask(arrays: dict[str, np.ndarray], settings: StructureSettings, seed: int) -> tuple[np.ndarray, Any]:
    """Stage 1: the KCI sweep on a random subset; returns (mask, CausalStructure)."""
    import focus_rs

    discover = getattr(focus_rs, "discover_structure", None)
    if discover is None:
        from focus_rs.structure import discover_structure as discover
    n = arrays["observations"].shape[0]
    rng = np.random.Generator(np.random.PCG64(seed))
    rows = rng.choice(n, size=min(settings.max_samples, n), replace=False)
    kwargs = dict(settings.options)
    if "seed" in inspect.signature(discover).parameters and "seed" not in kwargs:
        kwargs["seed"] = seed
    if "max_samples" in inspect.signature(discover).parameters and "max_samples" not in kwargs:
        kwargs["max_samples"] = max(len(rows), 2)
    structure = discover(
        arrays["observations"][rows].astype(np.float64),
        arrays["actions"][rows].astype(np.float64),
        arrays["next_observations"][rows].astype(np.float64),
        **kwargs,
    )
    return np.asarray(structure.mask, dtype=bool), structure


def world_model_dir(path: str | os.PathLike[str]) -> Path:
    """A saved world model's directory: ``path`` itself, or a run directory's ``world_model/``."""
    source = Path(path)
    if not (source / "model.json").is_file() and (source / "world_model" / "model.json").is_file():
        return source / "world_model"
    return source


def _reused_world_model(config: TrainConfig, mask: np.ndarray, obs_dim: int, act_dim: int, device: torch.device) -> tuple[EnsembleDynamics, Path]:
    """Load ``config.world_model_from`` and check that it is the model this run would fit."""
    from focus_rs.utils.seeding import derive_seed

    source = world_model_dir(config.world_model_from)
    model = EnsembleDynamics.load(source, device=device)
    where = f"world_model_from {source}"
    if (model.obs_dim, model.act_dim) != (obs_dim, act_dim):
        raise ValueError(f"{where} has (obs_dim, act_dim) = ({model.obs_dim}, {model.act_dim}); the dataset has ({obs_dim}, {act_dim})")
    if model.architecture != config.world_model_architecture:
        raise ValueError(f"{where} is a {model.architecture!r} model; this run's world_model_architecture is {config.world_model_architecture!r}")
    saved, wanted = asdict(model.config), asdict(config.world_model)
    differing = sorted(k for k in wanted if json.dumps(saved.get(k), default=str) != json.dumps(wanted[k], default=str))
    if differing:
        raise ValueError(f"{where} was trained with other world_model settings: " + ", ".join(f"{k} = {saved.get(k)!r} (this run: {wanted[k]!r})" for k in differing))
    if model.mask is not None and not np.array_equal(model.mask, mask):
        cells = int((model.mask != mask).sum())
        raise ValueError(f"{where} was trained with another mask ({cells} of {mask.size} cells differ from this run's)")
    expected_seed = derive_seed(config.seed, "world_model")
    if model.seed != expected_seed:
        raise ValueError(f"{where} was trained with model seed {model.seed}; run seed {config.seed} fits with {expected_seed} (reuse a model of the same run seed)")
    return model, source


def _write_json(path: Path, obj: Any) -> None:
    from focus_rs.utils.checkpoint import atomic_write_bytes

    atomic_write_bytes(json.dumps(obj, indent=2, default=_json_default).encode(), path)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def config_json(config: TrainConfig) -> dict[str, Any]:
    """The config as plain JSON values (tuples become lists), as config.json stores it."""
    return json.loads(json.dumps(config.to_dict(), default=_json_default))


# Fields that may differ between a run and its resumption.
_RESUME_FREE = ("progress", "out")


def _config_differences(saved: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
    keys = sorted(set(saved) | set(wanted))
    return [k for k in keys if k not in _RESUME_FREE and saved.get(k) != wanted.get(k)]


def _write_metrics_csv(path: Path, rows: list[dict[str, float]]) -> None:
    from focus_rs.utils.checkpoint import atomic_write_bytes

    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_bytes(buffer.getvalue().encode(), path)


def plot_learning_curves(curves: dict[str, list[dict[str, float]]], path: Path, title: str, references: tuple[float, float] | None = None) -> None:
    """Evaluation return (mean +- std band) against gradient steps, one line per named run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, rows in curves.items():
        if not rows:
            continue
        steps = np.array([r["steps"] for r in rows])
        mean = np.array([r["eval_return_mean"] for r in rows])
        std = np.array([r["eval_return_std"] for r in rows])
        ax.plot(steps, mean, label=name)
        ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
    if references is not None:
        ax.axhline(references[0], color="grey", ls="--", lw=1, label="random policy")
        ax.axhline(references[1], color="k", ls=":", lw=1, label="expert")
    ax.set_xlabel("SAC gradient steps")
    ax.set_ylabel("evaluation return (10 episodes, deterministic)")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def normalized(returns: np.ndarray, references: tuple[float, float]) -> np.ndarray:
    """100 * (R - R_random) / (R_expert - R_random)."""
    low, high = references
    return 100.0 * (np.asarray(returns) - low) / (high - low)


def _references(env_id: str, meta: dict[str, Any]) -> tuple[float, float]:
    if meta.get("random_return") is not None and meta.get("expert_return") is not None:
        return float(meta["random_return"]), float(meta["expert_return"])
    from focus_rs.envs import reference_returns

    return tuple(float(v) for v in reference_returns(env_id))  # type: ignore[return-value]


class _TensorBoard:
    """TensorBoard scalars when the `tensorboard` package is installed; silently nothing otherwise."""

    def __init__(self, run_dir: Path | None):
        self.writer = None
        if run_dir is None:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            return
        self.writer = SummaryWriter(str(run_dir / "tensorboard"))

    def log(self, row: dict[str, float]) -> None:
        if self.writer is None:
            return
        for key, value in row.items():
            if key != "steps" and np.isfinite(value):
                self.writer.add_scalar(key, value, int(row["steps"]))
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


# ---------------------------------------------------------------------------------------------
# the entry point
def train(
    algo: str = "focus",
    dataset: Any = "focus_rs/car-random-v0",
    seed: int = 0,
    *,
    config: TrainConfig | None = None,
    resume: bool = False,
    **overrides: Any,
) -> TrainResult:
    """Train FOCUS or plain MOPO end to end; see the module docstring for the run directory.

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
    dataset_name = str(dataset) if isinstance(dataset, (str, Path)) else str(_metadata(dataset).get("id", "in-memory"))
    if config is None:
        preset = overrides.pop("preset", "cpu")
        config = build_config(preset, {"algo": algo, "dataset": dataset_name, "seed": seed, **overrides})
    else:
        config = dataclasses.replace(config, algo=algo, dataset=dataset_name, seed=seed)
    return run_pipeline(config, dataset_obj=dataset_obj, resume=resume)


def run_pipeline(config: TrainConfig, dataset_obj: Any = None, resume: bool = False) -> TrainResult:
    """Run (or resume) the stages for a resolved TrainConfig, with torch pinned to `torch_threads`."""
    with pinned_torch_threads(config.torch_threads):
        return _run_pipeline(config, dataset_obj, resume)


def _run_pipeline(config: TrainConfig, dataset_obj: Any, resume: bool) -> TrainResult:
    from focus_rs.envs import make_env, resolve_env_id, termination_fn
    from focus_rs.policies.evaluation import evaluate_policy
    from focus_rs.policies.replay_buffer import ReplayBuffer
    from focus_rs.policies.sac import SACAgent, SACConfig
    from focus_rs.utils.checkpoint import CheckpointError, atomic_save, load_checkpoint
    from focus_rs.utils.seeding import derive_seed

    start = time.perf_counter()
    run_dir = None if config.out is None else Path(config.out)
    if resume:
        if run_dir is None:
            raise ValueError("resume needs out (the run directory to continue)")
        saved_path = run_dir / "config.json"
        if not saved_path.is_file():
            raise FileNotFoundError(f"cannot resume: {saved_path} not found (was {run_dir} started by focus-rs train?)")
        saved = json.loads(saved_path.read_text())
        diffs = _config_differences(saved, config_json(config))
        if diffs:
            raise ValueError(
                f"cannot resume {run_dir}: its config.json differs from the requested config in {diffs}; "
                "resume with the same options (or none besides --out)"
            )
    elif run_dir is not None and (run_dir / "checkpoints" / "last.pt").exists():
        raise FileExistsError(f"{run_dir} already holds a run; pass resume=True (--resume) or choose another out")

    ds = dataset_obj if dataset_obj is not None else _load_dataset(config.dataset)
    meta = _metadata(ds)
    arrays = training_arrays(ds)
    if arrays["observations"].shape[0] < 10:
        raise ValueError(f"dataset {config.dataset!r} has {arrays['observations'].shape[0]} usable transitions; need more")
    env_id = resolve_env_id(meta.get("env_id", "car"))
    obs_dim, act_dim = arrays["observations"].shape[1], arrays["actions"].shape[1]
    mopo_cfg = resolve_rollout_settings(config.mopo, env_id, meta.get("kind"))
    references = _references(env_id, meta)
    if run_dir is not None:
        run_dir.mkdir(parents=True, exist_ok=True)
        resolved = config.to_dict()
        resolved["mopo"] = asdict(mopo_cfg)
        if not resume:
            _write_json(run_dir / "config.json", config_json(config))
        _write_json(run_dir / "resolved.json", {"config": resolved, "env_id": env_id, "dataset_metadata": meta})

    # ---- stage 1: the mask
    truth = _true_mask_or_none(env_id)
    mask_file = None if run_dir is None else run_dir / "mask.json"
    if mask_file is not None and resume and mask_file.is_file():
        mask = np.asarray(json.loads(mask_file.read_text())["mask"], dtype=bool)
    else:
        structure = None
        if config.structure.mask is not None:
            mask = _load_given_mask(config.structure.mask, (obs_dim + act_dim, obs_dim))
        elif config.algo == "mopo":
            mask = np.ones((obs_dim + act_dim, obs_dim), dtype=bool)
        else:
            mask, structure = discover_mask(arrays, config.structure, derive_seed(config.seed, "structure"))
        if run_dir is not None:
            if structure is not None:
                structure.save(run_dir / "structure.json")
                try:
                    structure.plot(run_dir / "structure.png")
                except Exception as exc:  # a plot must not lose a finished stage
                    print(f"warning: structure plot failed: {exc}")
            accuracy = None if truth is None or truth.shape != mask.shape else mask_accuracy(mask, truth)
            _write_json(mask_file, {"mask": mask.astype(int), "accuracy_vs_true_mask": accuracy, "algo": config.algo})
    accuracy = None if truth is None or truth.shape != mask.shape else mask_accuracy(mask, truth)

    # ---- stage 2a: the world model
    torch_device = torch.device(config.device)
    model_dir = None if run_dir is None else run_dir / "world_model"
    if model_dir is not None and resume and (model_dir / "model.json").is_file():
        model = EnsembleDynamics.load(model_dir, device=torch_device)
        if model.mask is not None and not np.array_equal(model.mask, mask):
            raise ValueError(f"{model_dir} was trained with another mask than {mask_file}; the run is inconsistent")
    elif config.world_model_from is not None:
        model, source = _reused_world_model(config, mask, obs_dim, act_dim, torch_device)
        if run_dir is not None:
            model.save(model_dir)
            # The fit report lives beside world_model/ in a run directory; a bare saved model has none.
            report_path = source.parent / "fit_report.json"
            report = json.loads(report_path.read_text()) if source.name == "world_model" and report_path.is_file() else {}
            _write_json(run_dir / "fit_report.json", {**report, "reused_from": str(source)})
    else:
        use_mask = None if config.world_model_architecture == "shared" else mask
        model = EnsembleDynamics(obs_dim, act_dim, config.world_model, mask=use_mask, seed=derive_seed(config.seed, "world_model"), device=torch_device)
        report = model.fit(arrays["observations"], arrays["actions"], arrays["next_observations"], arrays["rewards"], progress=config.progress)
        if run_dir is not None:
            model.save(model_dir)
            _write_json(run_dir / "fit_report.json", asdict(report))

    # ---- stage 2b: MOPO
    env = make_env(env_id)
    sac_cfg = SACConfig(**config.sac)
    agent = SACAgent(obs_dim, act_dim, env.action_space.low, env.action_space.high, sac_cfg, seed=derive_seed(config.seed, "sac"), device=torch_device)
    real = ReplayBuffer(obs_dim, act_dim, arrays["observations"].shape[0], seed=derive_seed(config.seed, "real_buffer"))
    real.add_batch(arrays["observations"], arrays["actions"], arrays["rewards"], arrays["next_observations"], arrays["terminals"])
    trainer = MOPOTrainer(agent, model, real, termination_fn(env_id), mopo_cfg, seed=derive_seed(config.seed, "mopo"))
    metrics: list[dict[str, float]] = []
    first_epoch, prior_wall = 0, 0.0
    ckpt_path = None if run_dir is None else run_dir / "checkpoints" / "last.pt"
    if resume and ckpt_path is not None and ckpt_path.exists():
        state = load_checkpoint(ckpt_path, CHECKPOINT_KEYS)
        if state["format"] != CHECKPOINT_FORMAT:
            raise CheckpointError(f"checkpoint {ckpt_path} has format {state['format']}, expected {CHECKPOINT_FORMAT}")
        if _config_differences(state["config"], config_json(config)):
            raise CheckpointError(f"checkpoint {ckpt_path} was written by a run with another config")
        try:
            agent.load_state_dict(state["agent"])
            trainer.load_state_dict(state["trainer"])
        except (KeyError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"checkpoint {ckpt_path} does not match this run: {exc}") from exc
        first_epoch, metrics, prior_wall = int(state["epoch"]), list(state["metrics"]), float(state["wall_seconds"])
    tensorboard = _TensorBoard(run_dir)
    bar = None
    if config.progress:
        from tqdm.auto import tqdm

        total = mopo_cfg.epochs * mopo_cfg.steps_per_epoch
        bar = tqdm(total=total, initial=first_epoch * mopo_cfg.steps_per_epoch, desc=f"{config.algo} SAC steps", unit="step", leave=False)
    eval_env = make_env(env_id)
    returns = np.array([np.nan])
    for epoch in range(first_epoch, mopo_cfg.epochs):
        info = trainer.train_steps(mopo_cfg.steps_per_epoch, on_step=None if bar is None else bar.update)
        returns = evaluate_policy(eval_env, agent.act, mopo_cfg.eval_episodes, seed=derive_seed(config.seed, "eval", epoch), deterministic=True)
        norm = normalized(returns, references)
        row = {
            "epoch": epoch + 1,
            "steps": trainer.num_steps,
            "wall_s": prior_wall + time.perf_counter() - start,
            "eval_return_mean": float(returns.mean()),
            "eval_return_std": float(returns.std()),
            "eval_normalized_mean": float(norm.mean()),
            "eval_normalized_std": float(norm.std()),
            **{k: float(v) for k, v in info.items()},
        }
        metrics.append(row)
        tensorboard.log(row)
        if bar is not None:
            bar.set_postfix(ret=f"{row['eval_return_mean']:.1f}")
        if run_dir is not None:
            _write_metrics_csv(run_dir / "metrics.csv", metrics)
            atomic_save(
                {
                    "format": CHECKPOINT_FORMAT,
                    "config": config_json(config),
                    "epoch": epoch + 1,
                    "agent": agent.state_dict(),
                    "trainer": trainer.state_dict(),
                    "metrics": metrics,
                    "wall_seconds": row["wall_s"],
                },
                ckpt_path,
            )
    if bar is not None:
        bar.close()
    tensorboard.close()
    last = metrics[-1] if metrics else {}
    result = TrainResult(
        algo=config.algo,
        env_id=env_id,
        run_dir=None if run_dir is None else str(run_dir),
        mask=mask,
        mask_accuracy=accuracy,
        final_return_mean=float(last.get("eval_return_mean", np.nan)),
        final_return_std=float(last.get("eval_return_std", np.nan)),
        final_normalized_mean=float(last.get("eval_normalized_mean", np.nan)),
        final_normalized_std=float(last.get("eval_normalized_std", np.nan)),
        metrics=metrics,
        wall_seconds=prior_wall + time.perf_counter() - start,
    )
    if run_dir is not None:
        atomic_save(agent.state_dict(), run_dir / "policy.pt")
        plot_learning_curves({config.algo.upper(): metrics}, run_dir / "learning_curve.png", f"{config.algo.upper()} on {config.dataset}", references)
        summary = {k: v for k, v in asdict(result).items() if k not in ("metrics", "mask")}
        summary.update({"random_return": references[0], "expert_return": references[1], "mask": mask.astype(int)})
        _write_json(run_dir / "result.json", summary)
    return result
