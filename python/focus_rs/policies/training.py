"""Online SAC training loop with periodic evaluation, atomic checkpoints and exact resume.

Reproducibility: every random stream derives from `SACTrainConfig.seed` (network init and agent
sampling, warm-up actions, buffer sampling, one reset seed per training episode and per evaluation
round). Checkpoints are written at episode ends, so a run resumed from one continues bitwise
identically to an uninterrupted run (same machine, torch build and thread count). The final
checkpoint of a run can fall mid-episode; resuming from it (with a larger `steps`) starts a fresh
episode, so such a continuation is reproducible but not identical to a longer uninterrupted run.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from focus_rs.policies.evaluation import evaluate_policy
from focus_rs.policies.replay_buffer import ReplayBuffer
from focus_rs.policies.sac import SACAgent, SACConfig
from focus_rs.utils.checkpoint import atomic_save, load_checkpoint
from focus_rs.utils.curves import plot_learning_curves, write_curve_csv
from focus_rs.utils.gym_helpers import (
    make_any_env,
    normalized_score,
    reference_returns_or_none,
    resolve_any_env_id,
)
from focus_rs.utils.logs import RUN_LOG, get_logger, progress_bar, run_log
from focus_rs.utils.seeding import derive_seed, numpy_generator
from focus_rs.utils.threads import pinned_torch_threads

_log = get_logger("focus_rs.sac")

CHECKPOINT_NAME = "checkpoint.pt"
CURVE_CSV = "learning_curve.csv"
CURVE_PNG = "learning_curve.png"
CURVE_FIELDS = (
    "step",
    "episodes",
    "updates",
    "wall_time_s",
    "eval_return_mean",
    "eval_return_std",
    "normalized_score",
    "alpha",
    "critic_loss",
)
_CHECKPOINT_KEYS = ("format", "config", "agent", "buffer", "step", "episode_index", "curve", "warmup_rng")
_FORMAT = "focus_rs.sac_run.v1"


@dataclass
class SACTrainConfig:
    """Configuration of `focus-rs sac` / `train_sac` (online SAC with periodic evaluation).

    Attributes:
        env: "car", "pendulum", this project's Gymnasium id, or any registered Gymnasium id.
        steps: total environment steps of the run (a resumed run continues up to this number).
        seed: root seed of every random stream of the run.
        eval_every: evaluate the deterministic policy every this many environment steps.
        eval_episodes: episodes per evaluation.
        start_steps: the first this many steps take uniform random actions (exploration warm-up).
        update_after: no gradient update before the buffer holds this many transitions.
        updates_per_step: gradient updates per environment step once updating.
        buffer_capacity: replay capacity; None keeps every transition of the run (capacity = steps,
            grown on a resume with more steps).
        checkpoint_every: write a checkpoint at the first episode end after this many steps since the
            last one (0 disables periodic checkpoints; the final checkpoint is always written).
        stop_return: stop early once an evaluation's mean return reaches this (None: never).
        stop_score: stop early once an evaluation's mean normalised score reaches this (None: never;
            needs reference returns, i.e. one of this project's envs).
        torch_threads: `torch.set_num_threads` for the run (1 on shared 2-core machines).
        progress: show a tqdm progress bar.
        sac: the agent's hyper-parameters.
    """

    env: str = "pendulum"
    steps: int = 100_000
    seed: int = 0
    eval_every: int = 5_000
    eval_episodes: int = 10
    start_steps: int = 1_000
    update_after: int = 1_000
    updates_per_step: int = 1
    buffer_capacity: int | None = None
    checkpoint_every: int = 10_000
    stop_return: float | None = None
    stop_score: float | None = None
    torch_threads: int = 1
    progress: bool = True
    sac: SACConfig = field(default_factory=SACConfig)

    def __post_init__(self) -> None:
        if isinstance(self.sac, dict):
            self.sac = SACConfig(**self.sac)
        for name in ("steps", "eval_every", "eval_episodes", "updates_per_step", "torch_threads"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"SACTrainConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("start_steps", "update_after", "checkpoint_every", "seed"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"SACTrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.stop_score is not None and reference_returns_or_none(resolve_any_env_id(self.env)) is None:
            raise ValueError(f"SACTrainConfig.stop_score needs reference returns, which env {self.env!r} lacks")
        if self.buffer_capacity is not None and self.buffer_capacity <= 0:
            raise ValueError(f"SACTrainConfig.buffer_capacity must be > 0 or None, got {self.buffer_capacity}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-value form (stored in checkpoints)."""
        return asdict(self)


@dataclass
class SACRunResult:
    """What a training run leaves: the agent, its replay buffer and the evaluation curve.

    stopped_by: "steps" (ran to `steps`), "stop_return", "stop_score" or "stop_when" (a callback).
    """

    agent: SACAgent
    buffer: ReplayBuffer
    curve: list[dict[str, float]]
    step: int
    stopped_by: str
    env_id: str


# Settings that change the trajectory of a run; a resume must not change them.
_TRAJECTORY_FIELDS = (
    "env",
    "seed",
    "eval_every",
    "eval_episodes",
    "start_steps",
    "update_after",
    "updates_per_step",
    "sac",
)


def _write_curve(
    out_dir: Path,
    curve: list[dict[str, float]],
    title: str,
    references: tuple[float, float] | None = None,
    eval_episodes: int | None = None,
) -> None:
    """learning_curve.csv and learning_curve.png, both written atomically."""
    write_curve_csv(curve, out_dir / CURVE_CSV, CURVE_FIELDS)
    plot_learning_curve(curve, out_dir / CURVE_PNG, title, references, eval_episodes=eval_episodes)


def plot_learning_curve(
    curve: list[dict[str, float]],
    path: str | os.PathLike[str],
    title: str,
    references: tuple[float, float] | None = None,
    eval_episodes: int | None = None,
) -> None:
    """Mean evaluation return (+- std) against environment steps, as a PNG.

    With `references` (random, expert) the right axis shows the normalised score and dashed lines
    mark the two reference returns.
    """
    plot_learning_curves(
        {"mean eval return": curve},
        path,
        title,
        references,
        x_key="step",
        x_label="environment steps",
        eval_episodes=eval_episodes,
    )


def _changed_settings(saved: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """The trajectory settings that differ, a section's by field (``sac.batch_size``)."""
    changed: list[str] = []
    for key in _TRAJECTORY_FIELDS:
        a, b = saved.get(key), current.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            changed += [f"{key}.{k}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        elif a != b:
            changed.append(key)
    return changed


def _policy_act(agent: SACAgent) -> Callable[[np.ndarray, bool], np.ndarray]:
    return lambda obs, det: agent.act(obs, deterministic=det)


def run_sac(
    config: SACTrainConfig,
    out_dir: str | os.PathLike[str] | None = None,
    resume: bool = False,
    stop_when: Callable[[dict[str, float]], bool] | None = None,
) -> SACRunResult:
    """Train SAC online; the engine behind `train_sac` and the medium dataset builder.

    out_dir: where checkpoint.pt and the learning curve go (None: nothing is written).
    resume: continue from out_dir/checkpoint.pt (it must exist and match the config's trajectory
        settings; `steps`, `progress`, `checkpoint_every`, `stop_return`, `stop_score` may change).
    stop_when: called with each new curve row; returning True stops the run right after that
        evaluation (the agent and buffer are returned as they were at that moment).
    torch runs on `config.torch_threads` threads for the run; the caller's count is restored.
    """
    if out_dir is None:
        with pinned_torch_threads(config.torch_threads):
            return _run_sac(config, None, resume, stop_when)
    from focus_rs.utils.io import discarded_if_nothing_recorded

    with discarded_if_nothing_recorded(out_dir, keep=(RUN_LOG,)):
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        return _locked_sac(config, out_dir, resume, stop_when)


def _locked_sac(
    config: SACTrainConfig,
    out_dir: str | os.PathLike[str],
    resume: bool,
    stop_when: Callable[[dict[str, float]], bool] | None,
) -> SACRunResult:
    from focus_rs.utils.io import remove_abandoned_temporaries
    from focus_rs.utils.locking import exclusive_lock

    with exclusive_lock(out_dir, "run directory"), pinned_torch_threads(config.torch_threads), run_log(out_dir):
        # A run killed mid-write left its temporary file; under the lock none is live.
        remove_abandoned_temporaries(out_dir)
        if not resume and (Path(out_dir) / CHECKPOINT_NAME).exists():
            raise FileExistsError(
                f"{out_dir} already holds a SAC run ({CHECKPOINT_NAME}); pass resume=True (--resume) to continue "
                "it, or choose another out"
            )
        return _run_sac(config, out_dir, resume, stop_when)


def _run_sac(
    config: SACTrainConfig,
    out_dir: str | os.PathLike[str] | None,
    resume: bool,
    stop_when: Callable[[dict[str, float]], bool] | None,
) -> SACRunResult:
    env_id = resolve_any_env_id(config.env)
    references = reference_returns_or_none(env_id)
    env = make_any_env(env_id)
    eval_env = make_any_env(env_id)
    try:
        obs_dim = int(np.prod(env.observation_space.shape))
        act_space = env.action_space
        act_dim = int(np.prod(act_space.shape))
        agent = SACAgent(
            obs_dim, act_dim, act_space.low, act_space.high, config.sac, seed=derive_seed(config.seed, "agent")
        )
        capacity = int(config.buffer_capacity or config.steps)
        buffer = ReplayBuffer(obs_dim, act_dim, capacity, seed=derive_seed(config.seed, "buffer"))
        warmup_rng = numpy_generator(config.seed, "warmup_actions")
        step, episode_index, wall_time = 0, 0, 0.0
        curve: list[dict[str, float]] = []
        out_path = Path(out_dir) if out_dir is not None else None
        ckpt_path = out_path / CHECKPOINT_NAME if out_path is not None else None

        if resume:
            if ckpt_path is None:
                raise ValueError("resume=True needs an out_dir holding checkpoint.pt")
            ckpt = load_checkpoint(ckpt_path, _CHECKPOINT_KEYS)
            if ckpt["format"] != _FORMAT:
                raise ValueError(f"checkpoint {ckpt_path} has format {ckpt['format']!r}, expected {_FORMAT!r}")
            saved = ckpt["config"]
            current = config.to_dict()
            changed = _changed_settings(saved, current)
            if changed:
                raise ValueError(
                    f"cannot resume {ckpt_path}: settings {changed} differ from the checkpoint "
                    f"({ {k: saved.get(k.split('.')[0]) for k in changed} })"
                )
            if config.buffer_capacity is None and int(ckpt["buffer"]["capacity"]) > capacity:
                capacity = int(ckpt["buffer"]["capacity"])  # capacity follows the largest step budget
                buffer = ReplayBuffer(obs_dim, act_dim, capacity, seed=derive_seed(config.seed, "buffer"))
            agent.load_state_dict(ckpt["agent"])
            buffer.load_state_dict(ckpt["buffer"])
            warmup_rng.bit_generator.state = ckpt["warmup_rng"]
            step, episode_index = int(ckpt["step"]), int(ckpt["episode_index"])
            curve = list(ckpt["curve"])
            wall_time = float(ckpt.get("wall_time_s", 0.0))

        def save_checkpoint() -> None:
            if ckpt_path is None:
                return
            atomic_save(
                {
                    "format": _FORMAT,
                    "config": config.to_dict(),
                    "env_id": env_id,
                    "agent": agent.state_dict(),
                    "buffer": buffer.state_dict(),
                    "warmup_rng": warmup_rng.bit_generator.state,
                    "step": step,
                    "episode_index": episode_index,
                    "curve": curve,
                    "wall_time_s": wall_time,
                },
                ckpt_path,
            )

        low, high = act_space.low.astype(np.float64), act_space.high.astype(np.float64)
        stopped_by = "steps"
        last_ckpt_step = step
        last_info: dict[str, float] = {}
        title = f"SAC on {env_id} (seed {config.seed})"
        bar = progress_bar(config.steps, f"sac {config.env}", enabled=config.progress, initial=min(step, config.steps))
        t_start = time.perf_counter() - wall_time
        obs, _ = env.reset(seed=derive_seed(config.seed, "train_episode", episode_index))
        episode_done = True  # no step taken yet in this call
        while step < config.steps:
            if step < config.start_steps:
                action = warmup_rng.uniform(low, high)
            else:
                action = agent.act(obs, deterministic=False)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            # Bootstrapping stops only at true terminations; a time-limit truncation is not terminal.
            buffer.add(obs, action, float(reward), next_obs, bool(terminated), bool(truncated))
            step += 1
            obs = next_obs
            if len(buffer) >= config.update_after:
                for _ in range(config.updates_per_step):
                    last_info = agent.update(buffer.sample(config.sac.batch_size))
            episode_done = bool(terminated or truncated)

            if step % config.eval_every == 0:
                eval_index = step // config.eval_every
                returns = evaluate_policy(
                    eval_env,
                    _policy_act(agent),
                    config.eval_episodes,
                    seed=derive_seed(config.seed, "eval", eval_index),
                    deterministic=True,
                )
                mean = float(returns.mean())
                score = normalized_score(mean, references)
                wall_time = time.perf_counter() - t_start
                row = {
                    "step": step,
                    "episodes": episode_index + int(episode_done),
                    "updates": agent.num_updates,
                    "wall_time_s": round(wall_time, 3),
                    "eval_return_mean": mean,
                    "eval_return_std": float(returns.std()),
                    "normalized_score": float(score) if score is not None else math.nan,
                    "alpha": last_info.get("alpha", agent.alpha),
                    "critic_loss": last_info.get("critic_loss", math.nan),
                }
                curve.append(row)
                bar.set_postfix(ret=f"{mean:.1f}", **({} if score is None else {"score": f"{float(score):.1f}"}))
                if out_path is not None:
                    _write_curve(out_path, curve, title, references, config.eval_episodes)
                _log.info("step %d: eval return %.1f +- %.1f", step, mean, row["eval_return_std"])
                if stop_when is not None and stop_when(row):
                    stopped_by = "stop_when"
                if config.stop_return is not None and mean >= config.stop_return:
                    stopped_by = "stop_return"
                if config.stop_score is not None and score is not None and float(score) >= config.stop_score:
                    stopped_by = "stop_score"
            bar.update(1)
            if stopped_by != "steps":
                break
            if episode_done:
                episode_index += 1
                if config.checkpoint_every and step - last_ckpt_step >= config.checkpoint_every and step < config.steps:
                    wall_time = time.perf_counter() - t_start
                    save_checkpoint()
                    last_ckpt_step = step
                obs, _ = env.reset(seed=derive_seed(config.seed, "train_episode", episode_index))
        bar.close()
        wall_time = time.perf_counter() - t_start
        # A break skips the episode-end bookkeeping; a run that ends mid-episode leaves that episode
        # unfinished. Either way a resume starts the next episode.
        if stopped_by != "steps" or not episode_done:
            episode_index += 1
        save_checkpoint()
        if out_path is not None and curve:
            _write_curve(out_path, curve, title, references, config.eval_episodes)
        return SACRunResult(agent, buffer, curve, step, stopped_by, env_id)
    finally:
        env.close()
        eval_env.close()


def train_sac(config: SACTrainConfig, out_dir: str | os.PathLike[str], resume: bool = False) -> SACRunResult:
    """Train SAC online into `out_dir` (checkpoint.pt, learning_curve.csv/png); `resume` continues."""
    return run_sac(config, out_dir, resume=resume)
